//! Windows over an equirectangular panorama: where they sit, and the images they cut out.
//!
//! N windows start at yaw `i * 360° / N` (i = 0..N) and are `fov` wide, so window i is centred at
//! `i * 360° / N + fov / 2`, and windows overlap when N exceeds 360° / fov. A window that runs off
//! the right edge wraps to the left (cyclic, as in PanoVPR); a non-cyclic plan drops such windows.
//!
//! Three kinds:
//! - `strip`: the paper's. The panorama is squashed to H x 8H and cut into H x H squares.
//! - `band`: the horizon band at the panorama's own aspect, cut into squares 1/8 of its width.
//! - `gnomonic`: a rectilinear view rendered at each window's yaw, 0 pitch. It looks like a photo.
//! - `resize`: one window, the whole panorama resized (the baseline PanoVPR's windows improve on).
//!
//! A plan may hold several **banks**: rings of N windows of different kinds (say 45°, 60° and 90°
//! gnomonic views, level and tilted up), planned one after the other. A photo then has more, and
//! more varied, views of each place to match; a panorama still scores as its best window.

pub mod gnomonic;

use anyhow::bail;
use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use gnomonic::View;

pub use crate::imageops::crop_wrapped;
use crate::imageops::{self, ResizeFilter};

/// How windows are cut.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum WindowKind {
    /// Squash the panorama to `side` x 8·`side`, cut `side`-wide squares (45° each).
    Strip,
    /// Keep the aspect: cut squares 1/8 of the panorama's width (45°), centred on the horizon.
    Band,
    /// Render a pinhole view with this horizontal field of view, level unless `pitch_deg` tilts it
    /// up (positive) or down (left out of the JSON when 0, so level plans keep their old key).
    Gnomonic {
        fov_deg: f64,
        #[serde(default, skip_serializing_if = "is_level")]
        pitch_deg: f64,
    },
    /// One window: the whole panorama resized to the window size (the paper's baseline).
    Resize,
}

fn is_level(pitch_deg: &f64) -> bool {
    *pitch_deg == 0.0
}

impl WindowKind {
    /// Level gnomonic windows of this field of view.
    pub fn gnomonic(fov_deg: f64) -> Self {
        Self::Gnomonic { fov_deg, pitch_deg: 0.0 }
    }
}

/// The full window plan of a gallery: one ring of `count` windows per bank, the first bank of
/// `kind`, then one of each of `extra_banks`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowConfig {
    pub kind: WindowKind,
    /// The banks after the first, in row order. Left out of the JSON when empty, so a one-bank
    /// plan keeps the key it had before banks existed (calibration keys name it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extra_banks: Vec<WindowKind>,
    /// Windows per panorama; the stride is 360° / count.
    pub count: u32,
    /// Keep the windows that wrap around the seam.
    pub cyclic: bool,
    /// Rendered window size in pixels, width x height (`strip` uses the height as its side).
    pub width: u32,
    pub height: u32,
}

/// One window of one panorama.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Window {
    /// `bank * count + i` for the i-th window of its bank's ring: unique in the panorama, so the
    /// catalog and the local features key windows by it.
    pub index: u32,
    /// Centre yaw in degrees, from the panorama's left edge.
    pub yaw_deg: f64,
    /// Horizontal field of view in degrees.
    pub fov_deg: f64,
    /// Tilt of the view's centre above the horizon, degrees (gnomonic banks only).
    #[serde(default, skip_serializing_if = "is_level")]
    pub pitch_deg: f64,
    /// The region of the original panorama the window shows.
    pub bbox: PixelBox,
}

/// A box in panorama pixels. `x + width` may exceed the panorama's width: the box then wraps
/// around the seam and continues at column 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PixelBox {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl PixelBox {
    /// The one or two non-wrapping boxes that cover this box in a panorama `pano_width` wide.
    pub fn split_at_seam(&self, pano_width: u32) -> Vec<PixelBox> {
        let end = self.x + self.width;
        if end <= pano_width {
            return vec![*self];
        }
        vec![PixelBox { width: pano_width - self.x, ..*self }, PixelBox { x: 0, width: end - pano_width, ..*self }]
    }
}

