//! Copies a gallery (`panoloc gallery migrate --from SRC --to DST`) between the embedded store (a
//! directory) and PostgreSQL + pgvector (a `postgres://` URL), either way. It copies the settings
//! (encoder, window plan, dtype), the confidence calibration, the window encoding, and every live
//! panorama under its own id with its metadata, stored image, windows and descriptors; tombstones
//! and finished ingest jobs are history and stay behind, and a source with queued jobs is refused
//! (they would be lost). Local features (re-ranking) live only beside a directory: they are not
//! copied, and the report says so.
//!
//! Reads go through the source's `Store`; writes never half-happen:
//! - into Postgres, one transaction ([`PgImport`]): the database gets the whole gallery at the
//!   commit or, on any failure, nothing, its settings included;
//! - into a directory, a new gallery built beside it under a temporary name, renamed into place once
//!   complete and removed on failure, so the destination never holds part of a gallery.
//!
//! The destination must be empty (a directory that does not exist or has nothing in it, a database
//! holding no gallery, or only the same settings); anything else is refused before a write.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail, ensure};
use serde::Serialize;

use crate::gallery::{
    Access, AddOutcome, Gallery, GalleryConfig, IndexedPanorama, LocalFeatureView, LocalLayout, PanoramaRecord, Store,
    StoreView,
};
use crate::pgstore::{self, PgImport, PgOptions, PgStore};
use crate::progress::{Progress, Unit};

/// Panoramas sealed into one segment at most while a directory is filled (as bulk `index` does).
const SEAL_THRESHOLD: usize = 1 << 16;
/// About this many descriptor values are read and written per batch (256 MB of f32).
const BATCH_VALUES: usize = 1 << 26;

/// One end of a migration.
pub enum Location {
    Dir(PathBuf),
    Postgres(String),
}

impl Location {
    /// A `postgres://` URL, or else a directory.
    pub fn parse(text: &str) -> Self {
        match pgstore::is_database_url(text) {
            true => Self::Postgres(text.to_owned()),
            false => Self::Dir(PathBuf::from(text)),
        }
    }

    /// For messages: the directory, or the URL without its password.
    pub fn describe(&self) -> String {
        match self {
            Self::Dir(dir) => dir.display().to_string(),
            Self::Postgres(url) => pgstore::redacted(url),
        }
    }
}

/// What a migration did, printed as JSON by `gallery migrate`.
#[derive(Serialize)]
pub struct MigrateReport {
    pub from: String,
    pub to: String,
    pub panoramas: usize,
    pub windows: usize,
    pub image_bytes: u64,
    pub calibration: bool,
    pub window_encoding: Option<String>,
    /// Panoramas whose local features (re-ranking's) were copied with them.
    pub local_features: usize,
    pub seconds: f64,
}

