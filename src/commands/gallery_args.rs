//! Flags that describe a gallery: where it is and how its windows are cut.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use panoloc::encoder::EncoderConfig;
use panoloc::gallery::{self, Dtype, GalleryConfig};
use panoloc::rerank::{RerankParams, Reranker};
use panoloc::search::SearchParams;
use panoloc::windows::{WindowConfig, WindowKind};

#[derive(Args, Clone)]
pub struct GalleryDir {
    /// The gallery directory.
    #[arg(long, default_value = gallery::DEFAULT_DIR, env = "PANOLOC_GALLERY")]
    pub gallery: PathBuf,
}

/// Where a gallery is: a directory (the embedded store, the default), or a PostgreSQL + pgvector
/// database that several nodes share.
#[derive(Args, Clone)]
pub struct StoreArgs {
    #[command(flatten)]
    pub dir: GalleryDir,
    /// A PostgreSQL + pgvector database holding the gallery (postgres://...), instead of --gallery.
    #[arg(long, env = "PANOLOC_DATABASE_URL")]
    pub database_url: Option<String>,
}

impl StoreArgs {
    /// Where the gallery is, for messages (a URL without its password).
    pub fn describe(&self) -> String {
        match &self.database_url {
            Some(url) => panoloc::pgstore::redacted(url),
            None => self.dir.gallery.display().to_string(),
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Kind {
    /// Rectilinear views that look like photos (the default; far more accurate).
    Gnomonic,
    /// The horizon band at the panorama's own aspect.
    Band,
    /// The PanoVPR paper's squashed H x 8H strip.
    Strip,
    /// One window: the whole panorama resized (the baseline); implies --window-count 1.
    Resize,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum StoredDtype {
    F32,
    F16,
}

/// How a new gallery cuts and stores its windows (ignored, but checked, for an existing one).
#[derive(Args, Clone)]
pub struct WindowArgs {
    /// How windows are cut: gnomonic views, the horizon band, the paper's strip, or one resized image.
    #[arg(long = "windows", value_enum, default_value_t = Kind::Gnomonic)]
    pub kind: Kind,
    /// Windows per panorama (stride 360°/N).
    #[arg(long = "window-count", default_value_t = 16)]
    pub count: u32,
    /// Horizontal field of view of gnomonic windows, degrees.
    #[arg(long, default_value_t = 60.0)]
    pub fov: f64,
    /// Tilt of gnomonic windows, degrees up (phones are often held tilted up at buildings).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub pitch: f64,
    /// More window banks after the first: a ring of N gnomonic views of each `FOV[@PITCH]`, comma
    /// separated (`45,90,60@20`: 45° and 90° level views and 60° views tilted up 20°); `none` for
    /// one bank. Each bank adds the index time and bytes of one. Default: `60@20,45,90` after the
    /// default first bank (gnomonic 60° level), none after any other.
    #[arg(long, value_parser = parse_banks)]
    pub banks: Option<Banks>,
    /// Drop the windows that would wrap around the seam.
    #[arg(long)]
    pub no_cyclic: bool,
    /// Rendered window size WxH; default: the encoder's input size.
    #[arg(long)]
    pub window_size: Option<String>,
    /// Descriptor storage in segments.
    #[arg(long, value_enum, default_value_t = StoredDtype::F32)]
    pub dtype: StoredDtype,
}

impl WindowArgs {
    pub fn gallery_config(&self, encoder: &EncoderConfig) -> anyhow::Result<GalleryConfig> {
        let (width, height) = match &self.window_size {
            Some(size) => {
                let (w, h) = size.split_once('x').context("--window-size must look like 224x224")?;
                (w.parse().context("--window-size width")?, h.parse().context("--window-size height")?)
            }
            None => (encoder.preprocess.width, encoder.preprocess.height),
        };
        let kind = match self.kind {
            Kind::Gnomonic => WindowKind::Gnomonic { fov_deg: self.fov, pitch_deg: self.pitch },
            Kind::Band => WindowKind::Band,
            Kind::Strip => WindowKind::Strip,
            Kind::Resize => WindowKind::Resize,
        };
        if self.count == 0 {
            bail!("--window-count must be at least 1");
        }
        // The resize baseline is one window whatever the default count says.
        let count = if kind == WindowKind::Resize { 1 } else { self.count };
        let default_first = kind == WindowKind::gnomonic(60.0);
        let extra_banks = match &self.banks {
            Some(banks) => banks.0.clone(),
            None if default_first => WindowConfig::DEFAULT_EXTRA_BANKS.to_vec(),
            None => Vec::new(),
        };
        let windows = WindowConfig { kind, extra_banks, count, cyclic: !self.no_cyclic, width, height };
        windows.validate()?;
        let dtype = match self.dtype {
            StoredDtype::F32 => Dtype::F32,
            StoredDtype::F16 => Dtype::F16,
        };
        Ok(GalleryConfig { encoder: encoder.id(), windows, dtype })
    }
}

/// The banks of `--banks`.
#[derive(Clone, Debug, PartialEq)]
pub struct Banks(pub Vec<WindowKind>);

fn parse_banks(text: &str) -> Result<Banks, String> {
    if text.trim() == "none" {
        return Ok(Banks(Vec::new()));
    }
    text.split(',')
        .map(|bank| {
            let (fov, pitch) = bank.trim().split_once('@').unwrap_or((bank.trim(), "0"));
            let fov_deg = fov.parse().map_err(|e| format!("bank {bank:?}: field of view: {e}"))?;
            let pitch_deg = pitch.parse().map_err(|e| format!("bank {bank:?}: pitch: {e}"))?;
            Ok(WindowKind::Gnomonic { fov_deg, pitch_deg })
        })
        .collect::<Result<_, String>>()
        .map(Banks)
}

/// How a search finds its candidates.
#[derive(Args, Clone)]
pub struct SearchArgs {
    /// Brute force over every window instead of the HNSW graphs (for evaluation).
    #[arg(long)]
    pub exact: bool,
    /// HNSW search breadth.
    #[arg(long, default_value_t = SearchParams::default().ef)]
    pub ef: usize,
    /// Windows asked of each segment's graph before exact re-scoring.
    #[arg(long, default_value_t = SearchParams::default().ann_k)]
    pub ann_k: usize,
    /// Re-rank the top K panoramas by verified local matches (20, the default, measured best; 0:
    /// off; a gallery without stored local features, `panoloc gallery local-features`, is
    /// searched without).
    #[arg(long, default_value_t = RerankParams::DEFAULT_K)]
    pub rerank: usize,
    /// Weight of the verified share of the query's patches added to the cosine when re-ranking.
    #[arg(long, default_value_t = RerankParams::DEFAULT_WEIGHT)]
    pub rerank_weight: f32,
}

impl SearchArgs {
    pub fn params(&self, top_n: usize) -> SearchParams {
        SearchParams { top_n, ann_k: self.ann_k, ef: self.ef, exact: self.exact, prior: None }
    }

    /// The re-ranker for these flags over a view of either store; None when off or the gallery
    /// keeps no local features.
    pub fn reranker(&self, view: &dyn panoloc::gallery::StoreView) -> anyhow::Result<Option<Reranker>> {
        let params = RerankParams { weight: self.rerank_weight, ..RerankParams::with_k(self.rerank) };
        Reranker::for_view(view, &view.config().encoder, params)
    }
}

/// A runtime for the async gallery from synchronous commands.
/// `--top-n`, within the bound the API also checks (`SearchParams::checked_top_n`).
pub fn top_n(text: &str) -> Result<usize, String> {
    let n: usize = text.parse().map_err(|e| format!("{e}"))?;
    SearchParams::checked_top_n(n).map_err(|e| e.to_string())
}

pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread().enable_all().build()?)
}

/// A runtime for a Postgres gallery: its reads wait on the runtime from the command's thread, which
/// needs worker threads to drive the connections (see `panoloc::pgstore::PgView`).
pub fn postgres_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct Flags {
        #[command(flatten)]
        windows: WindowArgs,
    }

    #[test]
    fn no_window_flags_give_the_product_default_plan() {
        use clap::Parser;
        let encoder = EncoderConfig::product_default();
        let config = Flags::parse_from(["panoloc"]).windows.gallery_config(&encoder).unwrap();
        let (w, h) = (encoder.preprocess.width, encoder.preprocess.height);
        assert_eq!(config.windows, WindowConfig::product_default(w, h));
        assert_eq!(config.windows.bank_count(), 4);
        let banks = |argv: &[&str]| {
            let argv = std::iter::once("panoloc").chain(argv.iter().copied());
            Flags::parse_from(argv).windows.gallery_config(&encoder).unwrap().windows.extra_banks
        };
        assert_eq!(
            banks(&["--banks", "45,60@20"]),
            vec![WindowKind::gnomonic(45.0), WindowKind::Gnomonic { fov_deg: 60.0, pitch_deg: 20.0 }]
        );
        assert_eq!(banks(&["--banks", "none"]), vec![]);
        // Another first bank keeps its old meaning, one bank, unless banks are asked for.
        assert_eq!(banks(&["--fov", "45"]), vec![]);
        assert_eq!(banks(&["--windows", "band"]), vec![]);
        assert_eq!(banks(&["--fov", "45", "--banks", "90"]), vec![WindowKind::gnomonic(90.0)]);
    }

    #[test]
    fn banks_parse_as_gnomonic_views() {
        assert_eq!(parse_banks("none").unwrap(), Banks(vec![]));
        let banks = parse_banks("45, 90,60@20,50@-5").unwrap().0;
        assert_eq!(
            banks,
            vec![
                WindowKind::gnomonic(45.0),
                WindowKind::gnomonic(90.0),
                WindowKind::Gnomonic { fov_deg: 60.0, pitch_deg: 20.0 },
                WindowKind::Gnomonic { fov_deg: 50.0, pitch_deg: -5.0 },
            ]
        );
        assert!(parse_banks("wide").unwrap_err().contains("field of view"));
        assert!(parse_banks("60@up").unwrap_err().contains("pitch"));
    }
}