/// The part of the sphere an equirectangular image shows: `horizontal_deg` of yaw starting at its
/// left edge (column 0 is yaw 0, so column x is yaw x / width · horizontal_deg) and `vertical_deg`
/// of latitude centred on the horizon (row y is latitude vertical_deg / 2 − y / height ·
/// vertical_deg). A full panorama is 360° x 180°.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Coverage {
    pub horizontal_deg: f64,
    pub vertical_deg: f64,
}

impl Coverage {
    pub const FULL: Coverage = Coverage { horizontal_deg: 360.0, vertical_deg: 180.0 };

    pub fn new(horizontal_deg: f64, vertical_deg: f64) -> anyhow::Result<Self> {
        if !(horizontal_deg > 0.0 && horizontal_deg <= 360.0 && vertical_deg > 0.0 && vertical_deg <= 180.0) {
            bail!("coverage must be in (0, 360] x (0, 180] degrees, got {horizontal_deg} x {vertical_deg}");
        }
        Ok(Self { horizontal_deg, vertical_deg })
    }

    /// Whether the image goes all the way round, so windows may wrap at its seam.
    pub fn wraps(&self) -> bool {
        self.horizontal_deg >= 360.0
    }

    pub fn is_full(&self) -> bool {
        *self == Self::FULL
    }

    /// Continuous pixel coordinates (pixel centres at +0.5) of (yaw°, latitude°) in an image of
    /// `width` x `height` with this coverage.
    pub fn to_pixel(&self, yaw_deg: f64, lat_deg: f64, width: u32, height: u32) -> (f64, f64) {
        let x = yaw_deg / self.horizontal_deg * width as f64;
        let y = (self.vertical_deg / 2.0 - lat_deg) / self.vertical_deg * height as f64;
        (x, y)
    }

    /// Whether (yaw°, latitude°) lies inside the covered area.
    pub fn contains(&self, yaw_deg: f64, lat_deg: f64) -> bool {
        let yaw_inside = self.wraps() || (0.0..=self.horizontal_deg).contains(&yaw_deg);
        yaw_inside && lat_deg.abs() <= self.vertical_deg / 2.0
    }
}

/// Refuses panoramas that are not 2:1 (a full 360° x 180° equirectangular image).
pub fn check_equirectangular(width: u32, height: u32) -> anyhow::Result<()> {
    if height == 0 || (i64::from(width) - 2 * i64::from(height)).abs() > 1 {
        bail!(
            "panorama is {width}x{height}; an equirectangular panorama must be 2:1 unless its manifest declares \
             its coverage (h_coverage_deg, v_coverage_deg)"
        );
    }
    Ok(())
}

/// What a `width` x `height` image covers: the declared coverage, or the full sphere for a 2:1
/// image that declares none.
pub fn coverage_of(width: u32, height: u32, declared: Option<Coverage>) -> anyhow::Result<Coverage> {
    match declared {
        None => check_equirectangular(width, height).map(|()| Coverage::FULL),
        Some(c) if width > 0 && height > 0 => Coverage::new(c.horizontal_deg, c.vertical_deg),
        Some(_) => bail!("panorama is {width}x{height}"),
    }
}

impl WindowConfig {
    /// A cyclic plan of one bank of `count` windows of `kind`, each `width` x `height`.
    pub fn ring(kind: WindowKind, count: u32, width: u32, height: u32) -> Self {
        Self { kind, extra_banks: Vec::new(), count, cyclic: true, width, height }
    }

    /// The plan `index` builds when no window flag is given, at the encoder's input size: N = 16
    /// gnomonic views in four banks, 60° level, 60° tilted up 20°, 45° and 90° (the dev protocols'
    /// best; docs/RESULTS.md, "Window banks").
    pub fn product_default(width: u32, height: u32) -> Self {
        Self {
            extra_banks: Self::DEFAULT_EXTRA_BANKS.to_vec(),
            ..Self::ring(WindowKind::gnomonic(60.0), 16, width, height)
        }
    }

    /// The banks the default plan adds after its first (60° level) one.
    pub const DEFAULT_EXTRA_BANKS: [WindowKind; 3] = [
        WindowKind::Gnomonic { fov_deg: 60.0, pitch_deg: 20.0 },
        WindowKind::Gnomonic { fov_deg: 45.0, pitch_deg: 0.0 },
        WindowKind::Gnomonic { fov_deg: 90.0, pitch_deg: 0.0 },
    ];

