//! Writes that change what is searchable: adding panoramas (one at a time or a batch in one
//! transaction) and deleting them (a tombstone).

use std::collections::HashSet;
use std::io::Write;
use std::sync::Arc;

use anyhow::{Context, ensure};
use serde::Serialize;

use super::catalog::{Inserted, NewPanorama, PanoramaMeta, PanoramaRow};
use super::local::{LocalFiles, LocalLayout};
use super::open::record_from_row;
use super::snapshot::{GalleryConfig, HeadEntry, PanoramaRecord, WindowSpan};
use super::{Gallery, IMAGES, remove_quietly};
use crate::durable;
use crate::windows::Window;

/// What adding a panorama did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "outcome", content = "panorama_id", rename_all = "snake_case")]
pub enum AddOutcome {
    Added(i64),
    /// A live panorama already has this image (same sha256); nothing changed.
    Duplicate(i64),
}

impl AddOutcome {
    pub fn panorama_id(self) -> i64 {
        match self {
            Self::Added(id) | Self::Duplicate(id) => id,
        }
    }
}

/// An image file in the gallery, and whether this call wrote it (rather than finding it there).
pub(super) struct StoredImage {
    /// Relative to the gallery directory.
    pub(super) path: String,
    pub(super) created: bool,
}

/// A panorama ready to store: its metadata, encoded image bytes, windows and their descriptors.
pub struct IndexedPanorama<'a> {
    pub meta: PanoramaMeta,
    pub width: u32,
    pub height: u32,
    pub image_bytes: &'a [u8],
    /// File extension of the stored image, e.g. `jpg`.
    pub image_extension: &'a str,
    pub image_sha256: String,
    pub windows: &'a [Window],
    /// One unit-length descriptor per window, from the gallery's encoder.
    pub descriptors: &'a [Vec<f32>],
    /// The id its ingest job reserved (see [`Gallery::enqueue`]); None for a fresh id.
    pub reserved_id: Option<i64>,
    /// Its windows' local features for re-ranking, a blob of the gallery's layout
    /// ([`super::local`]), stored with it; None when the gallery keeps none.
    pub local_features: Option<&'a [u8]>,
}

impl Gallery {
    /// Stores the image, then makes the panorama searchable in one transaction. Seals the head
    /// when it has grown past the threshold.
    pub async fn add(&self, panorama: IndexedPanorama<'_>) -> anyhow::Result<AddOutcome> {
        self.add_many(vec![panorama]).await?.pop().expect("one outcome per panorama")
    }

