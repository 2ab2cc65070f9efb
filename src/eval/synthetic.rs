//! Clustered synthetic descriptors for search tests and benchmarks at sizes real data cannot reach.
//!
//! Places lie along "streets": random walks whose consecutive places are similar, so similarity
//! falls off gradually with distance along a street, as it does for real panoramas. Each panorama
//! sits near a random place, and each of its windows near the panorama. A query is one window with
//! fresh noise.

use super::queries::Rng;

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
