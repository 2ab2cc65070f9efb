//! Query photos rendered from panoramas, by three protocols (see [`Protocol`]).
//!
//! The synthetic protocol is that of `../shared/data/README.md`: a true gnomonic view (yaw uniform
//! in [0, 360), pitch in [-12, 12], roll in [-4, 4], horizontal FoV in [50, 80]), 1024x768 or
//! 768x1024, then photometric changes, blur, noise and JPEG. The hard protocol widens every range
//! to what phones do and pastes patches of other panoramas over the view ([`HardParams`]).
//!
//! Everything derives from the seed, so the same seed gives the same photos byte for byte.

use std::io::Cursor;

use image::RgbImage;
use image::codecs::jpeg::JpegEncoder;
use serde::Serialize;

use crate::imageops;
use crate::windows::View;

/// Which query set `make-queries` renders, and `eval` reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Protocol {
    /// The protocol of `../shared/data/README.md` ([`QueryParams::draw`]): the same pixels as a
    /// gallery panorama under mild changes. Its output is pinned: every figure so far used it.
    #[default]
    Synthetic,
    /// The synthetic protocol widened to what phones do ([`HardParams::draw`]).
    Hard,
    /// Synthetic views of a geotagged panorama A, with A excluded from the ranking, so only the
    /// *other* panoramas within 25 m can be found: another viewpoint, another capture.
    Neighbour,
}

impl Protocol {
    pub const ALL: [Protocol; 3] = [Self::Synthetic, Self::Hard, Self::Neighbour];

    pub fn name(self) -> &'static str {
        match self {
            Self::Synthetic => "synthetic",
            Self::Hard => "hard",
            Self::Neighbour => "neighbour",
        }
    }
}

impl std::str::FromStr for Protocol {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> anyhow::Result<Self> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| anyhow::anyhow!("unknown protocol {s:?} (synthetic, hard or neighbour)"))
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

use crate::rng::Rng;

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

/// The hard protocol's ranges, which phones reach and the synthetic protocol does not.
pub mod hard {
    pub const HFOV_DEG: (f64, f64) = (35.0, 100.0);
    pub const PITCH_DEG: (f64, f64) = (-10.0, 30.0);
    pub const ROLL_DEG: (f64, f64) = (-4.0, 4.0);
    /// Brightness, contrast and saturation factors.
    pub const COLOUR: (f64, f64) = (0.6, 1.4);
    pub const HUE_TURNS: (f64, f64) = (-0.06, 0.06);
    pub const GAMMA: (f64, f64) = (0.6, 1.6);
    /// Per-channel white-balance gains.
    pub const WHITE_BALANCE: (f64, f64) = (0.8, 1.2);
    pub const BLUR_SIGMA: (f64, f64) = (0.0, 2.5);
    pub const NOISE_SIGMA: (f64, f64) = (0.0, 6.0);
    /// Inclusive.
    pub const JPEG_QUALITY: (u8, u8) = (40, 90);
    /// The share of the view that occluders may cover (their areas sum to at most this).
    pub const MAX_OCCLUSION: f64 = 0.30;
    /// Inclusive.
    pub const OCCLUDERS: (usize, usize) = (1, 3);
}

/// A rectangle cut from another panorama and pasted over the view: a person, a car, a hoarding
/// in front of the scene, with pixels that belong to no gallery window of this place.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Occluder {
    /// Index of the panorama it is cut from, among the input panoramas (never the query's own).
    pub source: usize,
    /// Where it is pasted, in view pixels.
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    /// Where it is cut, as fractions of the free range of the source (see [`Occluder::source_box`]).
    pub source_u: f64,
    pub source_v: f64,
}

impl Occluder {
    /// The region cut from a `width x height` source panorama: (left, top, width, height). It lies in
    /// the middle half of the rows (latitudes within ±45°), where equirectangular pixels look like a
    /// scene rather than a smeared sky or ground; it wraps at the seam. A patch taller than that band
    /// (or wider than the panorama) is cut smaller and scaled up.
    pub fn source_box(&self, width: u32, height: u32) -> (u32, u32, u32, u32) {
        let (band_top, band_h) = (height / 4, (height / 2).max(1));
        let (w, h) = (self.width.min(width).max(1), self.height.min(band_h).max(1));
        let left = ((self.source_u * width as f64) as u32).min(width - 1);
        let top = band_top + ((self.source_v * (band_h - h + 1) as f64) as u32).min(band_h - h);
        (left, top, w, h)
    }
}