    /// Every bank's kind, in row order.
    pub fn banks(&self) -> impl Iterator<Item = WindowKind> + '_ {
        std::iter::once(self.kind).chain(self.extra_banks.iter().copied())
    }

    pub fn bank_count(&self) -> usize {
        1 + self.extra_banks.len()
    }

    /// The bank a window of this plan belongs to.
    pub fn bank_of(&self, window: &Window) -> usize {
        (window.index / self.count.max(1)) as usize
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        if self.count == 0 {
            bail!("a window plan needs at least one window");
        }
        if self.width == 0 || self.height == 0 {
            bail!("window size must be positive, got {}x{}", self.width, self.height);
        }
        if self.kind == WindowKind::Resize && self.count != 1 {
            bail!("a resize plan has exactly one window (the whole panorama), got {}", self.count);
        }
        for (i, kind) in self.banks().enumerate() {
            if kind == WindowKind::Resize && self.bank_count() > 1 {
                bail!("a resize plan has one window and no other bank");
            }
            if self.banks().take(i).any(|k| k == kind) {
                bail!("bank {kind:?} is planned twice");
            }
            if let WindowKind::Gnomonic { fov_deg, pitch_deg } = kind {
                if !(1.0..=170.0).contains(&fov_deg) {
                    bail!("gnomonic field of view must be in [1, 170] degrees, got {fov_deg}");
                }
                if !(-60.0..=60.0).contains(&pitch_deg) {
                    bail!("gnomonic pitch must be in [-60, 60] degrees, got {pitch_deg}");
                }
            }
        }
        Ok(())
    }

    /// The horizontal field of view of every window of the first bank.
    pub fn fov_deg(&self) -> f64 {
        fov_of(self.kind)
    }

    /// Where the windows of a `pano_width` x `pano_height` panorama sit (a full 2:1 panorama).
    pub fn plan(&self, pano_width: u32, pano_height: u32) -> anyhow::Result<Vec<Window>> {
        self.plan_covering(pano_width, pano_height, None)
    }

    /// Where the windows of a panorama with this declared coverage sit (None: a full 2:1 one),
    /// bank by bank. Windows keep the stride 360° / N and start at yaw 0; in a panorama that does
    /// not go all the way round, only those that fit inside it are planned.
    pub fn plan_covering(
        &self,
        pano_width: u32,
        pano_height: u32,
        coverage: Option<Coverage>,
    ) -> anyhow::Result<Vec<Window>> {
        self.validate()?;
        let coverage = coverage_of(pano_width, pano_height, coverage)?;
        let mut windows = Vec::with_capacity(self.count as usize * self.bank_count());
        for (bank, kind) in self.banks().enumerate() {
            windows.extend(self.plan_bank(bank as u32, kind, pano_width, pano_height, &coverage)?);
        }
        Ok(windows)
    }

    /// The ring of one bank.
    fn plan_bank(
        &self,
        bank: u32,
        kind: WindowKind,
        pano_width: u32,
        pano_height: u32,
        coverage: &Coverage,
    ) -> anyhow::Result<Vec<Window>> {
        let span = coverage.horizontal_deg;
        let cyclic = self.cyclic && coverage.wraps();
        let fov = fov_of(kind);
        let stride = 360.0 / self.count as f64;
        let mut windows = Vec::with_capacity(self.count as usize);
        for i in 0..self.count {
            let left = i as f64 * stride;
            if !cyclic && left + fov > span + 1e-9 {
                continue;
            }
            let yaw_deg = (left + fov / 2.0).rem_euclid(360.0);
            let (bbox, pitch_deg) = match kind {
                WindowKind::Strip => (square_box(left, span, pano_width, 0, pano_height), 0.0),
                WindowKind::Band => {
                    let side = band_side(pano_width, span);
                    let y = (pano_height.saturating_sub(side)) / 2;
                    (square_box(left, span, pano_width, y, side.min(pano_height)), 0.0)
                }
                WindowKind::Resize => (PixelBox { x: 0, y: 0, width: pano_width, height: pano_height }, 0.0),
                WindowKind::Gnomonic { fov_deg, pitch_deg } => {
                    let view = View { pitch_deg, ..View::level(yaw_deg, fov_deg, self.width, self.height) };
                    (gnomonic_box(&view, coverage, pano_width, pano_height), pitch_deg)
                }
            };
            windows.push(Window { index: bank * self.count + i, yaw_deg, fov_deg: fov, pitch_deg, bbox });
        }
        if windows.is_empty() {
            bail!("a panorama covering {span}° is narrower than one {fov}° window");
        }
        Ok(windows)
    }

    /// Cuts every planned window out of `panorama`, in plan order.
    pub fn render(&self, panorama: &RgbImage) -> anyhow::Result<(Vec<Window>, Vec<RgbImage>)> {
        self.render_covering(panorama, None)
    }

    /// [`WindowConfig::render`] for a panorama with this declared coverage. A gnomonic view that
    /// reaches past the covered latitudes shows black there, so that every window keeps the
    /// plan's field of view (horizontally, windows are planned inside the coverage).
    pub fn render_covering(
        &self,
        panorama: &RgbImage,
        coverage: Option<Coverage>,
    ) -> anyhow::Result<(Vec<Window>, Vec<RgbImage>)> {
        let windows = self.plan_covering(panorama.width(), panorama.height(), coverage)?;
        let coverage = coverage_of(panorama.width(), panorama.height(), coverage)?;
        let mut images = Vec::with_capacity(windows.len());
        for (bank, kind) in self.banks().enumerate() {
            let ring: Vec<Window> = windows.iter().filter(|w| self.bank_of(w) == bank).copied().collect();
            images.extend(self.render_bank(kind, &ring, panorama, &coverage)?);
        }
        Ok((windows, images))
    }

    /// Cuts out the one planned window with this index (see [`Window::index`]); None when the plan
    /// has no such window for this panorama.
    pub fn render_window(
        &self,
        panorama: &RgbImage,
        coverage: Option<Coverage>,
        index: u32,
    ) -> anyhow::Result<Option<(Window, RgbImage)>> {
        let windows = self.plan_covering(panorama.width(), panorama.height(), coverage)?;
        let Some(window) = windows.into_iter().find(|w| w.index == index) else {
            return Ok(None);
        };
        let coverage = coverage_of(panorama.width(), panorama.height(), coverage)?;
        let kind = self.banks().nth(self.bank_of(&window)).expect("a planned window's bank");
        let image = self.render_bank(kind, &[window], panorama, &coverage)?.pop().expect("one image a window");
        Ok(Some((window, image)))
    }

    /// The images of one bank's planned windows.
    fn render_bank(
        &self,
        kind: WindowKind,
        windows: &[Window],
        panorama: &RgbImage,
        coverage: &Coverage,
    ) -> anyhow::Result<Vec<RgbImage>> {
        let span = coverage.horizontal_deg;
        Ok(match kind {
            WindowKind::Strip => {
                let side = self.height;
                // The strip keeps 8 windows' width per 360°.
                let strip_width =
                    if coverage.wraps() { 8 * side } else { (8.0 * side as f64 * span / 360.0).round() as u32 };
                let strip = imageops::resize(panorama, strip_width, side, ResizeFilter::Bilinear, None)?;
                windows
                    .iter()
                    .map(|w| {
                        let mut x = left_column(w, strip_width, fov_of(kind), span);
                        if !coverage.wraps() {
                            x = x.min(strip_width.saturating_sub(side));
                        }
                        crop_wrapped(&strip, x, 0, side, side)
                    })
                    .collect()
            }
            WindowKind::Band => windows
                .iter()
                .map(|w| crop_wrapped(panorama, w.bbox.x, w.bbox.y, w.bbox.width, w.bbox.height))
                .collect(),
            WindowKind::Gnomonic { fov_deg, pitch_deg } => windows
                .iter()
                .map(|w| {
                    let view = View { pitch_deg, ..View::level(w.yaw_deg, fov_deg, self.width, self.height) };
                    view.render_covering(panorama, coverage)
                })
                .collect(),
            WindowKind::Resize => {
                vec![imageops::resize(panorama, self.width, self.height, ResizeFilter::Bilinear, None)?]
            }
        })
    }
}

