//! sha256 as panoloc uses it: lowercase hex digests of readers and files, a reader that hashes what
//! passes through it, and the check of a digest against its pin.

use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::Path;

use anyhow::{Context, bail};
use sha2::{Digest, Sha256};

/// The sha256 of everything `reader` yields, as lowercase hex.
pub fn hex(mut reader: impl Read) -> io::Result<String> {
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = reader.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(to_hex(&hasher.finalize()))
}

/// The sha256 of a file on disk.
pub fn file(path: &Path) -> anyhow::Result<String> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    hex(BufReader::new(file)).with_context(|| format!("reading {}", path.display()))
}

/// Checks that `actual` is the pinned hash, naming the file when it is not.
pub fn check(what: &str, actual: &str, expected: &str) -> anyhow::Result<()> {
    if actual != expected {
        bail!("sha256 mismatch for {what}: expected {expected}, got {actual}");
    }
    Ok(())
}

/// Passes reads through and hashes them; [`HashingReader::hex`] gives the digest of what was read.
pub struct HashingReader<R> {
    inner: R,
    hasher: Sha256,
}

impl<R> HashingReader<R> {
    pub fn new(inner: R) -> Self {
        Self { inner, hasher: Sha256::new() }
    }

    /// The sha256 of everything read so far, as lowercase hex.
    pub fn hex(self) -> String {
        to_hex(&self.hasher.finalize())
    }
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
}

fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const HELLO_SHA256: &str = "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824";

    #[test]
    fn sha256_of_known_string() {
        assert_eq!(hex(&b"hello"[..]).unwrap(), HELLO_SHA256);
        let mut reader = HashingReader::new(&b"hello"[..]);
        io::copy(&mut reader, &mut io::sink()).unwrap();
        assert_eq!(reader.hex(), HELLO_SHA256);
    }
}
