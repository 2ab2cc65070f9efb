//! Checks that a gallery directory can be opened, in a few system calls, with errors that say
//! what to do.
//!
//! `serve` binds its port before the (possibly long) load, so without this a missing or
//! unreadable gallery was reported only after "listening", as a load failure. And in a container
//! the usual failure is a mounted directory owned by another user, where "Permission denied
//! (os error 13)" named neither the path nor the user: [`denied`] names both.

use std::fs::File;
use std::path::Path;

use anyhow::bail;

use super::{Access, CATALOG, Gallery, LOCK};

impl Gallery {
    /// Fails unless `dir` holds a gallery that `access` can open: the catalog exists and is
    /// readable and, for [`Access::Write`], the directory, the catalog and `LOCK` are writable.
    /// Changes nothing on disk.
    pub fn preflight(dir: &Path, access: Access) -> anyhow::Result<()> {
        let catalog = dir.join(CATALOG);
        if !dir.is_dir() || !catalog.exists() {
            let what =
                if dir.is_dir() { format!("{} holds no {CATALOG}", dir.display()) } else { "no such directory".into() };
            bail!(
                "no gallery at {} ({what}): build one with `panoloc index --gallery {} PANORAMAS...` (or \
                 `panoloc demo`), or point --gallery / PANOLOC_GALLERY at one; in Docker, mount one: \
                 `docker run -v /path/to/gallery:/var/lib/panoloc/gallery ...`",
                dir.display(),
                dir.display()
            );
        }
        File::open(&catalog).map_err(|e| denied(&catalog, "reading", e))?;
        if access == Access::Write {
            writable(dir)?;
            File::options().write(true).open(&catalog).map_err(|e| denied(&catalog, "writing", e))?;
            let lock = dir.join(LOCK);
            if lock.exists() {
                File::options().write(true).open(&lock).map_err(|e| denied(&lock, "writing", e))?;
            }
        }
        Ok(())
    }
}

/// Whether this process may create files in `dir` (SQLite's WAL, segments, images, LOCK).
fn writable(dir: &Path) -> anyhow::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes())?;
    // SAFETY: `path` is a NUL-terminated string that outlives the call; faccessat reads it only.
    let status = unsafe { libc::faccessat(libc::AT_FDCWD, path.as_ptr(), libc::W_OK | libc::X_OK, libc::AT_EACCESS) };
    if status != 0 {
        return Err(denied(dir, "writing", std::io::Error::last_os_error()));
    }
    Ok(())
}

/// `err` from `doing` (reading, writing) `path`; a permission error names the path, the user this
/// process runs as, and the two ways out.
pub fn denied(path: &Path, doing: &str, err: std::io::Error) -> anyhow::Error {
    if err.kind() != std::io::ErrorKind::PermissionDenied {
        return anyhow::Error::new(err).context(format!("{doing} {}", path.display()));
    }
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    anyhow::anyhow!(
        "{doing} {}: permission denied for uid {uid}; give that user access (e.g. `chown -R {uid} DIR` on the \
         gallery) or, to search only, serve it with --read-only",
        path.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_permission_error_names_the_path_and_the_user() {
        let err = denied(Path::new("./g/catalog.sqlite"), "writing", std::io::ErrorKind::PermissionDenied.into());
        let uid = unsafe { libc::geteuid() };
        let text = err.to_string();
        assert!(text.starts_with(&format!("writing ./g/catalog.sqlite: permission denied for uid {uid};")), "{text}");
        assert!(text.contains("--read-only"), "{text}");
        let other = denied(Path::new("./g"), "reading", std::io::ErrorKind::NotFound.into());
        assert!(format!("{other:#}").starts_with("reading ./g: "), "{other:#}");
    }

    #[test]
    fn a_missing_gallery_says_how_to_get_one() {
        let dir = tempfile::tempdir().unwrap();
        for missing in [dir.path().join("nope"), dir.path().to_path_buf()] {
            let err = Gallery::preflight(&missing, Access::ReadOnly).unwrap_err().to_string();
            assert!(err.contains("panoloc index --gallery") && err.contains("docker run -v"), "{err}");
        }
    }
}