/// Everything drawn for one query of the hard protocol.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HardParams {
    /// The view and its photometric changes, drawn from the [`hard`] ranges.
    pub view: QueryParams,
    /// White-balance gains for red, green and blue, applied before gamma.
    pub white_balance: [f64; 3],
    /// The drawn share of the view to cover; the patches' areas sum to at most this.
    pub occlusion: f64,
    pub occluders: Vec<Occluder>,
}

impl HardParams {
    /// Draws a hard query of panorama `own` among `panoramas` input panoramas; the occluders come
    /// from the others (none when it is alone).
    pub fn draw(rng: &mut Rng, own: usize, panoramas: usize) -> Self {
        use hard::*;
        let u = |rng: &mut Rng, (lo, hi): (f64, f64)| rng.uniform(lo, hi);
        let portrait = rng.uniform(0.0, 1.0) < 0.5;
        let (width, height) = if portrait { (768, 1024) } else { (1024, 768) };
        let view = QueryParams {
            yaw_deg: rng.uniform(0.0, 360.0),
            pitch_deg: u(rng, PITCH_DEG),
            roll_deg: u(rng, ROLL_DEG),
            hfov_deg: u(rng, HFOV_DEG),
            width,
            height,
            brightness: u(rng, COLOUR),
            contrast: u(rng, COLOUR),
            saturation: u(rng, COLOUR),
            hue: u(rng, HUE_TURNS),
            gamma: u(rng, GAMMA),
            blur_sigma: u(rng, BLUR_SIGMA),
            noise_sigma: u(rng, NOISE_SIGMA),
            jpeg_quality: rng.uniform(f64::from(JPEG_QUALITY.0), f64::from(JPEG_QUALITY.1) + 1.0).floor() as u8,
            noise_seed: rng.next_u64(),
        };
        let white_balance = [u(rng, WHITE_BALANCE), u(rng, WHITE_BALANCE), u(rng, WHITE_BALANCE)];
        let occlusion = rng.uniform(0.0, MAX_OCCLUSION);
        let count = OCCLUDERS.0 + (rng.uniform(0.0, (OCCLUDERS.1 - OCCLUDERS.0 + 1) as f64) as usize);
        let count = count.min(OCCLUDERS.1);
        // Split the drawn area among the patches; each is floored, so the sum stays within it.
        let shares: Vec<f64> = (0..count).map(|_| rng.uniform(0.5, 1.5)).collect();
        let total: f64 = shares.iter().sum();
        let view_area = f64::from(width) * f64::from(height);
        let mut occluders = Vec::with_capacity(count);
        for share in shares {
            let area = occlusion * view_area * share / total;
            // Aspect (width / height) log-uniform in [1/2, 2].
            let aspect = rng.uniform(0.5f64.ln(), 2.0f64.ln()).exp();
            let w = ((area * aspect).sqrt().floor() as u32).min(width);
            let h = if w == 0 { 0 } else { ((area / f64::from(w)).floor() as u32).min(height) };
            let x = rng.uniform(0.0, f64::from(width - w + 1)) as u32;
            let y = rng.uniform(0.0, f64::from(height - h + 1)) as u32;
            let pick = rng.uniform(0.0, panoramas.saturating_sub(1) as f64) as usize;
            let (source_u, source_v) = (rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0));
            if panoramas < 2 || w == 0 || h == 0 {
                continue;
            }
            // The others, in order: skip the query's own panorama.
            let source = if pick >= own { pick + 1 } else { pick };
            occluders.push(Occluder {
                source,
                x: x.min(width - w),
                y: y.min(height - h),
                width: w,
                height: h,
                source_u,
                source_v,
            });
        }
        Self { view, white_balance, occlusion, occluders }
    }

    /// The share of the view's pixels under at least one occluder (patches may overlap).
    pub fn occluded_fraction(&self) -> f64 {
        occluded_fraction(&self.occluders, self.view.width, self.view.height)
    }
}

