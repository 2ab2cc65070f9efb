//! Pixel operations shared by the encoder's preprocessing and the panorama windows.

use anyhow::bail;
use fast_image_resize::{FilterType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;

/// A resampling filter; each scales its support when downsampling, as Pillow's do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ResizeFilter {
    /// Triangle filter (Pillow's `BILINEAR`, which produced the reference tensors).
    #[default]
    Bilinear,
    /// Bicubic, a = -0.5 (Catmull-Rom).
    Bicubic,
    /// Lanczos with 3 lobes.
    Lanczos3,
}

impl ResizeFilter {
    pub fn name(self) -> &'static str {
        match self {
            Self::Bilinear => "bilinear",
            Self::Bicubic => "bicubic",
            Self::Lanczos3 => "lanczos3",
        }
    }

    fn algorithm(self) -> ResizeAlg {
        ResizeAlg::Convolution(match self {
            Self::Bilinear => FilterType::Bilinear,
            Self::Bicubic => FilterType::CatmullRom,
            Self::Lanczos3 => FilterType::Lanczos3,
        })
    }
}

/// A source region to resize instead of the whole image: (left, top, width, height) in pixels.
pub type SourceBox = (f64, f64, f64, f64);

/// Resizes `image` (or its `crop` region) to `width x height`, reading the source in place.
pub fn resize(
    image: &RgbImage,
    width: u32,
    height: u32,
    filter: ResizeFilter,
    crop: Option<SourceBox>,
) -> anyhow::Result<RgbImage> {
    if image.width() == 0 || image.height() == 0 {
        bail!("image is empty ({}x{})", image.width(), image.height());
    }
    let mut dst = RgbImage::new(width, height);
    let mut options = ResizeOptions::new().resize_alg(filter.algorithm());
    if let Some((left, top, w, h)) = crop {
        options = options.crop(left, top, w, h);
    }
    Resizer::new().resize(image, &mut dst, &options)?;
    Ok(dst)
}

/// Copies `width x height` pixels from (x, y), wrapping columns past the right edge.
pub fn crop_wrapped(image: &RgbImage, x: u32, y: u32, width: u32, height: u32) -> RgbImage {
    let iw = image.width();
    RgbImage::from_fn(width, height, |u, v| *image.get_pixel((x + u) % iw, (y + v).min(image.height() - 1)))
}
