//! Synthetic query photos rendered from panoramas, by the protocol of `../shared/data/README.md`:
//! a true gnomonic view (yaw uniform in [0, 360), pitch in [-12, 12], roll in [-4, 4], horizontal
//! FoV in [50, 80]), 1024x768 or 768x1024, then photometric changes, blur, noise and JPEG.
//!
//! Everything derives from the seed, so the same seed gives the same photos byte for byte.

use std::io::Cursor;

use image::RgbImage;
use image::codecs::jpeg::JpegEncoder;
use serde::Serialize;

use crate::windows::View;

/// A small deterministic generator (SplitMix64), so a seed fixes every query.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }

    fn gaussian(&mut self) -> f64 {
        let u1 = self.uniform(f64::MIN_POSITIVE, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Everything drawn for one query.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct QueryParams {
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub hfov_deg: f64,
    pub width: u32,
    pub height: u32,
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    /// Hue rotation in turns.
    pub hue: f64,
    pub gamma: f64,
    pub blur_sigma: f64,
    /// Noise standard deviation in 8-bit levels.
    pub noise_sigma: f64,
    pub jpeg_quality: u8,
    pub noise_seed: u64,
}

impl QueryParams {
    pub fn draw(rng: &mut Rng) -> Self {
        let portrait = rng.uniform(0.0, 1.0) < 0.5;
        Self {
            yaw_deg: rng.uniform(0.0, 360.0),
            pitch_deg: rng.uniform(-12.0, 12.0),
            roll_deg: rng.uniform(-4.0, 4.0),
            hfov_deg: rng.uniform(50.0, 80.0),
            width: if portrait { 768 } else { 1024 },
            height: if portrait { 1024 } else { 768 },
            brightness: rng.uniform(0.75, 1.25),
            contrast: rng.uniform(0.75, 1.25),
            saturation: rng.uniform(0.75, 1.25),
            hue: rng.uniform(-0.03, 0.03),
            gamma: rng.uniform(0.8, 1.25),
            blur_sigma: rng.uniform(0.0, 1.2),
            noise_sigma: rng.uniform(0.0, 3.0),
            jpeg_quality: rng.uniform(55.0, 91.0).floor() as u8,
            noise_seed: rng.next_u64(),
        }
    }
}

/// Renders one query photo from `panorama` and encodes it as JPEG.
pub fn render_query(panorama: &RgbImage, q: &QueryParams) -> anyhow::Result<Vec<u8>> {
    let view = View {
        yaw_deg: q.yaw_deg,
        pitch_deg: q.pitch_deg,
        roll_deg: q.roll_deg,
        hfov_deg: q.hfov_deg,
        width: q.width,
        height: q.height,
    };
    let mut image = view.render(panorama);
    photometric(&mut image, q);
    if q.blur_sigma > 0.05 {
        image = gaussian_blur(&image, q.blur_sigma);
    }
    add_noise(&mut image, q.noise_sigma, q.noise_seed);
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut Cursor::new(&mut out), q.jpeg_quality).encode_image(&image)?;
    Ok(out)
}

/// Brightness, contrast (about the mean grey), saturation, hue rotation (in YIQ) and gamma.
fn photometric(image: &mut RgbImage, q: &QueryParams) {
    let n = (image.width() * image.height()).max(1) as f64;
    let mean_grey = image.pixels().map(|p| luma(p.0.map(f64::from))).sum::<f64>() / n / 255.0;
    let (sin_h, cos_h) = (q.hue * std::f64::consts::TAU).sin_cos();
    for pixel in image.pixels_mut() {
        let mut c = pixel.0.map(|v| f64::from(v) / 255.0 * q.brightness);
        let m = mean_grey * q.brightness;
        c = c.map(|v| m + (v - m) * q.contrast);
        let grey = luma(c);
        c = c.map(|v| grey + (v - grey) * q.saturation);
        // Hue: rotate the chroma plane of YIQ.
        let y = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
        let i = 0.596 * c[0] - 0.274 * c[1] - 0.322 * c[2];
        let qq = 0.211 * c[0] - 0.523 * c[1] + 0.312 * c[2];
        let (i, qq) = (i * cos_h - qq * sin_h, i * sin_h + qq * cos_h);
        c = [y + 0.956 * i + 0.621 * qq, y - 0.272 * i - 0.647 * qq, y - 1.106 * i + 1.703 * qq];
        pixel.0 = c.map(|v| (v.clamp(0.0, 1.0).powf(q.gamma) * 255.0).round() as u8);
    }
}

fn luma(c: [f64; 3]) -> f64 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

fn gaussian_blur(image: &RgbImage, sigma: f64) -> RgbImage {
    let radius = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f64> = (-radius..=radius).map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let total: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / total).collect();
    let (w, h) = (image.width() as i64, image.height() as i64);
    let pass = |src: &RgbImage, horizontal: bool| {
        RgbImage::from_fn(src.width(), src.height(), |x, y| {
            let mut acc = [0.0f64; 3];
            for (k, weight) in kernel.iter().enumerate() {
                let d = k as i64 - radius;
                let (sx, sy) = if horizontal {
                    ((x as i64 + d).clamp(0, w - 1), y as i64)
                } else {
                    (x as i64, (y as i64 + d).clamp(0, h - 1))
                };
                let p = src.get_pixel(sx as u32, sy as u32).0;
                for c in 0..3 {
                    acc[c] += weight * f64::from(p[c]);
                }
            }
            image::Rgb(acc.map(|v| v.round().clamp(0.0, 255.0) as u8))
        })
    };
    pass(&pass(image, true), false)
}

fn add_noise(image: &mut RgbImage, sigma: f64, seed: u64) {
    if sigma <= 0.0 {
        return;
    }
    let mut rng = Rng::new(seed);
    for pixel in image.pixels_mut() {
        for v in pixel.0.iter_mut() {
            *v = (f64::from(*v) + sigma * rng.gaussian()).round().clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_follow_the_protocol_ranges_and_the_seed() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..200 {
            let q = QueryParams::draw(&mut a);
            assert_eq!(q, QueryParams::draw(&mut b));
            assert!((0.0..360.0).contains(&q.yaw_deg) && (-12.0..12.0).contains(&q.pitch_deg));
            assert!((-4.0..4.0).contains(&q.roll_deg) && (50.0..80.0).contains(&q.hfov_deg));
            assert!((55..=90).contains(&q.jpeg_quality));
            assert!(matches!((q.width, q.height), (1024, 768) | (768, 1024)));
        }
    }

    #[test]
    fn rendering_is_deterministic() {
        let pano = RgbImage::from_fn(512, 256, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 128]));
        let q = QueryParams::draw(&mut Rng::new(3));
        let q = QueryParams { width: 128, height: 96, ..q };
        assert_eq!(render_query(&pano, &q).unwrap(), render_query(&pano, &q).unwrap());
    }
}
