//! From image bytes to the normalised tensor a backbone eats.
//!
//! Decoding applies the EXIF orientation and refuses images beyond a pixel budget before any
//! pixel is allocated. Resizing uses a stated filter (bilinear with antialiasing by default, like
//! Pillow's `BILINEAR`, which produced the reference tensors) and keeps the whole image unless a
//! centre crop is asked for.

use std::io::Cursor;
use std::path::Path;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use image::{DynamicImage, ImageDecoder, ImageReader, RgbImage};

use crate::image_kind::ImageKind;
use crate::imageops;

/// ImageNet statistics, applied after scaling pixels to [0, 1].
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Decoded images above this many pixels are refused (a 30k x 30k PNG header must not allocate).
pub const DEFAULT_MAX_PIXELS: u64 = 64 * 1024 * 1024;

pub use crate::imageops::ResizeFilter;

/// How an image becomes a model input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preprocess {
    pub width: u32,
    pub height: u32,
    pub filter: ResizeFilter,
    /// Crop the largest centred region of the target aspect first, instead of stretching.
    pub center_crop: bool,
}

impl Preprocess {
    /// Resizes (and optionally crops) `image` to the model input, as RGB8.
    pub fn resize(&self, image: &RgbImage) -> anyhow::Result<RgbImage> {
        let crop = self.center_crop.then(|| centre_crop_box(image.width(), image.height(), self.width, self.height));
        imageops::resize(image, self.width, self.height, self.filter, crop)
    }

    /// Resizes each image and stacks them into a normalised [B, 3, H, W] f32 tensor.
    pub fn batch(&self, images: &[RgbImage], device: &Device) -> anyhow::Result<Tensor> {
        let resized = images.iter().map(|image| self.resize(image)).collect::<anyhow::Result<Vec<_>>>()?;
        self.batch_resized(&resized, device)
    }

    /// Stacks images already at the input size into a normalised [B, 3, H, W] f32 tensor.
    pub fn batch_resized(&self, images: &[RgbImage], device: &Device) -> anyhow::Result<Tensor> {
        let plane = (self.width * self.height) as usize;
        let mut data = vec![0f32; images.len() * 3 * plane];
        for (image, out) in images.iter().zip(data.chunks_exact_mut(3 * plane)) {
            if image.dimensions() != (self.width, self.height) {
                bail!("image is {}x{}, expected {}x{}", image.width(), image.height(), self.width, self.height);
            }
            normalise_into(image, out);
        }
        let shape = (images.len(), 3, self.height as usize, self.width as usize);
        Ok(Tensor::from_vec(data, shape, device)?)
    }
}

/// The largest box of aspect `tw:th` centred in a `w x h` image, as (left, top, width, height).
fn centre_crop_box(w: u32, h: u32, tw: u32, th: u32) -> (f64, f64, f64, f64) {
    let (w, h) = (w as f64, h as f64);
    let target = tw as f64 / th as f64;
    let (cw, ch) = if w / h > target { (h * target, h) } else { (w, w / target) };
    ((w - cw) / 2.0, (h - ch) / 2.0, cw, ch)
}

/// Writes `image` as CHW planes, scaled to [0, 1] then ImageNet-normalised.
fn normalise_into(image: &RgbImage, out: &mut [f32]) {
    let plane = (image.width() * image.height()) as usize;
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * IMAGENET_STD[c]));
    let shift: [f32; 3] = std::array::from_fn(|c| IMAGENET_MEAN[c] / IMAGENET_STD[c]);
    for (i, px) in image.as_raw().chunks_exact(3).enumerate() {
        r[i] = px[0] as f32 * scale[0] - shift[0];
        g[i] = px[1] as f32 * scale[1] - shift[1];
        b[i] = px[2] as f32 * scale[2] - shift[2];
    }
}

/// An image whose header declares more pixels than allowed; nothing was decoded. Callers that
/// answer "too large" rather than "bad image" look for it with `downcast_ref`.
#[derive(Debug, thiserror::Error)]
#[error("image is {width}x{height}, more than the limit of {limit} pixels")]
pub struct TooManyPixels {
    pub width: u32,
    pub height: u32,
    pub limit: u64,
}

