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
use image::metadata::Orientation;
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

/// An image whose header declares more pixels than allowed, or whose decoded samples would take more
/// bytes than the budget (`decoded_bytes`); nothing was decoded. Callers that answer "too large"
/// rather than "bad image" look for it with `downcast_ref`.
#[derive(Debug, thiserror::Error)]
#[error("{}", self.describe())]
pub struct TooManyPixels {
    pub width: u32,
    pub height: u32,
    pub limit: u64,
    /// (bytes the decoder would fill, the budget) when the bytes are what is over.
    pub decoded_bytes: Option<(u64, u64)>,
}

impl TooManyPixels {
    fn describe(&self) -> String {
        let Self { width, height, limit, decoded_bytes } = self;
        match decoded_bytes {
            None => format!("image is {width}x{height}, more than the limit of {limit} pixels"),
            Some((bytes, budget)) => format!(
                "image is {width}x{height} and decodes to {bytes} bytes (16-bit samples and alpha count), more \
                 than the budget of {budget} bytes"
            ),
        }
    }
}

/// Bytes a decoder may fill per pixel of the pixel budget (RGBA8 at the budget): 16-bit samples
/// and alpha count against it. PNGs that are not interlaced never reach it: they are read row by
/// row straight into RGB8 ([`decode_png_rows`]).
pub const DECODED_BYTES_PER_BUDGET_PIXEL: u64 = 4;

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
    if ImageKind::sniff(&bytes) == Some(ImageKind::Png)
        && let Some(image) = decode_png_rows(&bytes, max_pixels)?
    {
        return Ok(image);
    }
    let reader = ImageReader::new(Cursor::new(&bytes[..])).with_guessed_format().context("reading image")?;
    decode_with(reader, max_pixels)
}

/// The bytes decoding `bytes` would fill (width x height x the decoder's bytes a pixel, 16-bit
/// samples and alpha counted), read from its header alone; None when the header does not say.
/// The server sends photos that are costly to decode to a lane of their own (`api::localize`).
pub fn decoded_bytes(bytes: &[u8]) -> Option<u64> {
    let bytes = without_png_ancillary_blobs(bytes);
    let reader = ImageReader::new(Cursor::new(&bytes[..])).with_guessed_format().ok()?;
    reader.format()?;
    Some(reader.into_decoder().ok()?.total_bytes())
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
        return Err(TooManyPixels { width: w, height: h, limit: max_pixels, decoded_bytes: None }.into());
    }
    let budget = max_pixels.saturating_mul(DECODED_BYTES_PER_BUDGET_PIXEL);
    if decoder.total_bytes() > budget {
        let decoded_bytes = Some((decoder.total_bytes(), budget));
        return Err(TooManyPixels { width: w, height: h, limit: max_pixels, decoded_bytes }.into());
    }
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    // RGB8 first: the rotation then copies 3 bytes a pixel, not the decoder's 8.
    let mut image = DynamicImage::ImageRgb8(DynamicImage::from_decoder(decoder).context("decoding image")?.into_rgb8());
    image.apply_orientation(orientation);
    Ok(image.into_rgb8())
}

