//! What a query photo's EXIF says about how it was taken: its orientation and its lens.
//!
//! The decoder applies the orientation itself (`encoder::preprocess`); this reads it again, with
//! the focal length, so an answer can say what the photo covers beside the window that matched
//! it: a 4:3 photo at a 26 mm (35 mm) equivalent spans about 67° across its long side (the
//! equivalence is by the frame's diagonal, see `lens`), and a window of 60° FoV is then a fair match. JPEG, PNG, WebP and HEIF are read alike (kamadak-exif reads
//! every container), and a photo without EXIF simply has none of it.

use serde::Serialize;

/// The EXIF fields of a photo that matter for localizing it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhotoExif {
    /// EXIF orientation, 1 (upright) to 8.
    pub orientation: Option<u16>,
    /// The lens's focal length in mm (`FocalLength`).
    pub focal_length_mm: Option<f64>,
    /// The focal length a 36 x 24 mm frame would need for the same view (`FocalLengthIn35mmFilm`).
    pub focal_length_35mm: Option<f64>,
}

/// The photo as the answer describes it: its upright size and what its EXIF says.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PhotoInfo {
    /// Upright, after the EXIF orientation.
    pub width: u32,
    pub height: u32,
    pub orientation: Option<u16>,
    pub focal_length_mm: Option<f64>,
    pub focal_length_35mm: Option<f64>,
    /// Degrees across the upright photo's width, from the 35 mm equivalent focal length.
    pub horizontal_fov_deg: Option<f64>,
}

impl PhotoExif {
    /// Reads the EXIF of an encoded photo; missing or unreadable EXIF gives no fields.
    pub fn read(bytes: &[u8]) -> Self {
        let Ok(exif) = exif::Reader::new().read_from_container(&mut std::io::Cursor::new(bytes)) else {
            return Self::default();
        };
        let field = |tag| exif.get_field(tag, exif::In::PRIMARY).map(|f| &f.value);
        let positive = |v: f64| (v.is_finite() && v > 0.0).then_some(v);
        let orientation = match field(exif::Tag::Orientation) {
            Some(exif::Value::Short(v)) => v.first().copied().filter(|o| (1..=8).contains(o)),
            _ => None,
        };
        let focal_length_mm = match field(exif::Tag::FocalLength) {
            Some(exif::Value::Rational(v)) => v.first().map(|r| r.to_f64()).and_then(positive),
            _ => None,
        };
        // Zero means "unknown" in EXIF.
        let focal_length_35mm = match field(exif::Tag::FocalLengthIn35mmFilm) {
            Some(exif::Value::Short(v)) => v.first().map(|&f| f64::from(f)).and_then(positive),
            _ => None,
        };
        Self { orientation, focal_length_mm, focal_length_35mm }
    }

    /// The answer's description of a photo whose upright size is `width` x `height`.
    pub fn describe(&self, width: u32, height: u32) -> PhotoInfo {
        PhotoInfo {
            width,
            height,
            orientation: self.orientation,
            focal_length_mm: self.focal_length_mm,
            focal_length_35mm: self.focal_length_35mm,
            horizontal_fov_deg: self
                .focal_length_35mm
                .and_then(|f| crate::lens::PhotoFov::from_35mm_equivalent(f, width, height))
                .map(|fov| fov.horizontal_deg),
        }
    }
}

/// `jpeg` with an EXIF APP1 segment holding `orientation`, written as given (valid or not), right
/// after its SOI marker: the rotated photo a phone sends, made for the tests and the fuzzer's
/// seeds. kamadak-exif's writer lays out the TIFF structure.
pub fn jpeg_with_orientation(jpeg: &[u8], orientation: u16) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(jpeg.starts_with(&[0xFF, 0xD8]), "not a JPEG: no SOI marker");
    let field = exif::Field {
        tag: exif::Tag::Orientation,
        ifd_num: exif::In::PRIMARY,
        value: exif::Value::Short(vec![orientation]),
    };
    let mut writer = exif::experimental::Writer::new();
    writer.push_field(&field);
    let mut tiff = std::io::Cursor::new(Vec::new());
    writer.write(&mut tiff, false)?;
    let segment = [b"Exif\0\0".as_slice(), tiff.get_ref()].concat();
    // The length field counts itself and cannot pass 65535.
    let length = u16::try_from(segment.len() + 2)?;
    Ok([&jpeg[..2], &[0xFF, 0xE1], &length.to_be_bytes(), &segment, &jpeg[2..]].concat())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_orientation_spliced_into_a_jpeg_reads_back_and_the_image_still_decodes() {
        let mut jpeg = Vec::new();
        image::RgbImage::from_pixel(8, 4, image::Rgb([90, 120, 30]))
            .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
            .unwrap();
        for value in [1, 6, 8] {
            let rotated = jpeg_with_orientation(&jpeg, value).unwrap();
            assert_eq!(PhotoExif::read(&rotated).orientation, Some(value));
            assert_eq!(image::load_from_memory(&rotated).unwrap().width(), 8);
        }
        // Out of range: written as asked, then ignored by the reader.
        assert_eq!(PhotoExif::read(&jpeg_with_orientation(&jpeg, 9).unwrap()).orientation, None);
        assert!(jpeg_with_orientation(b"PNG", 1).is_err());
    }

    #[test]
    fn the_fov_follows_the_35mm_focal_length_and_the_upright_aspect() {
        let exif = PhotoExif { focal_length_35mm: Some(26.0), ..Default::default() };
        let landscape = exif.describe(4000, 3000).horizontal_fov_deg.unwrap();
        assert!((landscape - 67.30).abs() < 0.01, "{landscape}");
        // Portrait: the width is the short side.
        let portrait = exif.describe(3000, 4000).horizontal_fov_deg.unwrap();
        assert!((portrait - 53.06).abs() < 0.01, "{portrait}");
        let none = PhotoExif::read(b"not an image");
        assert_eq!(none, PhotoExif::default());
        assert_eq!(none.describe(640, 480).horizontal_fov_deg, None);
    }
}