/// The horizontal field of view of a window of this kind.
fn fov_of(kind: WindowKind) -> f64 {
    match kind {
        WindowKind::Strip | WindowKind::Band => 45.0,
        WindowKind::Gnomonic { fov_deg, .. } => fov_deg,
        WindowKind::Resize => 360.0,
    }
}

/// The first column of a window in an image `image_width` wide covering `span_deg` of yaw.
fn left_column(window: &Window, image_width: u32, fov_deg: f64, span_deg: f64) -> u32 {
    let left = (window.yaw_deg - fov_deg / 2.0).rem_euclid(360.0);
    ((left / span_deg * image_width as f64).round() as u32) % image_width
}

/// The side of a band window: 45° of a panorama `pano_width` wide covering `span_deg` (1/8 of a
/// full one's width).
fn band_side(pano_width: u32, span_deg: f64) -> u32 {
    (pano_width as f64 * 45.0 / span_deg).floor() as u32
}

/// A box from yaw `left` spanning 45°, rows `y..y+height`, in a panorama covering `span_deg`.
fn square_box(left_deg: f64, span_deg: f64, pano_width: u32, y: u32, height: u32) -> PixelBox {
    let x = ((left_deg / span_deg * pano_width as f64).round() as u32) % pano_width;
    PixelBox { x, y, width: band_side(pano_width, span_deg), height }
}