/// A PNG that is not interlaced, decoded a row at a time into its oriented place in an RGB8
/// buffer: the only full-size allocation is the result, whatever the bit depth and channels
/// (a 16-bit RGBA image would take 8 bytes a pixel in the image crate's buffer, then as much
/// again for a rotation). The same pixels as the image crate's decode, `into_rgb8` and orientation
/// (EXPAND as it sets it, its rounding of 16-bit samples, alpha dropped). None: interlaced, for
/// the general path.
fn decode_png_rows(bytes: &[u8], max_pixels: u64) -> anyhow::Result<Option<RgbImage>> {
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().context("decoding image")?;
    let info = reader.info();
    let (w, h) = (info.width, info.height);
    if info.interlaced {
        return Ok(None);
    }
    if w == 0 || h == 0 {
        bail!("image has no pixels ({w}x{h})");
    }
    if u64::from(w) * u64::from(h) > max_pixels {
        return Err(TooManyPixels { width: w, height: h, limit: max_pixels, decoded_bytes: None }.into());
    }
    let orientation =
        info.exif_metadata.as_deref().and_then(Orientation::from_exif_chunk).unwrap_or(Orientation::NoTransforms);
    let (color, depth) = reader.output_color_type();
    let channels = color.samples();
    let wide = depth == png::BitDepth::Sixteen;
    let sample = |row: &[u8], i: usize| -> u8 {
        if wide {
            // The image crate's u16 -> u8: round(v * 255 / 65535).
            ((u32::from(u16::from_be_bytes([row[2 * i], row[2 * i + 1]])) + 128) / 257) as u8
        } else {
            row[i]
        }
    };
    let place = Placement::new(orientation, w, h);
    let mut out = vec![0u8; w as usize * h as usize * 3];
    let mut y = 0u32;
    while let Some(row) = reader.next_row().context("decoding image")? {
        anyhow::ensure!(y < h, "more rows than the header declares");
        let row = row.data();
        for x in 0..w as usize {
            let at = x * channels;
            let rgb = match channels {
                1 | 2 => [sample(row, at); 3],
                _ => [sample(row, at), sample(row, at + 1), sample(row, at + 2)],
            };
            let to = place.index(x as u32, y) * 3;
            out[to..to + 3].copy_from_slice(&rgb);
        }
        y += 1;
    }
    anyhow::ensure!(y == h, "decoding image: {y} of {h} rows");
    let (ow, oh) = place.dimensions;
    Ok(Some(RgbImage::from_raw(ow, oh, out).expect("the buffer fits the oriented size")))
}

/// Where an EXIF orientation puts source pixel (x, y) of a `w` x `h` image, as image's
/// `apply_orientation` does (rotations are clockwise, a flip follows its rotation).
struct Placement {
    orientation: Orientation,
    w: usize,
    h: usize,
    dimensions: (u32, u32),
}

impl Placement {
    fn new(orientation: Orientation, w: u32, h: u32) -> Self {
        let turned = matches!(
            orientation,
            Orientation::Rotate90 | Orientation::Rotate270 | Orientation::Rotate90FlipH | Orientation::Rotate270FlipH
        );
        let dimensions = if turned { (h, w) } else { (w, h) };
        Self { orientation, w: w as usize, h: h as usize, dimensions }
    }