    /// Adds a batch of panoramas: checks each and stores its image as [`Gallery::add`] does, then
    /// makes them all searchable in one catalog transaction and one snapshot swap, and seals once
    /// if the head reached the threshold (so a segment may pass it by up to one batch). Outcomes
    /// are in input order; a panorama that fails is left out without failing the others. An image
    /// that a live panorama or an earlier panorama of the batch already has is a duplicate.
    pub async fn add_many(&self, batch: Vec<IndexedPanorama<'_>>) -> anyhow::Result<Vec<anyhow::Result<AddOutcome>>> {
        self.ensure_writable()?;
        let config = self.config();
        let mut dim = self.snapshot().dim();
        let mut outcomes: Vec<Option<anyhow::Result<AddOutcome>>> = Vec::with_capacity(batch.len());
        for panorama in &batch {
            let checked = check_panorama(panorama, &config, dim);
            if checked.is_ok() {
                dim = dim.or_else(|| panorama.descriptors.first().map(Vec::len));
            }
            outcomes.push(checked.err().map(Err));
        }

        let _guard = self.write_lock.lock().await;
        let mut news = Vec::new();
        let mut stored = Vec::new();
        let mut windows = Vec::new();
        let mut positions = Vec::new();
        for (i, panorama) in batch.iter().enumerate() {
            if outcomes[i].is_some() {
                continue;
            }
            let image = match self.store_image(
                panorama.image_bytes,
                &panorama.image_sha256,
                panorama.image_extension,
                "add.image_write",
            ) {
                Ok(image) => image,
                Err(err) => {
                    outcomes[i] = Some(Err(err));
                    continue;
                }
            };
            // Before the commit, so a committed panorama has its features.
            if let Err(err) = self.store_local_features(panorama) {
                self.discard_new_image(&image);
                outcomes[i] = Some(Err(err));
                continue;
            }
            news.push(NewPanorama {
                meta: panorama.meta.clone(),
                width: panorama.width,
                height: panorama.height,
                image_sha256: panorama.image_sha256.clone(),
                image_path: image.path.clone(),
                reserved_id: panorama.reserved_id,
            });
            stored.push(image);
            windows.push(
                panorama
                    .windows
                    .iter()
                    .zip(panorama.descriptors)
                    .map(|(w, d)| (w.index, w.yaw_deg, w.fov_deg, d.as_slice()))
                    .collect::<Vec<_>>(),
            );
            positions.push(i);
        }
        let inserts: Vec<_> = news.iter().zip(&windows).map(|(n, w)| (n, w.as_slice())).collect();
        // The snapshot changes only after the commit, so a failed one leaves memory equal to disk.
        crate::phase::mark("add.catalog_commit");
        let inserted = match self.catalog.insert_panoramas(&inserts).await {
            Ok(inserted) => inserted,
            Err(err) => {
                stored.iter().for_each(|image| self.discard_new_image(image));
                return Err(err);
            }
        };
        for (image, result) in stored.iter().zip(&inserted) {
            if result.is_err() {
                self.discard_new_image(image);
            }
        }
        let mut next = (*self.snapshot()).clone();
        for (i, result) in positions.into_iter().zip(inserted) {
            outcomes[i] = Some(match result {
                Ok(Inserted::Existing(id)) => Ok(AddOutcome::Duplicate(id)),
                Ok(Inserted::Added(row)) => {
                    let panorama = &batch[i];
                    let count = panorama.windows.len() as u32;
                    let values = panorama.descriptors.concat();
                    let dim = values.len() / count as usize;
                    next.panoramas.insert(Arc::new(record_from_row(&row, WindowSpan::Head { count })?));
                    next.head.entries.insert(row.id, Arc::new(HeadEntry { panorama_id: row.id, dim, values }));
                    Ok(AddOutcome::Added(row.id))
                }
                Err(err) => Err(err),
            });
        }
        let head_windows: usize = next.head.entries.values().map(|e| e.values.len() / e.dim).sum();
        self.current.store(Arc::new(next));
        drop(_guard);
        // The batch has committed: a failed seal (a full disk) leaves it in the head, searchable, and
        // must not be reported as a failed add. The next add tries again.
        if head_windows >= self.seal_threshold
            && let Err(err) = self.seal_unless_busy().await
        {
            tracing::warn!(error = %format!("{err:#}"), "sealing the head failed; it stays in the catalog");
        }
        Ok(outcomes.into_iter().map(|o| o.expect("every panorama has an outcome")).collect())
    }

    /// Stores an image under its content hash, announcing the write step as `phase`. The write
    /// and its fsync (a second or more for a 128 MiB upload on a slow disk) hold no async worker.
    pub(super) fn store_image(
        &self,
        bytes: &[u8],
        sha256: &str,
        extension: &str,
        phase: &str,
    ) -> anyhow::Result<StoredImage> {
        ensure!(sha256.len() == 64 && sha256.bytes().all(|b| b.is_ascii_hexdigit()), "bad sha256 {sha256:?}");
        ensure!(
            !extension.is_empty() && extension.bytes().all(|b| b.is_ascii_alphanumeric()),
            "bad extension {extension:?}"
        );
        let relative = format!("{IMAGES}/{}/{sha256}.{}", &sha256[..2], extension.to_ascii_lowercase());
        let path = self.dir.join(&relative);
        crate::phase::mark(phase);
        let created = !path.exists();
        if created {
            off_the_workers(|| {
                #[cfg(test)]
                tests::slow_disk(&self.dir);
                // A new shard's entry in `images/` must be durable too, or the image vanishes with it.
                durable::create_dir_all(path.parent().expect("has a parent"))?;
                durable::write_atomic(&path, |f| Ok(f.write_all(bytes)?))
            })?;
        }
        Ok(StoredImage { path: relative, created })
    }

    /// Writes a panorama's local features into the sidecar, checked against its layout.
    fn store_local_features(&self, panorama: &IndexedPanorama<'_>) -> anyhow::Result<()> {
        let Some(blob) = panorama.local_features else { return Ok(()) };
        let snapshot = self.snapshot();
        let files = snapshot.local.as_ref().context("the gallery keeps no local features (no layout was set)")?;
        files.layout().check_blob(blob, panorama.windows.len())?;
        crate::phase::mark("add.local_write");
        off_the_workers(|| files.write(&panorama.image_sha256, blob))
    }

