//! Pinned downloads: fetch a URL to a file, check its sha256, and publish it atomically.
//!
//! Every file panoloc fetches is pinned by size and sha256. A download streams into a `.part`
//! file beside its destination and is renamed into place only once its hash is right, so an
//! interrupted or corrupted download never leaves a file that looks complete.

use std::fs;
use std::io::{self, Read};
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::durable;
use crate::progress::{Progress, Unit};
use crate::sha256::{self, HashingReader};

/// A file pinned by its content.
#[derive(Debug, Clone, Copy)]
pub struct Pin {
    pub url: &'static str,
    pub file_name: &'static str,
    pub size: u64,
    pub sha256: &'static str,
}

/// Returns `dir/pin.file_name`, downloading it first unless a verified copy is already there.
pub fn fetch_pinned(pin: &Pin, dir: &Path) -> anyhow::Result<PathBuf> {
    let dest = dir.join(pin.file_name);
    if dest.exists() {
        let actual = sha256::file(&dest)?;
        if actual == pin.sha256 {
            return Ok(dest);
        }
        tracing::warn!(file = %dest.display(), "cached download has the wrong sha256; fetching it again");
        fs::remove_file(&dest).with_context(|| format!("removing {}", dest.display()))?;
    }
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    tracing::info!(url = pin.url, bytes = pin.size, "downloading");
    let progress = Progress::new(format!("downloading {}", pin.file_name), pin.size, Unit::Bytes, true);
    download(pin, &dest, &progress)?;
    Ok(dest)
}

/// Streams `pin` into `dest`, counting its bytes into `progress`.
fn download(pin: &Pin, dest: &Path, progress: &Progress) -> anyhow::Result<()> {
    let response = agent().get(pin.url).call().with_context(|| format!("GET {}", pin.url))?;
    let body = response.into_body().into_reader();
    write_verified(dest, progress.wrap_read(body), pin.sha256, pin.url)?;
    progress.finish();
    Ok(())
}

/// An HTTP agent that trusts the platform's certificate store (and `SSL_CERT_FILE`), so that
/// registries behind an organisation's TLS proxy work as they do for pip.
fn agent() -> ureq::Agent {
    let tls = ureq::tls::TlsConfig::builder().root_certs(ureq::tls::RootCerts::PlatformVerifier).build();
    ureq::Agent::config_builder().tls_config(tls).build().into()
}

/// Streams `reader` into `dest` through a `.part` file, then renames it into place if the
/// content hashes to `expected_sha256`. On any failure the `.part` file is removed.
pub fn write_verified(dest: &Path, reader: impl Read, expected_sha256: &str, what: &str) -> anyhow::Result<()> {
    durable::write_atomic(dest, |file| {
        let mut hashing = HashingReader::new(reader);
        io::copy(&mut hashing, file).with_context(|| format!("writing {what}"))?;
        sha256::check(what, &hashing.hex(), expected_sha256)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HELLO_SHA256: &str = "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824";

    /// One HTTP answer with `body` on a loopback port; returns its URL.
    fn serve_once(body: Vec<u8>) -> String {
        use std::io::{BufRead, Write};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/w.whl", listener.local_addr().unwrap());
        std::thread::spawn(move || {
            let (mut stream, _) = listener.accept().unwrap();
            let mut reader = io::BufReader::new(stream.try_clone().unwrap());
            let mut line = String::new();
            while reader.read_line(&mut line).unwrap() > 2 {
                line.clear();
            }
            write!(stream, "HTTP/1.1 200 OK\r\ncontent-length: {}\r\nconnection: close\r\n\r\n", body.len()).unwrap();
            stream.write_all(&body).unwrap();
        });
        url
    }

    #[test]
    fn a_download_reports_its_bytes_as_it_goes() {
        let body = vec![42u8; 2 << 20];
        let pin = Pin {
            url: Box::leak(serve_once(body.clone()).into_boxed_str()),
            file_name: "w.whl",
            size: body.len() as u64,
            sha256: Box::leak(sha256::hex(&body[..]).unwrap().into_boxed_str()),
        };
        let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
        let sink = lines.clone();
        let progress = Progress::logging(
            "downloading w.whl",
            pin.size,
            Unit::Bytes,
            std::time::Duration::ZERO,
            Box::new(move |l| sink.lock().unwrap().push(l.to_owned())),
        );
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("w.whl");
        download(&pin, &dest, &progress).unwrap();
        assert_eq!(fs::read(&dest).unwrap(), body);
        let lines = lines.lock().unwrap();
        assert!(lines.len() >= 2, "{lines:?}");
        assert!(lines[0].contains(" of 2.00 MiB (") && lines[0].contains("/s, eta "), "{lines:?}");
        assert!(lines.last().unwrap().starts_with("downloading w.whl: 2.00 MiB of 2.00 MiB (100%)"), "{lines:?}");
    }

    #[test]
    fn verified_write_publishes_good_content() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("hello.txt");
        write_verified(&dest, &b"hello"[..], HELLO_SHA256, "hello").unwrap();
        assert_eq!(fs::read(&dest).unwrap(), b"hello");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "no .part file left");
    }

    #[test]
    fn wrong_hash_is_an_error_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("bad.txt");
        let err = write_verified(&dest, &b"tampered"[..], HELLO_SHA256, "bad.txt").unwrap_err();
        assert!(err.to_string().contains("sha256 mismatch for bad.txt"), "{err}");
        assert!(!dest.exists());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0, "no .part file left");
    }
}
