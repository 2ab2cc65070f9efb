//! `panoloc bench prior --database-url postgres://...`: the GPS prior's lookup both ways over one
//! Postgres gallery, in one run. In memory, through the view's grid (`StoreView::panoramas_near`,
//! what search asks), and as a WHERE clause on the indexed coordinates (`PgStore::ids_near`, the
//! `panoramas_position` index). It checks that both give the same panoramas, and prints what the
//! in-memory view costs to load and to hold.
//!
//! The database must be empty. The panoramas lie uniformly over a square around central Paris,
//! one 8-d window each: the prior reads positions only, so descriptors are kept small.

use std::time::Instant;

use clap::Args;
use panoloc::encoder::EncoderId;
use panoloc::gallery::{Dtype, GalleryConfig, IndexedPanorama, PanoramaMeta, Store, StoreView};
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::rng::Rng;
use panoloc::windows::{WindowConfig, WindowKind};
use serde_json::json;

use super::bench_search::rss_bytes;
use super::bench_stores::percentile;

#[derive(Args)]
pub struct PriorBenchArgs {
    /// The (empty) PostgreSQL + pgvector database to fill.
    #[arg(long, env = "PANOLOC_DATABASE_URL")]
    database_url: String,
    /// Panoramas, spread uniformly over a square of --area-km a side.
    #[arg(long, default_value_t = 100_000)]
    panoramas: usize,
    /// Side of the square the panoramas lie in, in km.
    #[arg(long, default_value_t = 20.0)]
    area_km: f64,
    /// The prior's radius.
    #[arg(long, default_value_t = 100.0)]
    radius_m: f64,
    /// Priors timed, each way.
    #[arg(long, default_value_t = 1_000)]
    queries: usize,
}

const CENTRE: (f64, f64) = (48.8566, 2.3522);
const DIM: usize = 8;
const BATCH: usize = 2_000;
const METRES_PER_DEG: f64 = 111_195.0;

/// A uniform point of the square, as (lat, lon).
fn position(rng: &mut Rng, side_m: f64) -> (f64, f64) {
    let half = side_m / 2.0 / METRES_PER_DEG;
    let lat = CENTRE.0 + (rng.next_f64() * 2.0 - 1.0) * half;
    let lon = CENTRE.1 + (rng.next_f64() * 2.0 - 1.0) * half / CENTRE.0.to_radians().cos();
    (lat, lon)
}

async fn fill(store: &PgStore, args: &PriorBenchArgs, config: &GalleryConfig, rng: &mut Rng) -> anyhow::Result<f64> {
    let plan = config.windows.plan(1024, 512)?;
    let side_m = args.area_km * 1e3;
    let start = Instant::now();
    for first in (0..args.panoramas).step_by(BATCH) {
        let ids: Vec<usize> = (first..args.panoramas.min(first + BATCH)).collect();
        let descriptors: Vec<Vec<Vec<f32>>> = ids
            .iter()
            .map(|_| {
                let v: Vec<f32> = (0..DIM).map(|_| rng.gaussian() as f32).collect();
                let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
                vec![v.iter().map(|x| x / norm).collect()]
            })
            .collect();
        let positions: Vec<(f64, f64)> = ids.iter().map(|_| position(rng, side_m)).collect();
        // Distinct image bytes: the store deduplicates by sha256.
        let bytes: Vec<[u8; 8]> = ids.iter().map(|&p| (p as u64).to_le_bytes()).collect();
        let inputs = (0..ids.len())
            .map(|i| {
                Ok(IndexedPanorama {
                    meta: PanoramaMeta { position: Some(positions[i]), ..Default::default() },
                    width: 1024,
                    height: 512,
                    image_bytes: &bytes[i],
                    image_extension: "bin",
                    image_sha256: panoloc::sha256::hex(&bytes[i][..])?,
                    windows: &plan,
                    descriptors: &descriptors[i],
                    reserved_id: None,
                    local_features: None,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        for outcome in store.add_many(inputs).await? {
            outcome?;
        }
    }
    Ok(start.elapsed().as_secs_f64())
}

pub fn run(args: PriorBenchArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let config = GalleryConfig {
        encoder: EncoderId(format!("synthetic-d{DIM}")),
        windows: WindowConfig::ring(WindowKind::Band, 1, 224, 224),
        dtype: Dtype::F32,
    };
    let mut rng = Rng::new(7);
    rt.block_on(async {
        let store = PgStore::open(&args.database_url, Some(&config), &PgOptions::default()).await?;
        anyhow::ensure!(store.snapshot().panorama_count() == 0, "the database already holds a gallery; give an empty one");
        let fill_s = fill(&store, &args, &config, &mut rng).await?;
        drop(store);
        // What a node pays for the in-memory view: a fresh open loads every live panorama.
        let before = rss_bytes();
        let start = Instant::now();
        let store = PgStore::open(&args.database_url, None, &PgOptions::default()).await?;
        let load_s = start.elapsed().as_secs_f64();
        let view_mb = rss_bytes().saturating_sub(before) as f64 / 1e6;
        let view = store.snapshot();
        let side_m = args.area_km * 1e3;
        let centres: Vec<(f64, f64)> = (0..args.queries).map(|_| position(&mut rng, side_m)).collect();
        let (mut memory_us, mut sql_us, mut found, mut agree) = (Vec::new(), Vec::new(), 0usize, 0usize);
        for &centre in &centres {
            let start = Instant::now();
            let near: Vec<i64> = view.panoramas_near(centre, args.radius_m).iter().map(|p| p.id).collect();
            memory_us.push(start.elapsed().as_secs_f64() * 1e6);
            let start = Instant::now();
            let by_sql = store.ids_near(centre, args.radius_m).await?;
            sql_us.push(start.elapsed().as_secs_f64() * 1e6);
            found += near.len();
            agree += usize::from(near == by_sql);
        }
        let n = view.panorama_count();
        println!(
            "# {n} panoramas over {} km x {} km, priors of {} m at {} random centres ({:.1} panoramas inside on average)",
            args.area_km,
            args.area_km,
            args.radius_m,
            centres.len(),
            found as f64 / centres.len().max(1) as f64
        );
        println!("filled in {fill_s:.1} s; a fresh open loaded the view in {load_s:.2} s, RSS +{view_mb:.1} MB");
        let rows = [("view grid (memory)", &mut memory_us), ("SQL WHERE (index)", &mut sql_us)];
        for (name, us) in rows {
            let (p50, p99) = (percentile(us, 50.0), percentile(us, 99.0));
            println!("{name:>19}: p50 {p50:>9.1} µs  p99 {p99:>9.1} µs");
            println!("{}", json!({"lookup": name, "panoramas": n, "radius_m": args.radius_m, "p50_us": p50, "p99_us": p99}));
        }
        println!("same panoramas both ways: {agree} of {} priors", centres.len());
        println!(
            "{}",
            json!({"panoramas": n, "fill_s": fill_s, "view_load_s": load_s, "view_rss_mb": view_mb,
                "agree": agree, "queries": centres.len()})
        );
        anyhow::ensure!(agree == centres.len(), "the two lookups disagreed on {} priors", centres.len() - agree);
        anyhow::Ok(())
    })
}
