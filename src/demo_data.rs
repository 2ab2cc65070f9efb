//! The demo and test panoramas: real MIT-licensed street imagery from the `geovisio` sdist.
//!
//! `tests/data/` of `geovisio==2.15.1` holds five GoPro Max equirectangular panoramas (`1.jpg`..
//! `5.jpg`, 5760x2880, EXIF GPS and heading), a phone photo sphere (`d1.jpg`) and perspective
//! photos (`e1.jpg`..). They are unpacked once into `$PANOLOC_HOME/data/geovisio`.

use std::fs::{self, File};
use std::io::BufReader;
use std::path::{Path, PathBuf};

use anyhow::Context;
use flate2::read::GzDecoder;

use crate::fetch::{self, Pin};

const GEOVISIO_SDIST: Pin = Pin {
    url: "https://files.pythonhosted.org/packages/b8/35/936b94667862cf581762033911c9b244baab1c4096623212fdbce4d7b967/geovisio-2.15.1.tar.gz",
    file_name: "geovisio-2.15.1.tar.gz",
    size: 33_456_663,
    sha256: "939f5243cdfe236502f23e6abc4b058c5287d4cb2d9b757e212fc698333d0eea",
};

const MEMBER_PREFIX: &str = "geovisio-2.15.1/tests/data/";

/// Written last, so its presence means the folder is complete.
const COMPLETE_MARKER: &str = ".complete";

/// The folder holding the geovisio test images, fetching and unpacking them if needed.
pub fn ensure_geovisio() -> anyhow::Result<PathBuf> {
    ensure_geovisio_in(&crate::home::data_dir())
}

/// Like [`ensure_geovisio`], under `data_dir` instead of the default cache.
pub fn ensure_geovisio_in(data_dir: &Path) -> anyhow::Result<PathBuf> {
    let dest = data_dir.join("geovisio");
    if dest.join(COMPLETE_MARKER).exists() {
        return Ok(dest);
    }
    fs::create_dir_all(data_dir).with_context(|| format!("creating {}", data_dir.display()))?;
    let lock = File::create(data_dir.join(".lock")).context("creating the data cache lock")?;
    lock.lock().context("locking the data cache")?;
    if dest.join(COMPLETE_MARKER).exists() {
        return Ok(dest);
    }
    let downloads = data_dir.join("downloads");
    let sdist = fetch::fetch_pinned(&GEOVISIO_SDIST, &downloads)?;
    fs::create_dir_all(&dest)?;
    let file = File::open(&sdist).with_context(|| format!("opening {}", sdist.display()))?;
    let mut archive = tar::Archive::new(GzDecoder::new(BufReader::new(file)));
    for entry in archive.entries().context("reading the geovisio sdist")? {
        let mut entry = entry.context("reading the geovisio sdist")?;
        let path = entry.path()?.into_owned();
        let Some(name) = path.to_str().and_then(|p| p.strip_prefix(MEMBER_PREFIX)) else {
            continue;
        };
        // Only plain files directly in tests/data; nothing that could escape `dest`.
        if name.is_empty() || name.contains('/') || !entry.header().entry_type().is_file() {
            continue;
        }
        let out = dest.join(name);
        crate::durable::write_atomic(&out, |f| {
            std::io::copy(&mut entry, f)?;
            Ok(())
        })?;
    }
    crate::durable::write_atomic(&dest.join(COMPLETE_MARKER), |_| Ok(()))?;
    fs::remove_file(&sdist).ok();
    Ok(dest)
}
