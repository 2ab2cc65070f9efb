//! Recognising a full disk among the errors a write can end in.
//!
//! A full disk is not the upload's fault and not a bug: the API answers 507 with `Retry-After`, and
//! the ingest worker keeps the job queued and retries once space is back, instead of failing it.

/// Linux `ENOSPC` and `EDQUOT`: no space left, or the quota is used up.
const ENOSPC: i32 = 28;
const EDQUOT: i32 = 122;
/// SQLite's `SQLITE_FULL` ("database or disk is full"), as sqlx reports its code.
const SQLITE_FULL: &str = "13";

/// Whether `err`, or anything in its chain, says the disk (or the quota) is full.
pub fn is_disk_full(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| {
        if let Some(io) = cause.downcast_ref::<std::io::Error>() {
            return io_is_full(io);
        }
        match cause.downcast_ref::<sqlx::Error>() {
            Some(sqlx::Error::Io(io)) => io_is_full(io),
            Some(sqlx::Error::Database(db)) => db.code().as_deref() == Some(SQLITE_FULL),
            _ => false,
        }
    })
}

fn io_is_full(io: &std::io::Error) -> bool {
    io.kind() == std::io::ErrorKind::StorageFull || matches!(io.raw_os_error(), Some(ENOSPC | EDQUOT))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enospc_anywhere_in_the_chain_is_a_full_disk() {
        let io = std::io::Error::from_raw_os_error(ENOSPC);
        let err = anyhow::Error::from(io).context("writing images/ab/cd.jpg").context("storing the upload");
        assert!(is_disk_full(&err));
        assert!(is_disk_full(&anyhow::Error::from(std::io::Error::from_raw_os_error(EDQUOT))));
    }

    #[test]
    fn other_failures_are_not() {
        assert!(!is_disk_full(&anyhow::anyhow!("database or disk is fine")));
        assert!(!is_disk_full(&anyhow::Error::from(std::io::Error::from_raw_os_error(13)))); // EACCES
        assert!(!is_disk_full(&anyhow::Error::from(sqlx::Error::RowNotFound)));
    }
}