/// The bounding box in panorama pixels of everything a gnomonic view sees, clipped to what the
/// panorama covers.
fn gnomonic_box(view: &View, coverage: &Coverage, pano_width: u32, pano_height: u32) -> PixelBox {
    const STEPS: u32 = 64;
    let (w, h) = (view.width as f64, view.height as f64);
    let mut border = Vec::with_capacity(4 * STEPS as usize + 4);
    for s in 0..=STEPS {
        let t = s as f64 / STEPS as f64;
        border.extend([(t * w, 0.0), (t * w, h), (0.0, t * h), (w, t * h)]);
    }
    let (mut min_dx, mut max_dx, mut min_lat, mut max_lat) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (u, v) in border {
        let (yaw, lat) = view.pixel_to_sphere(u, v);
        let dx = (yaw - view.yaw_deg + 180.0).rem_euclid(360.0) - 180.0;
        (min_dx, max_dx) = (min_dx.min(dx), max_dx.max(dx));
        (min_lat, max_lat) = (min_lat.min(lat), max_lat.max(lat));
    }
    let px_per_deg = pano_width as f64 / coverage.horizontal_deg;
    let (x, width) = if coverage.wraps() {
        let left = (view.yaw_deg + min_dx).rem_euclid(360.0);
        let x = ((left * px_per_deg).floor() as u32) % pano_width;
        (x, (((max_dx - min_dx) * px_per_deg).ceil() as u32).min(pano_width))
    } else {
        let x = (((view.yaw_deg + min_dx) * px_per_deg).floor().max(0.0) as u32).min(pano_width - 1);
        let right = ((view.yaw_deg + max_dx) * px_per_deg).ceil().min(pano_width as f64) as u32;
        (x, right.max(x + 1) - x)
    };
    let half = coverage.vertical_deg / 2.0;
    let row = |lat: f64| (half - lat) / coverage.vertical_deg * pano_height as f64;
    let y = (row(max_lat).floor().max(0.0) as u32).min(pano_height - 1);
    let bottom = row(min_lat).ceil().min(pano_height as f64) as u32;
    PixelBox { x, y, width, height: bottom.max(y + 1) - y }
}

#[cfg(test)]
mod tests {
    use image::Rgb;

    use super::*;

