//! The field of view a photo was taken with, from its EXIF focal length.
//!
//! A window matches a photo best when both span the same angle, and phones write what is needed to
//! know it: the 35 mm-equivalent focal length (`FocalLengthIn35mmFilm`), or the focal length with
//! the sensor's pixel pitch (`FocalLength` with `FocalPlaneXResolution`). Both give the angle of a
//! pinhole camera; lens distortion is ignored.

use exif::{Exif, In, Tag, Value};

/// The diagonal of the 36 x 24 mm frame that 35 mm-equivalent focal lengths refer to.
const FULL_FRAME_DIAGONAL_MM: f64 = 43.266_615_305_567_87;

/// Fields of view of a photo as displayed (after its EXIF orientation), degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotoFov {
    pub horizontal_deg: f64,
    pub vertical_deg: f64,
}

impl PhotoFov {
    /// The angle across the photo's short side: what a square centre crop of it spans.
    pub fn short_side_deg(&self) -> f64 {
        self.horizontal_deg.min(self.vertical_deg)
    }

    /// From a 35 mm-equivalent focal length and the displayed size. The equivalence is by the
    /// diagonal (as phone makers state it), so it holds for any aspect ratio.
    pub fn from_35mm_equivalent(focal_mm: f64, width: u32, height: u32) -> Option<Self> {
        let half_diagonal = (FULL_FRAME_DIAGONAL_MM / (2.0 * focal_mm)).atan();
        let (w, h) = (f64::from(width), f64::from(height));
        let diagonal = w.hypot(h);
        if !(focal_mm > 0.0 && diagonal > 0.0) {
            return None;
        }
        let angle = |side: f64| (2.0 * (half_diagonal.tan() * side / diagonal).atan()).to_degrees();
        Some(Self { horizontal_deg: angle(w), vertical_deg: angle(h) })
    }

    /// From the focal length and the sensor's size in the same unit (millimetres).
    pub fn from_sensor(focal_mm: f64, sensor_width_mm: f64, sensor_height_mm: f64) -> Option<Self> {
        if !(focal_mm > 0.0 && sensor_width_mm > 0.0 && sensor_height_mm > 0.0) {
            return None;
        }
        let angle = |side: f64| (2.0 * (side / (2.0 * focal_mm)).atan()).to_degrees();
        Some(Self { horizontal_deg: angle(sensor_width_mm), vertical_deg: angle(sensor_height_mm) })
    }

    /// Both angles swapped: the photo turned by 90°.
    fn turned(self) -> Self {
        Self { horizontal_deg: self.vertical_deg, vertical_deg: self.horizontal_deg }
    }
}

/// The photo's field of view from its EXIF, for a photo `width` x `height` as stored (before its
/// orientation is applied); None when the EXIF does not say.
pub fn from_exif(exif: &Exif, width: u32, height: u32) -> Option<PhotoFov> {
    let turned = matches!(exif.get_field(Tag::Orientation, In::PRIMARY).and_then(|f| f.value.get_uint(0)), Some(5..=8));
    let (shown_w, shown_h) = if turned { (height, width) } else { (width, height) };
    let equivalent = exif
        .get_field(Tag::FocalLengthIn35mmFilm, In::PRIMARY)
        .and_then(|f| f.value.get_uint(0))
        .filter(|&f| f > 0)
        .and_then(|f| PhotoFov::from_35mm_equivalent(f64::from(f), shown_w, shown_h));
    equivalent.or_else(|| {
        let focal = rational(exif, Tag::FocalLength)?;
        // Pixels a unit on the sensor; the unit is an inch unless FocalPlaneResolutionUnit says.
        let unit_mm = match exif.get_field(Tag::FocalPlaneResolutionUnit, In::PRIMARY).and_then(|f| f.value.get_uint(0))
        {
            None | Some(2) => 25.4,
            Some(3) => 10.0,
            Some(4) => 1.0,
            Some(5) => 0.001,
            Some(_) => return None,
        };
        let x_res = rational(exif, Tag::FocalPlaneXResolution)?;
        let y_res = rational(exif, Tag::FocalPlaneYResolution).unwrap_or(x_res);
        // The resolution is of the image as captured; prefer its declared pixel size.
        let pixels = |tag, stored| exif.get_field(tag, In::PRIMARY).and_then(|f| f.value.get_uint(0)).unwrap_or(stored);
        let sensor_w = f64::from(pixels(Tag::PixelXDimension, width)) / x_res * unit_mm;
        let sensor_h = f64::from(pixels(Tag::PixelYDimension, height)) / y_res * unit_mm;
        let fov = PhotoFov::from_sensor(focal, sensor_w, sensor_h)?;
        Some(if turned { fov.turned() } else { fov })
    })
}

