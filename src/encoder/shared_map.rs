//! One forward pass per panorama for CNN backbones (Orhan et al.).
//!
//! Instead of encoding every window separately, run the CNN once over the whole 360° band,
//! cyclically padded by one window on each side so that windows at the seam see real context,
//! and let each window pool its own columns of the feature map. With N windows overlapping,
//! this costs about 1 + 2/8 band-widths of compute instead of N window-widths.

use anyhow::{bail, ensure};
use image::RgbImage;

use super::{Descriptor, Encoder, Features};
use crate::imageops::crop_wrapped;
use crate::weights::ModelKind;

/// The network's total stride: a feature-map column covers this many input pixels.
const CNN_STRIDE: u32 = 32;

impl Encoder {
    /// Encodes the windows of a full-circle `band` (its columns span 360°, wrapping at the edges).
    /// Each window is `(x, width)` in band pixels and may run past the right edge.
    ///
    /// The band is scaled so its height is the model's input height, like a window would be.
    /// CNN backbones only: a transformer's tokens attend globally, so they are encoded per window.
    pub fn encode_band_windows(&self, band: &RgbImage, windows: &[(u32, u32)]) -> anyhow::Result<Vec<Descriptor>> {
        if self.config.model == ModelKind::Dinov2S14 {
            bail!("{} is not a CNN: encode its windows one by one", self.config.model);
        }
        ensure!(band.width() > 0 && band.height() > 0, "band is empty");
        let Some(widest) = windows.iter().map(|w| w.1).max() else {
            return Ok(Vec::new());
        };
        ensure!(widest <= band.width(), "a window is wider than the band");
        let scale = f64::from(self.config.preprocess.height) / f64::from(band.height());
        // Scaled band width, rounded to whole feature-map columns so columns map back exactly.
        let scaled_width = round_to_stride(f64::from(band.width()) * scale);
        let scale_x = f64::from(scaled_width) / f64::from(band.width());
        let pad = round_to_stride(f64::from(widest) * scale_x);

        let mut preprocess = self.config.preprocess;
        preprocess.width = scaled_width;
        preprocess.center_crop = false;
        let scaled = preprocess.resize(band)?;
        let padded = crop_wrapped(&scaled, scaled_width - pad, 0, scaled_width + 2 * pad, scaled.height());
        preprocess.width = padded.width();
        let batch = preprocess.batch_resized(std::slice::from_ref(&padded), &self.device)?;
        let Features::Map(map) = self.backbone.forward_features(&batch)? else {
            bail!("{} returned tokens, not a feature map", self.config.model);
        };

        let columns = map.dim(3)?;
        let mut descriptors = Vec::with_capacity(windows.len());
        for &(x, width) in windows {
            // Pixel range in the padded, scaled band, then the feature-map columns it covers.
            let start = f64::from(x % band.width()) * scale_x + f64::from(pad);
            let end = start + f64::from(width) * scale_x;
            let first = (start / f64::from(CNN_STRIDE)).round() as usize;
            let last = ((end / f64::from(CNN_STRIDE)).round() as usize).clamp(first + 1, columns);
            let window_map = map.narrow(3, first, last - first)?;
            let values = self.config.aggregator.apply(&Features::Map(window_map))?.flatten_all()?.to_vec1()?;
            descriptors.push(Descriptor { encoder: self.id.clone(), values });
        }
        Ok(descriptors)
    }
}

fn round_to_stride(pixels: f64) -> u32 {
    ((pixels / f64::from(CNN_STRIDE)).round() as u32).max(1) * CNN_STRIDE
}
