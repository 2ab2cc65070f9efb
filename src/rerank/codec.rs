//! How re-ranking writes and reads a gallery's local features: the pinned projection and int8
//! quantisation of a [`LocalLayout`], to and from the blobs the store keeps (`gallery::local`).

use anyhow::{Context, ensure};

use super::{LOCAL_DIM, LocalFeatures, PROJECTION_SEED, Projection, dequantize, quantize};
use crate::encoder::EncoderId;
use crate::gallery::LocalLayout;

/// A layout with its projection.
#[derive(Debug, Clone)]
pub struct LocalCodec {
    layout: LocalLayout,
    projection: Projection,
}

impl LocalCodec {
    /// The pinned codec for `encoder`'s `in_dim`-d patch features on `grid` (`rp64-s1`).
    pub fn pinned(encoder: EncoderId, in_dim: usize, grid: (usize, usize)) -> Self {
        let dim = LOCAL_DIM.min(in_dim);
        let layout = LocalLayout { encoder, projection: format!("rp{dim}-s{PROJECTION_SEED}"), in_dim, dim, grid };
        Self { projection: Projection::pinned(in_dim), layout }
    }

    /// The codec of a stored layout; refused when it is another encoder's or not the pinned projection.
    pub fn for_layout(layout: &LocalLayout, encoder: &EncoderId) -> anyhow::Result<Self> {
        encoder.ensure_same(&layout.encoder).context("the gallery's local features")?;
        let codec = Self::pinned(layout.encoder.clone(), layout.in_dim, layout.grid);
        ensure!(&codec.layout == layout, "local features {layout:?} are not the pinned projection {:?}", codec.layout);
        Ok(codec)
    }

    pub fn layout(&self) -> &LocalLayout {
        &self.layout
    }

    pub fn projection(&self) -> &Projection {
        &self.projection
    }

    /// One panorama's blob: its windows' patch features (`windows[i]` is window i's
    /// [rows*cols, in_dim] patches) projected and quantised. Writers keep it (a retry after a full
    /// disk needs no re-encoding) and hand it to the store with the panorama.
    pub fn encode_panorama(&self, windows: &[Vec<f32>]) -> anyhow::Result<Vec<u8>> {
        let layout = &self.layout;
        let mut blob = layout.blob_header(windows.len())?;
        blob.reserve(windows.len() * layout.window_bytes());
        for patches in windows {
            ensure!(
                patches.len() == layout.grid.0 * layout.grid.1 * layout.in_dim,
                "a window's patches do not fill the grid"
            );
            let q = quantize(&self.projection.apply(patches, layout.grid));
            blob.extend(q.iter().map(|&b| b as u8));
        }
        Ok(blob)
    }

    /// A window's features from its stored values.
    pub fn decode_window(&self, values: &[i8]) -> LocalFeatures {
        dequantize(values, self.layout.grid, self.layout.dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn a_blob_decodes_to_the_projected_windows_and_other_encoders_are_refused() {
        let id = EncoderId("dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear".into());
        let codec = LocalCodec::pinned(id.clone(), 32, (2, 3));
        assert_eq!(codec.layout().window_bytes(), 2 * 3 * LOCAL_DIM.min(32));
        let mut rng = Rng::new(3);
        let windows: Vec<Vec<f32>> = (0..4).map(|_| (0..6 * 32).map(|_| rng.gaussian() as f32).collect()).collect();
        let blob = codec.encode_panorama(&windows).unwrap();
        codec.layout().check_blob(&blob, 4).unwrap();
        let w2 = codec.decode_window(&crate::gallery::local_values(&blob[codec.layout().window_range(2)]));
        let direct = codec.projection().apply(&windows[2], (2, 3));
        assert_eq!(w2.grid, (2, 3));
        for (a, b) in w2.values.iter().zip(&direct.values) {
            assert!((a - b).abs() < 0.02, "{a} against {b}");
        }
        assert!(LocalCodec::for_layout(codec.layout(), &id).is_ok());
        assert!(
            LocalCodec::for_layout(codec.layout(), &EncoderId("mobilenetv2/mean/224x224/bilinear".into())).is_err()
        );
        let unpinned = LocalLayout { projection: "rp64-s2".into(), ..codec.layout().clone() };
        assert!(LocalCodec::for_layout(&unpinned, &id).is_err());
    }
}