/// Decodes an encoded image (JPEG, PNG or WebP), applies its EXIF orientation and converts it to RGB.
///
/// Refuses images whose header declares more than `max_pixels` before decoding any pixel. A HEIC
/// photo is refused with [`HEIF_UNSUPPORTED`](crate::image_kind::HEIF_UNSUPPORTED), which says how
/// to convert it.
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> anyhow::Result<RgbImage> {
    if ImageKind::sniff(bytes) == Some(ImageKind::Heif) {
        bail!(crate::image_kind::HEIF_UNSUPPORTED);
    }
    if bytes.starts_with(&[0xFF, 0xD8]) && !jpeg_has_end(bytes) {
        // The JPEG decoder fills missing scan data with grey instead of failing.
        bail!("truncated JPEG: no end-of-image marker after the last scan");
    }
    let bytes = without_png_ancillary_blobs(bytes);
    let reader = ImageReader::new(Cursor::new(&bytes[..])).with_guessed_format().context("reading image")?;
    decode_with(reader, max_pixels)
}

/// PNG chunks that are dropped before decoding: the ICC profile and the text chunks. They are never
/// used (pixels are read as sRGB), and a compressed one can inflate to hundreds of MiB (the `png`
/// crate bounds it only by the 512 MiB allocation limit), holding a decode thread for a second or more.
const PNG_DROPPED_CHUNKS: [&[u8; 4]; 4] = [b"iCCP", b"zTXt", b"iTXt", b"tEXt"];

/// `bytes` without [`PNG_DROPPED_CHUNKS`] when it is a PNG that has any (borrowed otherwise). A PNG
/// whose chunk lengths run past its end is left as it is, for the decoder to refuse.
pub fn without_png_ancillary_blobs(bytes: &[u8]) -> std::borrow::Cow<'_, [u8]> {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    if !bytes.starts_with(SIGNATURE) {
        return bytes.into();
    }
    // (start, end) of every chunk, length + type + data + CRC.
    let mut chunks = Vec::new();
    let mut at = SIGNATURE.len();
    while at + 12 <= bytes.len() {
        let len = u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        let Some(end) = (at + 12).checked_add(len).filter(|&end| end <= bytes.len()) else {
            return bytes.into();
        };
        chunks.push((at, end));
        at = end;
    }
    let dropped = |&(start, _): &(usize, usize)| PNG_DROPPED_CHUNKS.iter().any(|t| &bytes[start + 4..start + 8] == *t);
    if !chunks.iter().any(dropped) {
        return bytes.into();
    }
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(SIGNATURE);
    for chunk in chunks.iter().filter(|c| !dropped(c)) {
        out.extend_from_slice(&bytes[chunk.0..chunk.1]);
    }
    out.extend_from_slice(&bytes[at..]);
    out.into()
}

/// Whether an end-of-image marker follows the last start-of-scan. Entropy-coded data stuffs every
/// 0xFF byte, so a real EOI cannot appear inside a scan; trailing bytes after EOI are allowed.
fn jpeg_has_end(bytes: &[u8]) -> bool {
    let last_scan = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    let eoi = bytes.windows(2).rposition(|w| w == [0xFF, 0xD9]);
    matches!((last_scan, eoi), (Some(s), Some(e)) if e > s)
}

/// Reads and decodes an image file; see [`decode_image`].
pub fn open_image(path: &Path, max_pixels: u64) -> anyhow::Result<RgbImage> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    decode_image(&bytes, max_pixels).with_context(|| format!("decoding {}", path.display()))
}