    /// A panorama whose pixels encode their own coordinates.
    fn coordinate_pano(width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| Rgb([(x % 256) as u8, (x / 256) as u8, y as u8]))
    }

    fn config(kind: WindowKind, count: u32) -> WindowConfig {
        WindowConfig::ring(kind, count, 32, 32)
    }

    #[test]
    fn band_windows_are_pixel_exact_across_the_seam() {
        let pano = coordinate_pano(512, 256);
        let cfg = config(WindowKind::Band, 16);
        let (windows, images) = cfg.render(&pano).unwrap();
        assert_eq!(windows.len(), 16);
        // Window 15 starts at 337.5° = column 480 and is 64 wide: columns 480..512 then 0..32.
        let last = &windows[15];
        assert_eq!(last.bbox, PixelBox { x: 480, y: 96, width: 64, height: 64 });
        assert_eq!(last.yaw_deg, 0.0, "centred on the seam");
        let image = &images[15];
        assert_eq!(image.get_pixel(31, 0).0, [255, 1, 96], "last column before the seam");
        assert_eq!(image.get_pixel(32, 0).0, [0, 0, 96], "first column after the seam");
        assert_eq!(image.get_pixel(63, 63).0, [31, 0, 159]);
        assert_eq!(
            last.bbox.split_at_seam(512),
            vec![PixelBox { x: 480, y: 96, width: 32, height: 64 }, PixelBox { x: 0, y: 96, width: 32, height: 64 }]
        );
    }

    #[test]
    fn strip_windows_wrap_in_the_squashed_strip() {
        let pano = coordinate_pano(2048, 1024);
        let cfg = config(WindowKind::Strip, 8);
        let (windows, images) = cfg.render(&pano).unwrap();
        assert_eq!(windows.len(), 8);
        assert!(images.iter().all(|i| i.dimensions() == (32, 32)));
        assert_eq!(windows[3].yaw_deg, 3.0 * 45.0 + 22.5);
        let shifted = WindowConfig { count: 16, ..cfg };
        let (windows, images) = shifted.render(&pano).unwrap();
        // Window 15 starts at 337.5°: its left half is the strip's last 16 columns, its right half the first.
        assert_eq!(windows[15].bbox.x, 1920);
        let strip_first = &images[0];
        let wrapped = &images[15];
        assert_eq!(wrapped.get_pixel(16, 5), strip_first.get_pixel(0, 5));
    }

    #[test]
    fn non_cyclic_plans_drop_the_windows_that_cross_the_seam() {
        let cfg = WindowConfig { cyclic: false, ..config(WindowKind::Strip, 16) };
        let windows = cfg.plan(2048, 1024).unwrap();
        assert_eq!(windows.len(), 15, "window 15 (337.5° + 45°) would wrap");
        assert!(windows.iter().all(|w| w.bbox.x + w.bbox.width <= 2048));
    }

    #[test]
    fn gnomonic_windows_centre_on_their_yaw_and_bound_their_view() {
        let cfg = WindowConfig::ring(WindowKind::gnomonic(60.0), 12, 64, 64);
        let windows = cfg.plan(3600, 1800).unwrap();
        assert_eq!(windows[0].yaw_deg, 30.0);
        assert_eq!(windows[11].yaw_deg, 0.0);
        // A level 60°x60° view spans at least 60° of yaw (more at its corners) around its centre.
        let b = windows[0].bbox;
        assert!((b.x <= 1 || b.x >= 3599) && b.width >= 600, "{b:?}");
        let seam = windows[11].bbox;
        assert!(seam.x + seam.width > 3600, "the window centred on the seam wraps: {seam:?}");
        assert!(b.y < 900 && b.y + b.height > 900, "covers the horizon");
    }

    #[test]
    fn pitched_gnomonic_windows_look_up_and_name_their_pitch() {
        let level = WindowConfig::ring(WindowKind::gnomonic(60.0), 8, 64, 64);
        let up = WindowConfig { kind: WindowKind::Gnomonic { fov_deg: 60.0, pitch_deg: 20.0 }, ..level.clone() };
        let (l, u) = (level.plan(3600, 1800).unwrap()[2].bbox, up.plan(3600, 1800).unwrap()[2].bbox);
        // 10 px a degree: the level view spans latitudes ±30° or more, the tilted one reaches 50° up.
        assert!(u.y + 150 < l.y, "the tilted window reaches higher: {u:?} against {l:?}");
        assert!(u.y + u.height < l.y + l.height, "and ends higher: {u:?} against {l:?}");
        // Its centre row is the horizon's 20° up: the pixel at the image centre looks at 20° latitude.
        let pano = coordinate_pano(720, 360);
        let (_, images) = up.render(&pano).unwrap();
        let [_, _, row] = images[0].get_pixel(32, 32).0;
        assert!((i32::from(row) - (180 - 40)).abs() <= 2, "centre row {row}");
        // A level plan keeps the JSON it had before pitch existed (calibration keys name it).
        assert_eq!(serde_json::to_string(&level.kind).unwrap(), r#"{"kind":"gnomonic","fov_deg":60.0}"#);
        assert!(serde_json::to_string(&up.kind).unwrap().contains(r#""pitch_deg":20.0"#));
        let parsed: WindowKind = serde_json::from_str(r#"{"kind":"gnomonic","fov_deg":60.0}"#).unwrap();
        assert_eq!(parsed, WindowKind::gnomonic(60.0));
        assert!(
            WindowConfig { kind: WindowKind::Gnomonic { fov_deg: 60.0, pitch_deg: 75.0 }, ..level }.validate().is_err()
        );
    }

    #[test]
    fn banks_plan_one_ring_each_with_indexes_that_name_the_bank() {
        let tilted = WindowKind::Gnomonic { fov_deg: 60.0, pitch_deg: 20.0 };
        let one = WindowConfig::ring(WindowKind::gnomonic(60.0), 8, 32, 32);
        let banks = WindowConfig { extra_banks: vec![tilted, WindowKind::gnomonic(90.0)], ..one.clone() };
        let pano = coordinate_pano(720, 360);
        let (windows, images) = banks.render(&pano).unwrap();
        assert_eq!((windows.len(), images.len()), (24, 24));
        assert_eq!(windows.iter().map(|w| w.index).collect::<Vec<_>>(), (0..24).collect::<Vec<_>>());
        let bank_of: Vec<usize> = windows.iter().map(|w| banks.bank_of(w)).collect();
        assert_eq!(bank_of, [[0; 8], [1; 8], [2; 8]].concat());
        // Each bank is the ring a one-bank plan of its kind would cut, pixel for pixel.
        for (bank, kind) in banks.banks().enumerate() {
            let (alone, alone_images) = WindowConfig { kind, ..one.clone() }.render(&pano).unwrap();
            for (i, (w, image)) in alone.iter().zip(&alone_images).enumerate() {
                let row = bank * 8 + i;
                assert_eq!((windows[row].yaw_deg, windows[row].bbox), (w.yaw_deg, w.bbox), "bank {bank} window {i}");
                assert_eq!(&images[row], image, "bank {bank} window {i}");
            }
        }
        assert_eq!((windows[8].pitch_deg, windows[8].fov_deg), (20.0, 60.0));
        let (window, image) = banks.render_window(&pano, None, 17).unwrap().unwrap();
        assert_eq!((window, &image), (windows[17], &images[17]), "one window alone renders as in the plan");
        assert!(banks.render_window(&pano, None, 24).unwrap().is_none());
        assert_eq!((windows[16].yaw_deg, windows[16].fov_deg, windows[16].pitch_deg), (45.0, 90.0, 0.0));
        // A partial panorama plans each bank's windows that fit, and keeps their bank in the index.
        let half = Some(Coverage::new(180.0, 90.0).unwrap());
        let partial = banks.plan_covering(1800, 900, half).unwrap();
        let indexes: Vec<u32> = partial.iter().map(|w| w.index).collect();
        assert_eq!(indexes, vec![0, 1, 2, 8, 9, 10, 16, 17, 18], "45° stride: 60° and 90° views from 0°, 45°, 90°");
        // One bank keeps its old JSON; banks round-trip.
        assert!(!serde_json::to_string(&one).unwrap().contains("extra_banks"));
        let json = serde_json::to_string(&banks).unwrap();
        assert_eq!(serde_json::from_str::<WindowConfig>(&json).unwrap(), banks);
        // A bank twice, or a resize among banks, is refused.
        assert!(WindowConfig { extra_banks: vec![WindowKind::gnomonic(60.0)], ..one.clone() }.validate().is_err());
        let resize = WindowConfig { extra_banks: vec![WindowKind::Band], ..config(WindowKind::Resize, 1) };
        assert!(resize.validate().is_err());
    }

    #[test]
    fn resize_is_one_window_of_the_whole_panorama() {
        let pano = coordinate_pano(512, 256);
        let cfg = config(WindowKind::Resize, 1);
        let (windows, images) = cfg.render(&pano).unwrap();
        assert_eq!(windows.len(), 1);
        assert_eq!(windows[0].bbox, PixelBox { x: 0, y: 0, width: 512, height: 256 });
        assert_eq!((windows[0].yaw_deg, windows[0].fov_deg), (180.0, 360.0));
        assert_eq!(images[0].dimensions(), (32, 32));
        assert!(config(WindowKind::Resize, 16).plan(512, 256).is_err(), "a resize plan has one window");
    }

    #[test]
    fn partial_panoramas_plan_windows_inside_their_coverage() {
        // 180° x 90° at 10 px per degree: column x is yaw x / 10, row y is latitude 45 - y / 10.
        let half = Some(Coverage::new(180.0, 90.0).unwrap());
        let cfg = WindowConfig::ring(WindowKind::gnomonic(60.0), 16, 64, 64);
        let windows = cfg.plan_covering(1800, 900, half).unwrap();
        // Stride 22.5°; a 60° window fits from yaw 0 up to a left edge of 120°: windows 0..=5.
        assert_eq!(windows.iter().map(|w| w.index).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(windows[0].yaw_deg, 30.0);
        assert_eq!(windows[5].yaw_deg, 142.5);
        // Window 0 sees yaw 0..60 (columns 0..600) and latitudes up to ±30° (rows 150..750); the
        // box may take one more pixel on a side where the projection rounds outwards.
        let near = |b: PixelBox, x: u32| {
            (x.saturating_sub(1)..=x).contains(&b.x)
                && (149..=150).contains(&b.y)
                && (600..=602).contains(&b.width)
                && (600..=602).contains(&b.height)
        };
        assert!(near(windows[0].bbox, 0), "{:?}", windows[0].bbox);
        assert!(near(windows[5].bbox, 1125), "{:?}", windows[5].bbox);

        let band = WindowConfig { kind: WindowKind::Band, ..cfg.clone() };
        let windows = band.plan_covering(1800, 900, half).unwrap();
        // 45° windows, 450 px square, centred on the horizon (row 450); left edges up to 135°.
        assert_eq!(windows.len(), 7);
        assert_eq!(windows[1].bbox, PixelBox { x: 225, y: 225, width: 450, height: 450 });
        assert_eq!(windows[6].bbox.x + windows[6].bbox.width, 1800);

        // A 360° band that is only 60° tall still wraps at its seam.
        let band360 = Some(Coverage::new(360.0, 60.0).unwrap());
        let windows = cfg.plan_covering(3600, 600, band360).unwrap();
        assert_eq!(windows.len(), 16);
        assert!(windows[15].bbox.x + windows[15].bbox.width > 3600, "{:?}", windows[15].bbox);
        assert_eq!((windows[0].bbox.y, windows[0].bbox.height), (0, 600), "the view is taller than the band");

        assert!(
            cfg.plan_covering(1800, 900, Some(Coverage::new(50.0, 90.0).unwrap())).is_err(),
            "narrower than a window"
        );
        assert!(Coverage::new(0.0, 90.0).is_err() && Coverage::new(180.0, 200.0).is_err());
    }

    #[test]
    fn partial_panoramas_render_at_the_declared_scale() {
        // 180° x 60° in 1800x600: a coordinate image, so a sample names the pixel it came from.
        let pano = coordinate_pano(1800, 600);
        let coverage = Coverage::new(180.0, 60.0).unwrap();
        let view = View::level(100.0, 20.0, 21, 21);
        let out = view.render_covering(&pano, &coverage);
        // The centre pixel looks at yaw 100°, latitude 0: column 1000, row 300.
        let [lo, hi, row] = out.get_pixel(10, 10).0;
        assert_eq!((u32::from(lo) + 256 * u32::from(hi), row), (1000, 44), "{:?}", out.get_pixel(10, 10));
        // A 90°-tall view over a 60°-tall image: its top and bottom rows are outside, black.
        let tall = View::level(90.0, 90.0, 32, 32);
        let out = tall.render_covering(&pano, &coverage);
        assert_eq!(out.get_pixel(16, 0).0, [0, 0, 0]);
        assert_eq!(out.get_pixel(16, 31).0, [0, 0, 0]);
        assert_ne!(out.get_pixel(16, 16).0, [0, 0, 0]);
        // Full coverage renders exactly as a plain render.
        let full = coordinate_pano(720, 360);
        assert_eq!(view.render_covering(&full, &Coverage::FULL), view.render(&full));

        let strip = WindowConfig { kind: WindowKind::Strip, ..config(WindowKind::Strip, 8) };
        let (windows, images) = strip.render_covering(&pano, Some(coverage)).unwrap();
        assert_eq!(windows.len(), 4, "four 45° windows in 180°");
        assert!(images.iter().all(|i| i.dimensions() == (32, 32)));
    }

    #[test]
    fn other_shapes_and_bad_plans_are_refused() {
        let cfg = config(WindowKind::Band, 8);
        let err = cfg.plan(1000, 600).unwrap_err().to_string();
        assert!(err.contains("2:1") && err.contains("h_coverage_deg"), "{err}");
        assert_eq!(cfg.plan_covering(1000, 600, Some(Coverage::new(200.0, 120.0).unwrap())).unwrap().len(), 4);
        assert!(WindowConfig { count: 0, ..cfg.clone() }.plan(200, 100).is_err());
        assert!(WindowConfig { kind: WindowKind::gnomonic(180.0), ..cfg }.plan(200, 100).is_err());
    }
}
