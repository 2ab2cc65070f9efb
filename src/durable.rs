//! Crash-safe file writes: write a `.part` beside the destination, fsync, rename, fsync the directory.
//!
//! A reader therefore sees either the old file or the complete new one, never a torn write. A crash
//! leaves at most a `.part` file, which owners sweep when they next open their directory.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

/// Writes `dest` atomically with `write`: a `.part` file, fsync, rename, fsync of the directory.
/// On any failure the `.part` file is removed and `dest` is untouched.
pub fn write_atomic(dest: &Path, write: impl FnOnce(&mut File) -> anyhow::Result<()>) -> anyhow::Result<()> {
    let part = part_path(dest);
    let result = (|| {
        let mut file = File::create(&part).with_context(|| format!("creating {}", part.display()))?;
        write(&mut file)?;
        file.flush()?;
        file.sync_all()?;
        Ok(())
    })();
    if let Err(err) = result {
        let _ = fs::remove_file(&part);
        return Err(err);
    }
    publish(&part, dest)
}

/// A file name beside `dest` that is unique to this process and ends in `.part`.
pub fn part_path(dest: &Path) -> PathBuf {
    let mut name = dest.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}.part", std::process::id()));
    dest.with_file_name(name)
}

/// Renames a complete, synced `part` file to `dest` and makes the rename durable.
pub fn publish(part: &Path, dest: &Path) -> anyhow::Result<()> {
    fs::rename(part, dest).with_context(|| format!("renaming {} to {}", part.display(), dest.display()))?;
    if let Some(dir) = dest.parent() {
        sync_dir(dir)?;
    }
    Ok(())
}

/// Creates `dir` and its missing parents durably: each new directory's entry is synced into its
/// parent, so a file published inside survives a power loss with the directories above it.
pub fn create_dir_all(dir: &Path) -> anyhow::Result<()> {
    let mut missing = Vec::new();
    let mut at = dir;
    while !at.is_dir() {
        missing.push(at);
        match at.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => at = parent,
            _ => break,
        }
    }
    if missing.is_empty() {
        return Ok(());
    }
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for created in missing.iter().rev() {
        match created.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => sync_dir(parent)?,
            _ => sync_dir(Path::new("."))?,
        }
    }
    Ok(())
}

/// Makes renames and creations inside `dir` durable. A filesystem that cannot sync a directory at
/// all (EINVAL, as some network and FUSE filesystems answer) is accepted; any other failure (EIO,
/// ENOSPC) means the rename may not survive a crash, and is an error.
pub fn sync_dir(dir: &Path) -> anyhow::Result<()> {
    #[cfg(test)]
    tests::SYNCED_DIRS.lock().unwrap().push(dir.to_path_buf());
    let result = File::open(dir).and_then(|d| d.sync_all());
    match result {
        Err(err) if err.kind() != std::io::ErrorKind::InvalidInput => {
            Err(err).with_context(|| format!("syncing directory {}", dir.display()))
        }
        _ => Ok(()),
    }
}

/// Whether `path` is a leftover of an interrupted [`write_atomic`] (or any `.part` write).
pub fn is_part(path: &Path) -> bool {
    path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with(".part"))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Every directory [`sync_dir`] was asked to sync, so tests can check a write's parents.
    pub(crate) static SYNCED_DIRS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

    /// The directories under `root` synced so far.
    pub(crate) fn synced_under(root: &Path) -> Vec<PathBuf> {
        SYNCED_DIRS.lock().unwrap().iter().filter(|d| d.starts_with(root)).cloned().collect()
    }

    #[test]
    fn each_new_directory_is_synced_into_its_parent() {
        let root = tempfile::tempdir().unwrap();
        let deep = root.path().join("a/b/c");
        create_dir_all(&deep).unwrap();
        assert!(deep.is_dir());
        let synced = synced_under(root.path());
        for parent in [root.path().to_path_buf(), root.path().join("a"), root.path().join("a/b")] {
            assert!(synced.contains(&parent), "{} not synced: {synced:?}", parent.display());
        }
        let before = synced.len();
        create_dir_all(&deep).unwrap();
        assert_eq!(synced_under(root.path()).len(), before, "an existing directory needs no sync");
    }

    #[test]
    fn a_directory_that_cannot_be_opened_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(sync_dir(dir.path()).is_ok());
        let err = sync_dir(&dir.path().join("missing")).unwrap_err();
        assert!(format!("{err:#}").contains("syncing directory"), "{err:#}");
    }

    #[test]
    fn a_failed_write_leaves_no_part_file_and_no_destination() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("file");
        let err = write_atomic(&dest, |_| anyhow::bail!("disk full")).unwrap_err();
        assert_eq!(err.to_string(), "disk full");
        assert!(!dest.exists() && !part_path(&dest).exists());
        write_atomic(&dest, |f| Ok(f.write_all(b"ok")?)).unwrap();
        assert_eq!(fs::read(&dest).unwrap(), b"ok");
    }
}