    /// Fixes the layout of the gallery's local features (see [`super::Store::set_local_layout`]).
    pub async fn set_local_layout(&self, layout: &LocalLayout) -> anyhow::Result<()> {
        self.ensure_writable()?;
        let _guard = self.write_lock.lock().await;
        let current = self.snapshot();
        if let Some(files) = &current.local {
            ensure!(files.layout() == layout, "the gallery's local features are {:?}, not {layout:?}", files.layout());
            return Ok(());
        }
        let files = off_the_workers(|| LocalFiles::create(&self.dir, layout))?;
        let mut next = (*current).clone();
        next.local = Some(Arc::new(files));
        self.current.store(Arc::new(next));
        Ok(())
    }

    /// Stores the local features of a live panorama indexed without them.
    pub async fn put_local_features(&self, panorama: &PanoramaRecord, blob: &[u8]) -> anyhow::Result<()> {
        self.ensure_writable()?;
        let snapshot = self.snapshot();
        let files = snapshot.local.as_ref().context("the gallery keeps no local features (no layout was set)")?;
        files.layout().check_blob(blob, panorama.windows.count() as usize)?;
        off_the_workers(|| files.write(&panorama.image_sha256, blob))
    }

    /// Removes an image this process just stored when the transaction that would have named it
    /// failed. Under the write lock, so nothing else can have started to use the file.
    pub(super) fn discard_new_image(&self, image: &StoredImage) {
        if image.created {
            remove_quietly(&self.dir.join(&image.path));
        }
    }

    /// Tombstones a panorama: it leaves search at once; compaction reclaims its rows later.
    pub async fn delete(&self, id: i64) -> anyhow::Result<bool> {
        self.ensure_writable()?;
        let _guard = self.write_lock.lock().await;
        if !self.catalog.tombstone(id).await? {
            return Ok(false);
        }
        let mut next = (*self.snapshot()).clone();
        next.panoramas.remove(id);
        next.head.entries.remove(&id);
        self.current.store(Arc::new(next));
        Ok(true)
    }

    /// Removes the stored images of purged panoramas, unless a remaining panorama (the same image
    /// ingested again) still uses the file. Under the write lock, so no add can race it.
    pub(super) async fn remove_unreferenced_images(&self, purged: &[PanoramaRow]) -> anyhow::Result<()> {
        if purged.is_empty() {
            return Ok(());
        }
        let _guard = self.write_lock.lock().await;
        let mut used: HashSet<String> = self.catalog.panoramas().await?.into_iter().map(|p| p.image_path).collect();
        used.extend(self.catalog.queued_images().await?);
        for p in purged.iter().filter(|p| !used.contains(&p.image_path)) {
            remove_quietly(&self.dir.join(&p.image_path));
        }
        Ok(())
    }
}

/// What `add` checks before it stores anything: windows and descriptors that match the gallery.
/// Whether a panorama may be stored in a gallery of `config` whose descriptors have `dim` values
/// (any, when None): its windows follow the plan, one finite descriptor each. Every store checks it.
pub fn check_panorama(
    panorama: &IndexedPanorama<'_>,
    config: &GalleryConfig,
    dim: Option<usize>,
) -> anyhow::Result<()> {
    let dim = dim.or_else(|| panorama.descriptors.first().map(Vec::len)).unwrap_or(0);
    ensure!(
        panorama.windows.len() == panorama.descriptors.len(),
        "{} windows but {} descriptors",
        panorama.windows.len(),
        panorama.descriptors.len()
    );
    ensure!(!panorama.windows.is_empty(), "a panorama needs at least one window");
    let planned = config.windows.plan_covering(panorama.width, panorama.height, panorama.meta.coverage)?;
    ensure!(planned.as_slice() == panorama.windows, "windows do not follow the gallery's window plan");
    if let Some((lat, lon)) = panorama.meta.position {
        ensure!((-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon), "lat/lon out of range");
    }
    for d in panorama.descriptors {
        ensure!(d.len() == dim, "descriptor of {} values; the gallery's are {dim}", d.len());
        ensure!(d.iter().all(|v| v.is_finite()), "descriptor has non-finite values");
    }
    Ok(())
}

