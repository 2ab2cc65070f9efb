//! Clustered synthetic descriptors for search tests and benchmarks at sizes real data cannot reach.
//!
//! Places lie along "streets": random walks whose consecutive places are similar, so similarity
//! falls off gradually with distance along a street, as it does for real panoramas. Each panorama
//! sits near a random place, and each of its windows near the panorama. A query is one window with
//! fresh noise.

use crate::encoder::EncoderId;
use crate::gallery::{Dtype, Gallery, GalleryConfig, IndexedPanorama, PanoramaMeta, Store};
use crate::rng::Rng;
use crate::windows::{WindowConfig, WindowKind};

pub struct ClusteredVectors {
    rng: Rng,
    dim: usize,
    places: Vec<Vec<f32>>,
    /// Per-component noise (standard deviation) around the place and around the panorama.
    pub sigma: f64,
}

impl ClusteredVectors {
    pub fn new(seed: u64, dim: usize, places: usize) -> Self {
        const PLACES_PER_STREET: usize = 50;
        let mut rng = Rng::new(seed);
        let random_unit = |rng: &mut Rng| unit((0..dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect::<Vec<_>>());
        let mut out: Vec<Vec<f32>> = Vec::with_capacity(places.max(1));
        for i in 0..places.max(1) {
            if i % PLACES_PER_STREET == 0 {
                out.push(random_unit(&mut rng));
            } else {
                // A step of ~0.3 of the unit length: neighbours at cosine ~0.95, ten steps apart ~0.5.
                let step = random_unit(&mut rng);
                let last = out.last().expect("a street has started");
                out.push(unit(last.iter().zip(&step).map(|(a, b)| a + 0.3 * b).collect()));
            }
        }
        Self { rng, dim, places: out, sigma: 0.02 }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The windows of one new panorama near a random place.
    pub fn panorama(&mut self, windows: usize) -> Vec<Vec<f32>> {
        let place = (self.rng.next_u64() % self.places.len() as u64) as usize;
        let centre = self.noisy(&self.places[place].clone());
        (0..windows).map(|_| self.noisy(&centre)).collect()
    }

    /// `base` with fresh noise, renormalised.
    pub fn noisy(&mut self, base: &[f32]) -> Vec<f32> {
        // Uniform noise with standard deviation `sigma`: cheap and deterministic.
        let half_width = self.sigma * 3f64.sqrt();
        unit(base.iter().map(|b| b + self.rng.uniform(-half_width, half_width) as f32).collect())
    }
}

fn unit(mut v: Vec<f32>) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= norm);
    v
}

/// Windows per synthetic panorama, and the size their (band) plan is made for.
pub const WINDOWS_PER_PANORAMA: usize = 16;
const PANORAMA_SIZE: (u32, u32) = (2048, 1024);

/// A gallery configuration for synthetic `dim`-d descriptors (its encoder id names no network).
pub fn gallery_config(dim: usize, dtype: Dtype) -> GalleryConfig {
    GalleryConfig {
        encoder: EncoderId(format!("synthetic-d{dim}")),
        windows: WindowConfig::ring(WindowKind::Band, WINDOWS_PER_PANORAMA as u32, 224, 224),
        dtype,
    }
}

/// Panoramas per [`Gallery::add_many`] batch by default: 4,096 windows, so segments of any
/// multiple of 4,096 windows come out exact.
pub const BATCH: usize = 256;

/// What [`fill_gallery_timed`] did.
pub struct Filled {
    /// Query vectors spread over the panoramas.
    pub queries: Vec<Vec<f32>>,
    /// Seconds spent in `add_many` (catalog transactions and snapshot swaps).
    pub add_s: f64,
    /// Seconds spent sealing.
    pub seal_s: f64,
}

/// Adds `panoramas` synthetic panoramas through [`Gallery::add_many`] (as the indexer would, minus
/// the encoder) and returns `queries` query vectors spread over them.
pub async fn fill_gallery(
    gallery: &Gallery,
    vectors: &mut ClusteredVectors,
    panoramas: usize,
    queries: usize,
) -> anyhow::Result<Vec<Vec<f32>>> {
    Ok(fill_gallery_timed(gallery, vectors, panoramas, queries, BATCH, None).await?.queries)
}

/// [`fill_gallery`] in batches of `batch` panoramas, also sealing whenever the head holds
/// `seal_every` windows or more (and at the end), and timing adds and seals apart.
pub async fn fill_gallery_timed(
    gallery: &impl Store,
    vectors: &mut ClusteredVectors,
    panoramas: usize,
    queries: usize,
    batch: usize,
    seal_every: Option<usize>,
) -> anyhow::Result<Filled> {
    let batch = batch.max(1);
    let plan = gallery.config().windows.plan(PANORAMA_SIZE.0, PANORAMA_SIZE.1)?;
    let mut filled = Filled { queries: Vec::with_capacity(queries), add_s: 0.0, seal_s: 0.0 };
    let every = (panoramas / queries.max(1)).max(1);
    let mut head = 0;
    for first in (0..panoramas).step_by(batch) {
        let ids: Vec<usize> = (first..panoramas.min(first + batch)).collect();
        let mut descriptors = Vec::with_capacity(ids.len());
        for &p in &ids {
            let windows = vectors.panorama(WINDOWS_PER_PANORAMA);
            if filled.queries.len() < queries && p % every == 0 {
                filled.queries.push(vectors.noisy(&windows[p % WINDOWS_PER_PANORAMA]));
            }
            descriptors.push(windows);
        }
        // Each panorama needs distinct image bytes: the gallery deduplicates by sha256.
        let bytes: Vec<[u8; 8]> = ids.iter().map(|&p| (p as u64).to_le_bytes()).collect();
        let inputs = ids
            .iter()
            .zip(&bytes)
            .zip(&descriptors)
            .map(|((_, bytes), descriptors)| {
                Ok(IndexedPanorama {
                    meta: PanoramaMeta::default(),
                    width: PANORAMA_SIZE.0,
                    height: PANORAMA_SIZE.1,
                    image_bytes: bytes,
                    image_extension: "bin",
                    image_sha256: crate::sha256::hex(&bytes[..])?,
                    windows: &plan,
                    descriptors,
                    reserved_id: None,
                    local_features: None,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let start = std::time::Instant::now();
        for outcome in gallery.add_many(inputs).await? {
            outcome?;
        }
        filled.add_s += start.elapsed().as_secs_f64();
        head += ids.len() * WINDOWS_PER_PANORAMA;
        let last = first + batch >= panoramas;
        if let Some(threshold) = seal_every
            && (head >= threshold || last)
        {
            let start = std::time::Instant::now();
            gallery.seal().await?;
            filled.seal_s += start.elapsed().as_secs_f64();
            head = 0;
        }
    }
    Ok(filled)
}