    /// The pixel index in the oriented image.
    fn index(&self, x: u32, y: u32) -> usize {
        let (x, y, w, h) = (x as usize, y as usize, self.w, self.h);
        let (ox, oy) = match self.orientation {
            Orientation::NoTransforms => (x, y),
            Orientation::Rotate90 => (h - 1 - y, x),
            Orientation::Rotate180 => (w - 1 - x, h - 1 - y),
            Orientation::Rotate270 => (y, w - 1 - x),
            Orientation::FlipHorizontal => (w - 1 - x, y),
            Orientation::FlipVertical => (x, h - 1 - y),
            Orientation::Rotate90FlipH => (y, x),
            Orientation::Rotate270FlipH => (h - 1 - y, w - 1 - x),
        };
        oy * self.dimensions.0 as usize + ox
    }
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
    fn the_decoded_bytes_are_read_from_the_header_with_16_bit_samples_and_alpha_counted() {
        let rgb = RgbImage::from_pixel(40, 30, image::Rgb([1, 2, 3]));
        assert_eq!(decoded_bytes(&png_bytes(&rgb)), Some(40 * 30 * 3));
        let rgba16 = DynamicImage::ImageRgba16(image::ImageBuffer::from_pixel(40, 30, image::Rgba([9u16; 4])));
        let mut png = Vec::new();
        rgba16.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert_eq!(decoded_bytes(&png), Some(40 * 30 * 8));
        let mut jpeg = Vec::new();
        rgb.write_to(&mut Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
        assert_eq!(decoded_bytes(&jpeg), Some(40 * 30 * 3));
        assert_eq!(decoded_bytes(b"not an image at all"), None);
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

    /// A TIFF-structured EXIF block (big-endian) with one tag: Orientation = `n`.
    fn exif_orientation(n: u16) -> Vec<u8> {
        let mut exif = b"MM\0\x2a\0\0\0\x08".to_vec();
        exif.extend_from_slice(&1u16.to_be_bytes());
        exif.extend_from_slice(&[0x01, 0x12, 0, 3, 0, 0, 0, 1]);
        exif.extend_from_slice(&n.to_be_bytes());
        exif.extend_from_slice(&[0, 0, 0, 0, 0, 0]);
        exif
    }

    /// The image crate's own decode, orientation and conversion: what `decode_png_rows` must match.
    fn decoded_by_the_image_crate(png: &[u8]) -> RgbImage {
        let mut decoder = ImageReader::new(Cursor::new(png)).with_guessed_format().unwrap().into_decoder().unwrap();
        let orientation = decoder.orientation().unwrap();
        let mut image = DynamicImage::from_decoder(decoder).unwrap();
        image.apply_orientation(orientation);
        image.into_rgb8()
    }

    #[test]
    fn pngs_of_every_depth_and_orientation_decode_row_by_row_to_the_image_crates_pixels() {
        let (w, h) = (7u32, 5u32);
        let v = |x: u32, y: u32, c: u32| ((x * 7919 + y * 104_729 + c * 31_337) % 65_536) as u16;
        let rgba16 = image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
            image::Rgba([v(x, y, 0), v(x, y, 1), v(x, y, 2), v(x, y, 3)])
        });
        let base = DynamicImage::ImageRgba16(rgba16);
        let images = [
            DynamicImage::ImageLuma8(base.to_luma8()),
            DynamicImage::ImageLumaA8(base.to_luma_alpha8()),
            DynamicImage::ImageRgb8(base.to_rgb8()),
            DynamicImage::ImageRgba8(base.to_rgba8()),
            DynamicImage::ImageLuma16(base.to_luma16()),
            DynamicImage::ImageLumaA16(base.to_luma_alpha16()),
            DynamicImage::ImageRgb16(base.to_rgb16()),
            base.clone(),
        ];
        let mut pngs: Vec<Vec<u8>> = images
            .iter()
            .map(|image| {
                let mut out = Vec::new();
                image.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
                out
            })
            .collect();
        // A 4-bit palette with transparency: EXPAND makes it RGBA.
        let mut indexed = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut indexed, w, h);
            encoder.set_color(png::ColorType::Indexed);
            encoder.set_depth(png::BitDepth::Four);
            encoder.set_palette((0..16u8).flat_map(|i| [i * 16, 255 - i * 16, i * 5]).collect::<Vec<_>>());
            encoder.set_trns(vec![0u8, 128, 255]);
            let mut writer = encoder.write_header().unwrap();
            let row = w.div_ceil(2) as usize;
            writer.write_image_data(&(0..row * h as usize).map(|i| (i * 37 % 256) as u8).collect::<Vec<_>>()).unwrap();
        }
        pngs.push(indexed);
        for (kind, png) in pngs.iter().enumerate() {
            for n in 1..=8 {
                let png = with_chunk(png, b"eXIf", &exif_orientation(n));
                let rows = decode_png_rows(&png, DEFAULT_MAX_PIXELS).unwrap().expect("not interlaced");
                assert_eq!(rows, decoded_by_the_image_crate(&png), "image {kind}, orientation {n}");
                assert_eq!(decode_image(&png, DEFAULT_MAX_PIXELS).unwrap(), rows);
            }
        }
        let err = decode_png_rows(&pngs[7], 34).unwrap_err();
        assert!(err.downcast_ref::<TooManyPixels>().is_some(), "{err}");
    }

    #[test]
    fn a_decoder_buffer_past_the_byte_budget_is_refused_before_decoding() {
        // The general path (an interlaced PNG takes it) with 16-bit RGBA: 8 bytes a pixel.
        let image = DynamicImage::ImageRgba16(image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_pixel(
            4,
            4,
            image::Rgba([9, 8, 7, 6]),
        ));
        let mut png = Vec::new();
        image.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let general = |max_pixels| {
            decode_with(ImageReader::new(Cursor::new(&png[..])).with_guessed_format().unwrap(), max_pixels)
        };
        assert!(general(32).is_ok(), "128 bytes fit 32 pixels' budget");
        let err = general(16).unwrap_err();
        let big = err.downcast_ref::<TooManyPixels>().unwrap_or_else(|| panic!("{err}"));
        assert_eq!(big.decoded_bytes, Some((128, 64)));
        assert!(err.to_string().contains("16-bit samples and alpha count"), "{err}");
        // Row by row it fits 16 pixels: it never fills 8 bytes a pixel.
        assert_eq!(decode_image(&png, 16).unwrap(), image.to_rgb8());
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
