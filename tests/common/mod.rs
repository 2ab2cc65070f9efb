//! Shared helpers for the integration tests: reference fixtures and real demo images.
#![allow(dead_code)]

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
