//! panoloc: perspective-to-equirectangular visual place recognition (PanoVPR) as a service.
//!
//! The pipeline, one module each (see ARCHITECTURE.md): `weights` fetches and converts pretrained
//! networks, `encoder` turns images into descriptors, `windows` cuts panoramas into views,
//! `indexer` fills the `gallery`, `search` ranks its panoramas, and `localize` answers a photo.

pub mod api;
pub mod capture_time;
pub(crate) mod csv_table;
pub mod demo_data;
pub mod durable;
pub mod encoder;
pub mod eval;
pub mod fetch;
#[cfg(test)]
mod fuzz;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod gallery;
pub mod geo;
pub mod home;
pub mod image_kind;
pub mod imageops;
pub mod indexer;
pub(crate) mod kernels;
pub mod lens;
pub mod localize;
pub mod migrate;
pub mod pgstore;
pub mod phase;
pub mod photo_exif;
pub mod progress;
pub mod rerank;
pub mod rng;
pub mod search;
pub mod sha256;
pub mod train;
pub mod weights;
pub mod windows;