/// Runs blocking file work called from async code without holding an async worker: on a
/// multi-thread runtime the worker first hands its other tasks (the health check, other requests'
/// I/O) to another thread (`block_in_place`); with no runtime, or a current-thread one (tests), it
/// just runs. The borrowed upload bytes rule out `spawn_blocking` without a copy of them.
fn off_the_workers<T>(work: impl FnOnce() -> T) -> T {
    use tokio::runtime::{Handle, RuntimeFlavor};
    match Handle::try_current() {
        Ok(runtime) if runtime.runtime_flavor() == RuntimeFlavor::MultiThread => tokio::task::block_in_place(work),
        _ => work(),
    }
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::{Duration, Instant};

    use super::*;
    use crate::gallery::{Access, Dtype, PanoramaMeta, Upload};
    use crate::windows::{WindowConfig, WindowKind};

    /// A writable gallery of four band windows, enough for tests of the upload path.
    async fn small_gallery(dir: &Path) -> Gallery {
        let config = GalleryConfig {
            encoder: crate::encoder::EncoderId("mobilenetv2/mean/224x224/bilinear".into()),
            windows: WindowConfig::ring(WindowKind::Band, 4, 64, 64),
            dtype: Dtype::F32,
        };
        Gallery::open(dir, Access::Write, Some(&config)).await.unwrap()
    }

    /// Galleries whose image writes take a second, as on a slow disk; only the test that adds one
    /// is slowed.
    static SLOW_DISKS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

    pub(super) fn slow_disk(gallery: &Path) {
        if SLOW_DISKS.lock().unwrap().iter().any(|d| d == gallery) {
            std::thread::sleep(Duration::from_secs(1));
        }
    }

    /// While an upload's image is written (a second, here), the runtime's only async worker keeps
    /// serving other tasks: a ticker on it never waits long. Run on the worker itself, the write
    /// would stop the ticker for the whole second.
    #[tokio::test(flavor = "multi_thread", worker_threads = 1)]
    async fn an_image_write_holds_no_async_worker() {
        let dir = tempfile::tempdir().unwrap();
        let gallery = small_gallery(dir.path()).await;
        SLOW_DISKS.lock().unwrap().push(dir.path().to_path_buf());
        let stop = Arc::new(AtomicBool::new(false));
        let ticker = tokio::spawn({
            let stop = Arc::clone(&stop);
            async move {
                let (mut last, mut longest) = (Instant::now(), Duration::ZERO);
                while !stop.load(Ordering::SeqCst) {
                    tokio::time::sleep(Duration::from_millis(5)).await;
                    longest = longest.max(last.elapsed());
                    last = Instant::now();
                }
                longest
            }
        });
        tokio::time::sleep(Duration::from_millis(50)).await;
        // A task, as a request is: the test's own future runs on the test thread, not the worker.
        let write = tokio::spawn(async move {
            let bytes = vec![7u8; 1 << 20];
            let upload = Upload {
                meta: PanoramaMeta::default(),
                image_bytes: &bytes,
                image_extension: "jpg",
                image_sha256: crate::sha256::hex(bytes.as_slice()).unwrap(),
            };
            let started = Instant::now();
            gallery.enqueue(upload).await.unwrap();
            started.elapsed()
        });
        let took = write.await.unwrap();
        stop.store(true, Ordering::SeqCst);
        let longest = ticker.await.unwrap();
        assert!(took >= Duration::from_secs(1), "the slow write ran: {took:?}");
        assert!(longest < Duration::from_millis(500), "the ticker waited {longest:?} while the image was written");
    }

    /// Before an upload is acknowledged, the new shard directory (`images/xx/`) is synced into
    /// `images/`, not only the image into its shard: else a power loss can drop the shard's entry
    /// and the acknowledged image with it.
    #[tokio::test]
    async fn an_upload_syncs_its_new_shard_into_images() {
        let dir = tempfile::tempdir().unwrap();
        let gallery = small_gallery(dir.path()).await;
        let bytes = b"an image's bytes".to_vec();
        let sha256 = crate::sha256::hex(bytes.as_slice()).unwrap();
        let upload = Upload {
            meta: PanoramaMeta::default(),
            image_bytes: &bytes,
            image_extension: "jpg",
            image_sha256: sha256.clone(),
        };
        gallery.enqueue(upload).await.unwrap();
        let images = dir.path().join(IMAGES);
        let shard = images.join(&sha256[..2]);
        assert!(shard.join(format!("{sha256}.jpg")).is_file());
        let synced = crate::durable::tests::synced_under(dir.path());
        assert!(synced.contains(&shard), "the image's rename is synced in its shard: {synced:?}");
        assert!(synced.contains(&images), "the new shard is synced into images/: {synced:?}");
    }
}