/// The share of a `width x height` view covered by the union of `occluders`.
pub fn occluded_fraction(occluders: &[Occluder], width: u32, height: u32) -> f64 {
    let mut mask = vec![false; width as usize * height as usize];
    for o in occluders {
        for y in o.y..(o.y + o.height).min(height) {
            let row = y as usize * width as usize;
            mask[row + o.x as usize..row + (o.x + o.width).min(width) as usize].fill(true);
        }
    }
    mask.iter().filter(|&&m| m).count() as f64 / mask.len().max(1) as f64
}

/// Renders one query photo from `panorama` and encodes it as JPEG.
pub fn render_query(panorama: &RgbImage, q: &QueryParams) -> anyhow::Result<Vec<u8>> {
    render(panorama, q, [1.0; 3], &[])
}

/// Renders one query of the hard protocol; `sources[i]` is the panorama that occluder `i` is cut
/// from (the decoded image of input panorama `h.occluders[i].source`).
pub fn render_hard(panorama: &RgbImage, h: &HardParams, sources: &[&RgbImage]) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(sources.len() == h.occluders.len(), "one source image per occluder");
    let patches: Vec<(Occluder, RgbImage)> =
        h.occluders.iter().zip(sources).map(|(o, src)| Ok((*o, cut_patch(o, src)?))).collect::<anyhow::Result<_>>()?;
    render(panorama, &h.view, h.white_balance, &patches)
}

/// The occluder's pixels, cut from `source` and scaled to the occluder's size when cut smaller.
fn cut_patch(o: &Occluder, source: &RgbImage) -> anyhow::Result<RgbImage> {
    let (left, top, w, h) = o.source_box(source.width(), source.height());
    let patch = imageops::crop_wrapped(source, left, top, w, h);
    if (w, h) == (o.width, o.height) {
        return Ok(patch);
    }
    imageops::resize(&patch, o.width, o.height, imageops::ResizeFilter::Bilinear, None)
}

/// The one pipeline of every protocol: view, occluders (they are in the scene, so the camera's
/// colour, blur and noise apply to them too), photometric changes and white balance, blur, noise,
/// JPEG. With gains of exactly 1 and no occluders it is the synthetic protocol, bit for bit.
fn render(
    panorama: &RgbImage,
    q: &QueryParams,
    gains: [f64; 3],
    occluders: &[(Occluder, RgbImage)],
) -> anyhow::Result<Vec<u8>> {
    let view = View {
        yaw_deg: q.yaw_deg,
        pitch_deg: q.pitch_deg,
        roll_deg: q.roll_deg,
        hfov_deg: q.hfov_deg,
        width: q.width,
        height: q.height,
    };
    let mut image = view.render(panorama);
    for (o, patch) in occluders {
        image::imageops::replace(&mut image, patch, i64::from(o.x), i64::from(o.y));
    }
    photometric(&mut image, q, gains);
    if q.blur_sigma > 0.05 {
        image = gaussian_blur(&image, q.blur_sigma);
    }
    add_noise(&mut image, q.noise_sigma, q.noise_seed);
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut Cursor::new(&mut out), q.jpeg_quality).encode_image(&image)?;
    Ok(out)
}

