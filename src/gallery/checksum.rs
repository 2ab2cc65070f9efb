//! Checksums of a gallery's segment and graph files, checked before any parser reads them.
//!
//! New files get BLAKE3, mapped and hashed on the rayon pool, recorded as `blake3:<hex>`: at 10^6
//! windows sha256 took 1.0-1.3 s a segment, most of a 2 s reopen. A bare hex string is a sha256
//! recorded before, and is checked as one, so older galleries need no migration.

use std::path::Path;

use anyhow::Context;

const BLAKE3: &str = "blake3:";

/// The checksum of a file, as a new record.
pub fn of_file(path: &Path) -> anyhow::Result<String> {
    let mut hasher = blake3::Hasher::new();
    hasher.update_mmap_rayon(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(format!("{BLAKE3}{}", hasher.finalize().to_hex()))
}

/// Whether `recorded` names BLAKE3 (else it is a sha256 from before).
pub fn is_blake3(recorded: &str) -> bool {
    recorded.starts_with(BLAKE3)
}

/// The file's checksum in the algorithm `recorded` uses, to compare with it.
pub fn of_file_as(path: &Path, recorded: &str) -> anyhow::Result<String> {
    if is_blake3(recorded) { of_file(path) } else { crate::sha256::file(path) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_checks_against_either_record_and_one_flipped_bit_changes_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        let mut bytes: Vec<u8> = (0..300_000u32).map(|i| (i * 7 % 251) as u8).collect();
        std::fs::write(&path, &bytes).unwrap();
        let record = of_file(&path).unwrap();
        assert_eq!(record, format!("blake3:{}", blake3::hash(&bytes).to_hex()));
        assert_eq!(of_file_as(&path, &record).unwrap(), record);
        let old = crate::sha256::file(&path).unwrap();
        assert_eq!(of_file_as(&path, &old).unwrap(), old, "a sha256 record is checked as sha256");
        bytes[123_456] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        assert_ne!(of_file_as(&path, &record).unwrap(), record);
        assert_ne!(of_file_as(&path, &old).unwrap(), old);
    }
}
