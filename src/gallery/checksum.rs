//! Checksums of a gallery's segment and graph files, checked before any parser reads them.
//!
//! They are there to catch damage (a bad disk, a torn copy), not tampering: whoever can rewrite a
//! segment can rewrite the catalog beside it. So new files get xxh3-128 of the mapped file,
//! recorded as `xxh3:<hex>`: one core hashes a cached 1.36 GB segment in 0.15 s here, where BLAKE3
//! took 0.48 s on both cores and sha256 1.0-1.3 s, and at 10^6 windows the checksums were most of
//! a reopen. Records from before are still checked in their own algorithm: `blake3:<hex>`, and a
//! bare hex string is a sha256. No migration is needed.

use std::fs::File;
use std::path::Path;

use anyhow::Context;

const XXH3: &str = "xxh3:";
const BLAKE3: &str = "blake3:";

/// The checksum of a file, as a new record.
pub fn of_file(path: &Path) -> anyhow::Result<String> {
    let context = || format!("reading {}", path.display());
    let file = File::open(path).with_context(context)?;
    let len = file.metadata().with_context(context)?.len();
    // An empty file cannot be mapped.
    let hash = if len == 0 {
        xxhash_rust::xxh3::xxh3_128(&[])
    } else {
        // SAFETY: gallery files are written once, renamed into place and never modified after;
        // a file truncated underneath would fault the process, as a damaged disk would any read.
        let map = unsafe { memmap2::Mmap::map(&file) }.with_context(context)?;
        xxhash_rust::xxh3::xxh3_128(&map)
    };
    Ok(format!("{XXH3}{hash:032x}"))
}

/// Whether `recorded` is a bare sha256 from before the prefixed records.
pub fn is_sha256(recorded: &str) -> bool {
    !recorded.starts_with(XXH3) && !recorded.starts_with(BLAKE3)
}

/// The file's checksum in the algorithm `recorded` uses, to compare with it.
pub fn of_file_as(path: &Path, recorded: &str) -> anyhow::Result<String> {
    if recorded.starts_with(XXH3) {
        of_file(path)
    } else if recorded.starts_with(BLAKE3) {
        let mut hasher = blake3::Hasher::new();
        hasher.update_mmap_rayon(path).with_context(|| format!("reading {}", path.display()))?;
        Ok(format!("{BLAKE3}{}", hasher.finalize().to_hex()))
    } else {
        crate::sha256::file(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_checks_against_each_kind_of_record_and_one_flipped_bit_changes_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        let mut bytes: Vec<u8> = (0..300_000u32).map(|i| (i * 7 % 251) as u8).collect();
        std::fs::write(&path, &bytes).unwrap();
        let record = of_file(&path).unwrap();
        assert_eq!(record, format!("xxh3:{:032x}", xxhash_rust::xxh3::xxh3_128(&bytes)));
        assert_eq!(of_file_as(&path, &record).unwrap(), record);
        let blake = format!("blake3:{}", blake3::hash(&bytes).to_hex());
        assert_eq!(of_file_as(&path, &blake).unwrap(), blake, "a BLAKE3 record is checked as BLAKE3");
        let old = crate::sha256::file(&path).unwrap();
        assert!(is_sha256(&old) && !is_sha256(&record) && !is_sha256(&blake));
        assert_eq!(of_file_as(&path, &old).unwrap(), old, "a sha256 record is checked as sha256");
        bytes[123_456] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        for recorded in [&record, &blake, &old] {
            assert_ne!(&of_file_as(&path, recorded).unwrap(), recorded);
        }
    }

    #[test]
    fn an_empty_file_has_a_checksum_and_a_missing_one_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("empty");
        std::fs::write(&path, b"").unwrap();
        assert_eq!(of_file(&path).unwrap(), format!("xxh3:{:032x}", xxhash_rust::xxh3::xxh3_128(&[])));
        let err = of_file(&dir.path().join("missing")).unwrap_err();
        assert!(format!("{err:#}").contains("missing"), "{err:#}");
    }
}