/// Brightness, contrast (about the mean grey), saturation, hue rotation (in YIQ), white-balance
/// gains and gamma.
fn photometric(image: &mut RgbImage, q: &QueryParams, gains: [f64; 3]) {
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
        // A gain of exactly 1 leaves the value's bits unchanged (the synthetic protocol's pin).
        c = [c[0] * gains[0], c[1] * gains[1], c[2] * gains[2]];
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

    fn sha256_hex(bytes: &[u8]) -> String {
        use sha2::{Digest, Sha256};
        Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The synthetic protocol is what every figure in docs/RESULTS.md was measured on, so its
    /// draws and its pixels for a seed are pinned to what the code gave before the `hard` and
    /// `neighbour` protocols were added (commit 91673ff): a change here changes every query set,
    /// and the new protocols must not reorder its draws.
    #[test]
    fn the_synthetic_protocol_is_pinned_for_seed_1() {
        let mut rng = Rng::new(1);
        let draws: Vec<QueryParams> = (0..100).map(|_| QueryParams::draw(&mut rng)).collect();
        // `{:?}` prints every f64 so that it parses back to the same bits.
        assert_eq!(format!("{:?}", draws[0]), PIN_FIRST);
        assert_eq!(sha256_hex(format!("{draws:?}").as_bytes()), PIN_DRAWS);
        let pano =
            RgbImage::from_fn(512, 256, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x ^ y) % 256) as u8]));
        for (q, pin) in draws.iter().zip(PIN_RENDERS) {
            let q = QueryParams { width: q.width / 8, height: q.height / 8, ..*q };
            assert_eq!(sha256_hex(&render_query(&pano, &q).unwrap()), pin);
        }
    }

    /// The first draw is the first row of `make-queries --seed 1` at 91673ff (yaw 268.481, pitch
    /// 11.304, roll -0.445, FoV 63.328, 1024x768). `QueryParams::draw` is unchanged since, and the
    /// renders equal, byte for byte, what the 91673ff binary wrote for 12 queries of 6 real
    /// panoramas (`make-queries --seed 1 --per-panorama 2`, files and queries.csv alike).
    const PIN_FIRST: &str = "QueryParams { yaw_deg: 268.4814326145724, pitch_deg: 11.304066086083111, \
        roll_deg: -0.44512626355382334, hfov_deg: 63.32794102479074, width: 1024, height: 768, \
        brightness: 1.1314471959558805, contrast: 1.1886743433820866, saturation: 1.0115335899254907, \
        hue: -0.012869478936182, gamma: 1.1572984725480375, blur_sigma: 0.4849706028602708, \
        noise_sigma: 1.8162611069259875, jpeg_quality: 71, noise_seed: 9778231605760336522 }";
    const PIN_DRAWS: &str = "1bff61ce866c3f57af57f7065d14de5428905cda1f7c5be0b608cae526d9c460";
    const PIN_RENDERS: [&str; 4] = [
        "9759456d0f763a599a7ca4fefceb145c185a822b78e05658eb63b509fe46c78b",
        "2a095c6ba6aa0b2584e8095e7026e9bce4a03c2672e80d4574168d7c6c7f2421",
        "b64c015f97df74788995bfce60d0be09955baeedfa501e381c0b4fa6606eb740",
        "f8deae0837908ec20e1f7583308f1f871460982731953f62ec73bc914d0e8d1e",
    ];

    #[test]
    fn protocols_parse_by_name() {
        for p in Protocol::ALL {
            assert_eq!(p.name().parse::<Protocol>().unwrap(), p);
        }
        assert_eq!(Protocol::default(), Protocol::Synthetic);
        assert!("neighbor".parse::<Protocol>().is_err());
    }

    #[test]
    fn hard_draws_stay_within_their_ranges_and_follow_the_seed() {
        use hard::*;
        let within = |v: f64, (lo, hi): (f64, f64)| (lo..hi).contains(&v);
        let (mut a, mut b) = (Rng::new(11), Rng::new(11));
        let (mut portraits, mut landscapes, mut counts) = (0, 0, [0usize; 4]);
        for n in 0..2000 {
            let own = n % 5;
            let h = HardParams::draw(&mut a, own, 5);
            assert_eq!(h, HardParams::draw(&mut b, own, 5), "the seed fixes every draw");
            let q = &h.view;
            assert!((0.0..360.0).contains(&q.yaw_deg));
            assert!(within(q.hfov_deg, HFOV_DEG) && within(q.pitch_deg, PITCH_DEG) && within(q.roll_deg, ROLL_DEG));
            for c in [q.brightness, q.contrast, q.saturation] {
                assert!(within(c, COLOUR), "{c}");
            }
            assert!(within(q.hue, HUE_TURNS) && within(q.gamma, GAMMA));
            assert!(within(q.blur_sigma, BLUR_SIGMA) && within(q.noise_sigma, NOISE_SIGMA));
            assert!((JPEG_QUALITY.0..=JPEG_QUALITY.1).contains(&q.jpeg_quality), "{}", q.jpeg_quality);
            assert!(h.white_balance.iter().all(|&g| within(g, WHITE_BALANCE)));
            match (q.width, q.height) {
                (768, 1024) => portraits += 1,
                (1024, 768) => landscapes += 1,
                other => panic!("size {other:?}"),
            }
            assert!((0.0..MAX_OCCLUSION).contains(&h.occlusion));
            assert!(h.occluders.len() <= OCCLUDERS.1);
            counts[h.occluders.len()] += 1;
            let view_area = f64::from(q.width) * f64::from(q.height);
            let areas: f64 = h.occluders.iter().map(|o| f64::from(o.width) * f64::from(o.height)).sum();
            assert!(areas <= h.occlusion * view_area, "the patches' areas sum to at most the drawn share");
            for o in &h.occluders {
                assert!(o.source < 5 && o.source != own, "cut from another panorama");
                assert!(o.x + o.width <= q.width && o.y + o.height <= q.height, "inside the view");
                assert!((0.0..1.0).contains(&o.source_u) && (0.0..1.0).contains(&o.source_v));
            }
            let covered = h.occluded_fraction();
            assert!((0.0..=MAX_OCCLUSION).contains(&covered), "{covered}");
            assert!(covered <= areas / view_area + 1e-12);
        }
        assert!(portraits > 900 && landscapes > 900, "{portraits} portrait, {landscapes} landscape");
        // A patch below a pixel's area is dropped, which is rare; otherwise 1 to 3 of them.
        assert!(counts[0] < 20 && counts[1..].iter().all(|&c| c > 500), "{counts:?}");
    }

    #[test]
    fn a_panorama_alone_gets_no_occluders() {
        let mut rng = Rng::new(2);
        assert!((0..50).all(|_| HardParams::draw(&mut rng, 0, 1).occluders.is_empty()));
    }

    #[test]
    fn coverage_counts_overlapping_patches_once() {
        let o = |x, y, width, height| Occluder { source: 1, x, y, width, height, source_u: 0.0, source_v: 0.0 };
        assert_eq!(occluded_fraction(&[o(0, 0, 5, 10)], 10, 10), 0.5);
        assert_eq!(occluded_fraction(&[o(0, 0, 5, 10), o(0, 0, 5, 10)], 10, 10), 0.5);
        assert_eq!(occluded_fraction(&[o(0, 0, 5, 10), o(5, 5, 5, 5)], 10, 10), 0.75);
        assert_eq!(occluded_fraction(&[], 10, 10), 0.0);
    }

    #[test]
    fn occluders_paste_the_other_panorama_over_the_view() {
        // The query's panorama is black, the other one white: the patch shows white.
        let black = RgbImage::new(512, 256);
        let white = RgbImage::from_pixel(512, 256, image::Rgb([255, 255, 255]));
        let neutral = QueryParams {
            yaw_deg: 180.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            hfov_deg: 60.0,
            width: 160,
            height: 120,
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
            gamma: 1.0,
            blur_sigma: 0.0,
            noise_sigma: 0.0,
            jpeg_quality: 90,
            noise_seed: 0,
        };
        let o = Occluder { source: 1, x: 0, y: 0, width: 80, height: 120, source_u: 0.3, source_v: 0.5 };
        let h = HardParams { view: neutral, white_balance: [1.0; 3], occlusion: 0.5, occluders: vec![o] };
        let jpeg = render_hard(&black, &h, &[&white]).unwrap();
        assert_eq!(jpeg, render_hard(&black, &h, &[&white]).unwrap(), "deterministic");
        let img = image::load_from_memory(&jpeg).unwrap().to_rgb8();
        let mean = |x0: u32, x1: u32| {
            let px: Vec<f64> = (0..120)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .map(|(x, y)| f64::from(img.get_pixel(x, y).0[1]))
                .collect();
            px.iter().sum::<f64>() / px.len() as f64
        };
        assert!(mean(4, 76) > 240.0 && mean(84, 156) < 15.0, "{} {}", mean(4, 76), mean(84, 156));
        // The region is cut from the middle half of the rows and scaled up when taller than it.
        assert_eq!(o.source_box(512, 256), (153, 68, 80, 120));
        let tall = Occluder { height: 200, ..o };
        assert_eq!(tall.source_box(512, 256), (153, 64, 80, 128));
        assert!(render_hard(&black, &h, &[]).is_err(), "one source per occluder");
    }
}