/// Copies the gallery at `from` to `to` (one a directory, the other a database) and checks the
/// copy's counts. Runs on a multi-thread runtime: a Postgres view's reads wait on its workers.
pub async fn migrate(from: &Location, to: &Location, batch: Option<u64>) -> anyhow::Result<MigrateReport> {
    if matches!((from, to), (Location::Dir(_), Location::Dir(_)) | (Location::Postgres(_), Location::Postgres(_))) {
        bail!(
            "gallery migrate copies between a gallery directory and a postgres:// database; to copy a directory \
             use `cp -a`, a database `pg_dump`"
        );
    }
    let start = Instant::now();
    let mut report = match from {
        Location::Dir(dir) => {
            let gallery = Gallery::open(dir, Access::ReadOnly, None).await?;
            let report = copy_store(&gallery, from, to, batch).await;
            gallery.close().await;
            report
        }
        Location::Postgres(url) => {
            let store = PgStore::open(url, None, &PgOptions::default()).await?;
            copy_store(&store, from, to, batch).await
        }
    }?;
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Copies `source` to `to` and reads the result back to check it.
async fn copy_store(
    source: &impl Store,
    from: &Location,
    to: &Location,
    batch: Option<u64>,
) -> anyhow::Result<MigrateReport> {
    let queued = source.queued_job_count().await?;
    ensure!(
        queued == 0,
        "refusing to migrate: {} has {queued} queued ingest jobs, which are not copied; let the service index them \
         (or cancel them) first",
        from.describe()
    );
    let config = source.config();
    let calibration = source.stored_calibration().await?;
    let window_encoding = source.window_encoding().await?;
    let view = source.snapshot();
    let mut sink = Sink::begin(to, &config, view.local_layout()).await?;
    let copied = copy_panoramas(source, &*view, &mut sink, batch).await;
    let (written, (image_bytes, local_features)) = match copied {
        Ok(copied) => (sink.finish(calibration.as_deref(), window_encoding.as_deref()).await?, copied),
        Err(err) => {
            if let Err(cleanup) = sink.abort().await {
                tracing::warn!("cleaning up after the failed migration: {cleanup:#}");
            }
            return Err(err.context(format!("migrating to {}; nothing was written there", to.describe())));
        }
    };
    let expected = (view.panorama_count(), view.live_window_count());
    ensure!(
        written == expected,
        "{} reads back {} panoramas and {} windows after the migration, not {} and {}",
        to.describe(),
        written.0,
        written.1,
        expected.0,
        expected.1
    );
    Ok(MigrateReport {
        from: from.describe(),
        to: to.describe(),
        panoramas: expected.0,
        windows: expected.1,
        image_bytes,
        calibration: calibration.is_some(),
        window_encoding,
        local_features,
        seconds: 0.0,
    })
}

/// Every live panorama of `view` into `sink`, `batch` at a time (by default, about [`BATCH_VALUES`]
/// descriptor values), with its local features when it has them; the images' bytes and the
/// panoramas whose local features were copied.
async fn copy_panoramas(
    source: &impl Store,
    view: &impl StoreView,
    sink: &mut Sink,
    batch: Option<u64>,
) -> anyhow::Result<(u64, usize)> {
    let mut image_bytes = 0;
    let mut local_copied = 0;
    let panoramas: Vec<&Arc<PanoramaRecord>> = view.panoramas().collect();
    let per_panorama = view.dim().unwrap_or(1) * (view.live_window_count() / panoramas.len().max(1)).max(1);
    let batch = match batch {
        Some(n) => usize::try_from(n)?,
        None => (BATCH_VALUES / per_panorama).clamp(1, 256),
    };
    let progress = Progress::new("migrate", panoramas.len() as u64, Unit::Items("panoramas"), true);
    for chunk in panoramas.chunks(batch) {
        let descriptors = view.window_descriptors(chunk)?;
        let mut images = Vec::with_capacity(chunk.len());
        let mut windows = Vec::with_capacity(chunk.len());
        let mut local = Vec::with_capacity(chunk.len());
        for p in chunk {
            local.push(view.local_blob(p)?);
            let bytes = source.read_image(&p.image_path, &p.image_sha256).await?;
            let sha256 = crate::sha256::hex(bytes.as_slice())?;
            ensure!(sha256 == p.image_sha256, "panorama {}: its stored image does not match its sha256", p.id);
            image_bytes += bytes.len() as u64;
            images.push(bytes);
            windows.push(view.windows_of(p)?);
        }
        let batch: Vec<IndexedPanorama> = chunk
            .iter()
            .zip(&images)
            .zip(&windows)
            .zip(&descriptors)
            .zip(&local)
            .map(|((((p, image), windows), descriptors), local)| IndexedPanorama {
                meta: crate::gallery::PanoramaMeta {
                    external_id: p.external_id.clone(),
                    position: p.position,
                    heading_deg: p.heading_deg,
                    captured_at: p.captured_at.clone(),
                    coverage: p.coverage,
                },
                width: p.width,
                height: p.height,
                image_bytes: image,
                image_extension: Path::new(&p.image_path).extension().and_then(|e| e.to_str()).unwrap_or("bin"),
                image_sha256: p.image_sha256.clone(),
                windows,
                descriptors,
                reserved_id: Some(p.id),
                local_features: local.as_deref(),
            })
            .collect();
        local_copied += local.iter().filter(|l| l.is_some()).count();
        sink.add(batch).await?;
        progress.inc(chunk.len() as u64);
    }
    progress.finish();
    Ok((image_bytes, local_copied))
}

/// Where the copy goes while it is made.
enum Sink {
    Postgres { import: PgImport, url: String },
    Dir { gallery: Gallery, staging: PathBuf, target: PathBuf },
}

impl Sink {
    /// Refuses a destination that is not empty (or whose settings differ) before writing anything.
    /// With `local`, the destination keeps local features of that layout.
    async fn begin(to: &Location, config: &GalleryConfig, local: Option<&LocalLayout>) -> anyhow::Result<Self> {
        match to {
            Location::Postgres(url) => {
                let mut import = PgImport::begin(url, config, &PgOptions::default()).await?;
                if let Some(layout) = local {
                    import.set_local_layout(layout).await?;
                }
                Ok(Self::Postgres { import, url: url.clone() })
            }
            Location::Dir(target) => {
                ensure_empty_dir(target)?;
                let staging = staging_dir(target)?;
                ensure!(
                    !staging.exists(),
                    "refusing to migrate: {} exists, from a migration that is running or was interrupted; remove it \
                     if none is running",
                    staging.display()
                );
                let mut gallery = Gallery::open(&staging, Access::Write, Some(config)).await?;
                gallery.set_seal_threshold(SEAL_THRESHOLD);
                if let Some(layout) = local {
                    gallery.set_local_layout(layout).await?;
                }
                Ok(Self::Dir { gallery, staging, target: target.clone() })
            }
        }
    }

    async fn add(&mut self, batch: Vec<IndexedPanorama<'_>>) -> anyhow::Result<()> {
        match self {
            Self::Postgres { import, .. } => import.add(&batch).await,
            Self::Dir { gallery, .. } => {
                let ids: Vec<Option<i64>> = batch.iter().map(|p| p.reserved_id).collect();
                for (outcome, id) in gallery.add_many(batch).await?.into_iter().zip(ids) {
                    let id = id.context("a copied panorama keeps its id")?;
                    match outcome.with_context(|| format!("panorama {id}"))? {
                        AddOutcome::Added(added) if added == id => {}
                        other => bail!("panorama {id} was not copied as itself: {other:?}"),
                    }
                }
                Ok(())
            }
        }
    }

    /// Completes the copy with the gallery's calibration and window encoding; the destination's
    /// panoramas and windows, read back.
    async fn finish(self, calibration: Option<&str>, window_encoding: Option<&str>) -> anyhow::Result<(usize, usize)> {
        match self {
            Self::Postgres { mut import, url } => {
                if let Some(json) = calibration {
                    import.set_calibration(json).await?;
                }
                if let Some(encoding) = window_encoding {
                    import.set_window_encoding(encoding).await?;
                }
                import.commit().await?;
                let store = PgStore::open(&url, None, &PgOptions::default()).await?;
                let view = store.snapshot();
                Ok((view.panorama_count(), view.live_window_count()))
            }
            Self::Dir { gallery, staging, target } => {
                let completed = async {
                    if let Some(json) = calibration {
                        gallery.set_stored_calibration(json).await?;
                    }
                    if let Some(encoding) = window_encoding {
                        gallery.set_window_encoding(encoding).await?;
                    }
                    gallery.seal().await?;
                    anyhow::Ok(())
                }
                .await;
                gallery.close().await;
                if let Err(err) = completed.and_then(|()| {
                    // rename(2) replaces an empty directory, so an empty destination takes the copy too.
                    std::fs::rename(&staging, &target)
                        .with_context(|| format!("renaming {} to {}", staging.display(), target.display()))
                }) {
                    remove_staging(&staging);
                    return Err(err);
                }
                let copied = Gallery::open(&target, Access::ReadOnly, None).await?;
                let view = copied.snapshot();
                let counts = (view.panorama_count(), view.live_window_count());
                copied.close().await;
                Ok(counts)
            }
        }
    }

    /// Undoes what was written: the transaction rolled back, the staging directory removed.
    async fn abort(self) -> anyhow::Result<()> {
        match self {
            Self::Postgres { import, .. } => import.abort().await,
            Self::Dir { gallery, staging, .. } => {
                gallery.close().await;
                remove_staging(&staging);
                Ok(())
            }
        }
    }
}

/// A destination directory must not exist yet, or be empty.
fn ensure_empty_dir(dir: &Path) -> anyhow::Result<()> {
    let empty = match std::fs::read_dir(dir) {
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => true,
        Err(err) => return Err(err).with_context(|| format!("reading {}", dir.display())),
        Ok(mut entries) => entries.next().is_none(),
    };
    ensure!(empty || !Gallery::exists(dir), "refusing to migrate: {} holds a gallery already", dir.display());
    ensure!(empty, "refusing to migrate: {} is not empty", dir.display());
    Ok(())
}

/// `DIR/../.NAME.migrating`: beside the destination, so the final rename stays on one filesystem.
fn staging_dir(target: &Path) -> anyhow::Result<PathBuf> {
    let name = target.file_name().with_context(|| format!("{} names no directory", target.display()))?;
    let parent = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    Ok(parent.join(format!(".{}.migrating", name.to_string_lossy())))
}

fn remove_staging(staging: &Path) {
    if let Err(err) = std::fs::remove_dir_all(staging) {
        tracing::warn!("could not remove {}: {err}", staging.display());
    }
}