/// The 35 mm-equivalent focal length of a photo `width` x `height` spanning `horizontal_deg`.
pub fn equivalent_focal_mm(horizontal_deg: f64, width: u32, height: u32) -> f64 {
    let (w, h) = (f64::from(width), f64::from(height));
    let half_diagonal_tan = (horizontal_deg.to_radians() / 2.0).tan() * w.hypot(h) / w;
    FULL_FRAME_DIAGONAL_MM / (2.0 * half_diagonal_tan)
}

/// An EXIF block (TIFF bytes, as JPEG encoders embed them) that states a photo's lens as a phone
/// does: its 35 mm-equivalent focal length in whole millimetres.
pub fn exif_block(horizontal_deg: f64, width: u32, height: u32) -> anyhow::Result<Vec<u8>> {
    let focal = equivalent_focal_mm(horizontal_deg, width, height).round().clamp(1.0, 65535.0) as u16;
    let field = exif::Field { tag: Tag::FocalLengthIn35mmFilm, ifd_num: In::PRIMARY, value: Value::Short(vec![focal]) };
    let mut writer = exif::experimental::Writer::new();
    writer.push_field(&field);
    let mut out = std::io::Cursor::new(Vec::new());
    writer.write(&mut out, false)?;
    Ok(out.into_inner())
}

/// The field of view stated by the EXIF in an encoded image (JPEG, PNG, WebP, HEIF), for its
/// stored size; None when it has no EXIF or the EXIF does not say.
pub fn from_image_bytes(bytes: &[u8], width: u32, height: u32) -> Option<PhotoFov> {
    let exif = exif::Reader::new().read_from_container(&mut std::io::Cursor::new(bytes)).ok()?;
    from_exif(&exif, width, height)
}

fn rational(exif: &Exif, tag: Tag) -> Option<f64> {
    match &exif.get_field(tag, In::PRIMARY)?.value {
        Value::Rational(v) => v.first().map(|r| r.to_f64()).filter(|x| x.is_finite() && *x > 0.0),
        _ => None,
    }
}

