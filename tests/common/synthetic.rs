//! Synthetic panoramas for the store tests: image bytes, metadata and one descriptor per window,
//! added without an encoder.

use panoloc::gallery::{IndexedPanorama, PanoramaMeta, Upload};
use panoloc::windows::Window;

/// A panorama's stored bytes, metadata and window descriptors.
pub struct SyntheticPanorama {
    pub bytes: Vec<u8>,
    pub sha256: String,
    pub external_id: Option<String>,
    pub position: Option<(f64, f64)>,
    pub descriptors: Vec<Vec<f32>>,
}

impl SyntheticPanorama {
    pub fn new(
        bytes: Vec<u8>,
        external_id: Option<&str>,
        position: Option<(f64, f64)>,
        descriptors: Vec<Vec<f32>>,
    ) -> Self {
        let sha256 = panoloc::sha256::hex(&bytes[..]).unwrap();
        Self { bytes, sha256, external_id: external_id.map(str::to_owned), position, descriptors }
    }

    fn meta(&self) -> PanoramaMeta {
        PanoramaMeta { external_id: self.external_id.clone(), position: self.position, ..Default::default() }
    }

    /// The panorama as the indexer adds it (2048x1024), with `plan`'s windows.
    pub fn indexed<'a>(&'a self, plan: &'a [Window], reserved_id: Option<i64>) -> IndexedPanorama<'a> {
        IndexedPanorama {
            meta: self.meta(),
            width: 2048,
            height: 1024,
            image_bytes: &self.bytes,
            image_extension: "bin",
            image_sha256: self.sha256.clone(),
            windows: plan,
            descriptors: &self.descriptors,
            reserved_id,
            local_features: None,
        }
    }

    /// The panorama as an admin upload queues it.
    pub fn upload(&self) -> Upload<'_> {
        Upload {
            meta: self.meta(),
            image_bytes: &self.bytes,
            image_extension: "bin",
            image_sha256: self.sha256.clone(),
        }
    }
}
