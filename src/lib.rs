//! panoloc: perspective-to-equirectangular visual place recognition (PanoVPR) as a service.
//!
//! The pipeline, one module each (see ARCHITECTURE.md): `weights` fetches and converts pretrained
//! networks, `encoder` turns images into descriptors.

pub mod demo_data;
pub mod encoder;
pub mod fetch;
pub mod gallery;
pub mod home;
pub mod imageops;
pub mod weights;
pub mod windows;