/// The centre crop of a photo spanning `short_side_deg` across its short side that spans
/// `target_deg` instead, as a fraction of each side (1 when the photo is not wider than the target).
pub fn crop_fraction(short_side_deg: f64, target_deg: f64) -> f64 {
    if short_side_deg <= target_deg {
        return 1.0;
    }
    let half = |deg: f64| (deg.to_radians() / 2.0).tan();
    half(target_deg) / half(short_side_deg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 0.05
    }

    #[test]
    fn a_35mm_equivalent_gives_the_angles_of_the_full_frame() {
        // 36 x 24 mm at 50 mm: 39.6° x 27.0°, the textbook figures.
        let fov = PhotoFov::from_35mm_equivalent(50.0, 3600, 2400).unwrap();
        assert!(close(fov.horizontal_deg, 39.598) && close(fov.vertical_deg, 26.991), "{fov:?}");
        // A phone's main camera, 26 mm equivalent, 4:3: 79.5° across the diagonal, 67.3° x 53.1°.
        let phone = PhotoFov::from_35mm_equivalent(26.0, 4032, 3024).unwrap();
        assert!(close(phone.horizontal_deg, 67.30) && close(phone.vertical_deg, 53.06), "{phone:?}");
        assert_eq!(phone.short_side_deg(), phone.vertical_deg);
        // Portrait: the same lens, the angles trade places.
        let portrait = PhotoFov::from_35mm_equivalent(26.0, 3024, 4032).unwrap();
        assert!(close(portrait.horizontal_deg, phone.vertical_deg));
        assert!(PhotoFov::from_35mm_equivalent(0.0, 4032, 3024).is_none());
    }

    #[test]
    fn a_focal_length_and_a_sensor_give_the_pinhole_angles() {
        let fov = PhotoFov::from_sensor(4.0, 6.4, 4.8).unwrap();
        assert!(close(fov.horizontal_deg, 77.32) && close(fov.vertical_deg, 61.93), "{fov:?}");
        assert!(PhotoFov::from_sensor(4.0, 0.0, 4.8).is_none());
    }

    #[test]
    fn an_exif_block_states_the_focal_length_that_gives_the_angle_back() {
        for (hfov, w, h) in [(60.0, 1024, 768), (35.0, 768, 1024), (100.0, 1024, 768)] {
            let focal = equivalent_focal_mm(hfov, w, h);
            let back = PhotoFov::from_35mm_equivalent(focal, w, h).unwrap().horizontal_deg;
            assert!((back - hfov).abs() < 1e-9, "{hfov} -> {focal} mm -> {back}");
            let exif = exif::Reader::new().read_raw(exif_block(hfov, w, h).unwrap()).unwrap();
            // Whole millimetres, as phones write them: within a degree or two.
            let stated = from_exif(&exif, w, h).unwrap().horizontal_deg;
            assert!((stated - hfov).abs() < 2.5, "{hfov}° stated as {stated}°");
        }
    }

    #[test]
    fn the_crop_narrows_only_wider_photos() {
        assert_eq!(crop_fraction(50.0, 60.0), 1.0);
        // tan(30°) / tan(45°).
        assert!((crop_fraction(90.0, 60.0) - 0.57735).abs() < 1e-4);
    }

    #[test]
    fn exif_fields_give_the_field_of_view() {
        use exif::experimental::Writer;
        use exif::{Field, Rational};
        let write = |fields: &[Field]| {
            let mut writer = Writer::new();
            for f in fields {
                writer.push_field(f);
            }
            let mut out = std::io::Cursor::new(Vec::new());
            writer.write(&mut out, false).unwrap();
            exif::Reader::new().read_raw(out.into_inner()).unwrap()
        };
        let field = |tag, value| Field { tag, ifd_num: In::PRIMARY, value };
        let equivalent = write(&[field(Tag::FocalLengthIn35mmFilm, Value::Short(vec![26]))]);
        let fov = from_exif(&equivalent, 4032, 3024).unwrap();
        assert!(close(fov.horizontal_deg, 67.30), "{fov:?}");
        // Orientation 6 (turned 90°): shown as portrait.
        let turned = write(&[
            field(Tag::FocalLengthIn35mmFilm, Value::Short(vec![26])),
            field(Tag::Orientation, Value::Short(vec![6])),
        ]);
        assert!(close(from_exif(&turned, 4032, 3024).unwrap().horizontal_deg, 53.06));
        // A 4 mm lens over 4000 px at 625 px/mm: a 6.4 mm wide sensor.
        let sensor = write(&[
            field(Tag::FocalLength, Value::Rational(vec![Rational { num: 4, denom: 1 }])),
            field(Tag::FocalPlaneXResolution, Value::Rational(vec![Rational { num: 625, denom: 1 }])),
            field(Tag::FocalPlaneResolutionUnit, Value::Short(vec![4])),
        ]);
        assert!(close(from_exif(&sensor, 4000, 3000).unwrap().horizontal_deg, 77.32));
        let silent = write(&[field(Tag::Orientation, Value::Short(vec![1]))]);
        assert_eq!(from_exif(&silent, 4000, 3000), None);
    }
}
