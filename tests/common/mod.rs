//! Shared helpers for the integration tests: reference fixtures and real demo images.
#![allow(dead_code)]

pub mod openapi;
pub mod pg_cluster;
pub mod postgres;
pub mod server;
pub mod synthetic;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

/// A reference tensor from `tests/fixtures` (see its README for what produced each).
pub fn fixture(name: &str) -> Tensor {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    Tensor::read_npy(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// A file of the geovisio test data, fetched on first use.
pub fn geovisio(name: &str) -> PathBuf {
    panoloc::demo_data::ensure_geovisio().expect("fetching the geovisio demo data").join(name)
}

/// Cosine similarity of two equal-length vectors.
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb: f32 = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (na * nb)
}

pub fn cpu() -> Device {
    Device::Cpu
}

/// The five geovisio 360° panoramas (5760x2880, EXIF GPS, GPano heading), a few metres apart.
pub fn geovisio_panoramas() -> Vec<PathBuf> {
    (1..=5).map(|i| geovisio(&format!("{i}.jpg"))).collect()
}

/// The product's default encoder (`panoloc index` with no encoder flag).
pub fn default_encoder_config() -> panoloc::encoder::EncoderConfig {
    panoloc::encoder::EncoderConfig::product_default()
}

/// The product's default gallery configuration for `encoder`.
pub fn default_gallery_config(encoder: &panoloc::encoder::EncoderConfig) -> panoloc::gallery::GalleryConfig {
    use panoloc::windows::WindowConfig;
    panoloc::gallery::GalleryConfig {
        encoder: encoder.id(),
        windows: WindowConfig::product_default(encoder.preprocess.width, encoder.preprocess.height),
        dtype: panoloc::gallery::Dtype::F32,
    }
}

/// A small deterministic generator (64-bit LCG), so tests need no extra crates.
pub struct Lcg(pub u64);

impl Lcg {
    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }
}