fn decode_with<R: std::io::BufRead + std::io::Seek>(
    reader: ImageReader<R>,
    max_pixels: u64,
) -> anyhow::Result<RgbImage> {
    if reader.format().is_none() {
        bail!("not a JPEG, PNG or WebP image");
    }
    let mut decoder = reader.into_decoder().context("not a decodable image")?;
    let (w, h) = decoder.dimensions();
    if w == 0 || h == 0 {
        bail!("image has no pixels ({w}x{h})");
    }
    if u64::from(w) * u64::from(h) > max_pixels {
        return Err(TooManyPixels { width: w, height: h, limit: max_pixels }.into());
    }
    let orientation = decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut image = DynamicImage::from_decoder(decoder).context("decoding image")?;
    image.apply_orientation(orientation);
    Ok(image.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(image: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        image.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
        out
    }

    /// `png` with a chunk of `kind` holding `data` inserted after IHDR.
    fn with_chunk(png: &[u8], kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
        let ihdr_end = 8 + 12 + 13;
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        let mut out = png[..ihdr_end].to_vec();
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&crc.sum().to_be_bytes());
        out.extend_from_slice(&png[ihdr_end..]);
        out
    }

    #[test]
    fn a_png_whose_icc_profile_inflates_to_512_mib_decodes_at_once() {
        use std::io::Write;
        let image = RgbImage::from_fn(64, 32, |x, y| image::Rgb([x as u8 * 4, y as u8 * 8, 100]));
        let png = png_bytes(&image);
        // An iCCP chunk: name, NUL, compression 0, then zlib of 512 MiB of zeros (about 512 KiB).
        let mut zlib = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        let zeros = vec![0u8; 1 << 20];
        for _ in 0..512 {
            zlib.write_all(&zeros).unwrap();
        }
        let mut iccp = b"bomb\0\0".to_vec();
        iccp.extend_from_slice(&zlib.finish().unwrap());
        let bomb = with_chunk(&png, b"iCCP", &iccp);
        let bomb = with_chunk(&bomb, b"zTXt", &iccp);
        assert!(bomb.len() < 2 << 20, "{} bytes", bomb.len());
        let start = std::time::Instant::now();
        let decoded = decode_image(&bomb, DEFAULT_MAX_PIXELS).unwrap();
        let took = start.elapsed();
        assert_eq!(decoded, image);
        // Inflating the profile took 1.2 s on the code before the cap; the pixels take microseconds.
        assert!(took < std::time::Duration::from_millis(300), "decoding took {took:?}");
        assert!(matches!(without_png_ancillary_blobs(&png), std::borrow::Cow::Borrowed(_)), "nothing to drop");
    }

    #[test]
    fn normalisation_matches_imagenet_formula() {
        let image = RgbImage::from_pixel(2, 1, image::Rgb([255, 128, 0]));
        let mut out = vec![0f32; 6];
        normalise_into(&image, &mut out);
        let expect = |v: f32, c: usize| (v / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        for (got, want) in out.iter().zip([
            expect(255., 0),
            expect(255., 0),
            expect(128., 1),
            expect(128., 1),
            expect(0., 2),
            expect(0., 2),
        ]) {
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
    }

    #[test]
    fn centre_crop_keeps_the_middle() {
        assert_eq!(centre_crop_box(400, 200, 224, 224), (100.0, 0.0, 200.0, 200.0));
        assert_eq!(centre_crop_box(200, 400, 224, 224), (0.0, 100.0, 200.0, 200.0));
    }

    #[test]
    fn batch_has_model_shape() {
        let pre = Preprocess { width: 32, height: 16, filter: ResizeFilter::Bilinear, center_crop: false };
        let images = vec![RgbImage::from_pixel(100, 50, image::Rgb([10, 20, 30])); 3];
        let t = pre.batch(&images, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[3, 3, 16, 32]);
    }

    #[test]
    fn decode_refuses_garbage_and_oversized_images() {
        assert!(decode_image(b"", DEFAULT_MAX_PIXELS).is_err());
        assert!(decode_image(b"definitely not an image", DEFAULT_MAX_PIXELS).is_err());
        let mut jpeg = Vec::new();
        RgbImage::from_pixel(64, 48, image::Rgb([10, 200, 30]))
            .write_to(&mut Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
            .unwrap();
        assert!(decode_image(&jpeg, DEFAULT_MAX_PIXELS).is_ok());
        let err = decode_image(&jpeg[..jpeg.len() * 2 / 3], DEFAULT_MAX_PIXELS).unwrap_err();
        assert!(err.to_string().contains("truncated"), "{err}");
        jpeg.extend_from_slice(b"trailing bytes after EOI");
        assert!(decode_image(&jpeg, DEFAULT_MAX_PIXELS).is_ok());
        let png = png_bytes(&RgbImage::new(64, 64));
        assert!(decode_image(&png[..png.len() / 2], DEFAULT_MAX_PIXELS).is_err(), "truncated PNG");
        let err = decode_image(&png, 1000).unwrap_err();
        assert!(err.to_string().contains("more than the limit"), "{err}");
        assert_eq!(decode_image(&png, DEFAULT_MAX_PIXELS).unwrap().dimensions(), (64, 64));
    }
}
