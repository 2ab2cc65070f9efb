//! `panoloc bench stores --database-url postgres://...`: the embedded store and PostgreSQL +
//! pgvector on the same synthetic gallery and the same queries, in one run: bulk-load rate, query
//! latency p50/p99 of ANN search in each, and each one's top-10 agreement with exact search.
//!
//! The database must be empty (a fresh one from `scripts/postgres.sh start` is). The vectors come
//! from `eval::synthetic`, filled through each store's `Store::add_many` (binary COPY in Postgres).

use std::time::Instant;

use clap::Args;
use panoloc::encoder::Descriptor;
use panoloc::eval::synthetic::{self, ClusteredVectors, WINDOWS_PER_PANORAMA};
use panoloc::gallery::{Access, Dtype, Gallery, Store, StoreView};
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::search::{self, SearchParams};
use serde_json::json;

#[derive(Args)]
pub struct StoresBenchArgs {
    /// The (empty) PostgreSQL + pgvector database to fill.
    #[arg(long, env = "PANOLOC_DATABASE_URL")]
    database_url: String,
    /// Gallery size in windows.
    #[arg(long, default_value_t = 32_000)]
    windows: usize,
    /// Descriptor dimension of the synthetic vectors.
    #[arg(long, default_value_t = 256)]
    dim: usize,
    /// Queries timed.
    #[arg(long, default_value_t = 200)]
    queries: usize,
    /// HNSW search breadth (pgvector caps it at 1,000).
    #[arg(long, default_value_t = SearchParams::default().ef)]
    ef: usize,
    /// Panoramas per `add_many` batch.
    #[arg(long, default_value_t = synthetic::BATCH)]
    batch: usize,
}

/// The p-th percentile (0..=100) of `ms`, nearest rank.
pub(super) fn percentile(ms: &mut [f64], p: f64) -> f64 {
    ms.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * ms.len() as f64).ceil() as usize;
    ms.get(rank.saturating_sub(1)).copied().unwrap_or(f64::NAN)
}

/// Fills `store` with the seeded vectors (sealing every `seal_every` panoramas); the queries, the
/// seconds spent adding, and the seconds in all (adding, sealing, building the index).
async fn fill(
    store: &impl Store,
    args: &StoresBenchArgs,
    places: usize,
    seal_every: Option<usize>,
) -> anyhow::Result<(Vec<Vec<f32>>, f64, f64)> {
    let start = Instant::now();
    let filled = synthetic::fill_gallery_timed(
        store,
        &mut ClusteredVectors::new(args.windows as u64, args.dim, places),
        args.windows.div_ceil(WINDOWS_PER_PANORAMA),
        args.queries,
        args.batch,
        seal_every,
    )
    .await?;
    Ok((filled.queries, filled.add_s, start.elapsed().as_secs_f64()))
}

fn ids(hits: &[search::Hit]) -> Vec<i64> {
    hits.iter().map(|h| h.panorama.id).collect()
}

pub fn run(args: StoresBenchArgs) -> anyhow::Result<()> {
    // Postgres reads wait on this runtime from the benchmark's thread (see `pgstore::view`).
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let config = synthetic::gallery_config(args.dim, Dtype::F32);
    let panoramas = args.windows.div_ceil(WINDOWS_PER_PANORAMA);
    let places = (panoramas / 8).max(1);
    let dir = tempfile::tempdir()?;
    let (gallery, pg, queries, load) = rt.block_on(async {
        let gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await?;
        let pg = PgStore::open(&args.database_url, Some(&config), &PgOptions::default()).await?;
        anyhow::ensure!(pg.snapshot().panorama_count() == 0, "the database already holds a gallery; give an empty one");
        // The same seed: the same vectors and queries in both.
        let (embedded_queries, add_s, total_s) = fill(&gallery, &args, places, Some(usize::MAX)).await?;
        let mut load = vec![("embedded", add_s, total_s)];
        let (queries, add_s, total_s) = fill(&pg, &args, places, None).await?;
        load.push(("postgres", add_s, total_s));
        anyhow::ensure!(embedded_queries == queries, "both stores got the same queries");
        anyhow::Ok((gallery, pg, queries, load))
    })?;
    let index = pg.ann_index();
    let (embedded_view, pg_view) = (gallery.snapshot(), pg.snapshot());
    println!(
        "# {} windows of {}-d synthetic clustered unit vectors, {} queries, ef {}, Postgres index {index:?}",
        embedded_view.live_window_count(),
        args.dim,
        queries.len(),
        args.ef
    );
    println!(
        "{:>9} {:>11} {:>10} {:>10} {:>11} {:>10}",
        "store", "load win/s", "build s", "p50 ms", "p99 ms", "top10=exact"
    );
    let params = SearchParams { top_n: 10, ef: args.ef, ..Default::default() };
    let exact = SearchParams { exact: true, ..params };
    let views: [(&str, &dyn StoreView); 2] = [("embedded", &*embedded_view), ("postgres", &*pg_view)];
    for ((name, view), (_, add_s, build_s)) in views.into_iter().zip(load) {
        let (mut ms, mut agree) = (Vec::with_capacity(queries.len()), 0);
        for q in &queries {
            let d = Descriptor { encoder: config.encoder.clone(), values: q.clone() };
            let start = Instant::now();
            let (ann, _) = search::search(view, &d, &params)?;
            ms.push(start.elapsed().as_secs_f64() * 1e3);
            let (truth, _) = search::search(&*embedded_view, &d, &exact)?;
            agree += usize::from(ids(&ann) == ids(&truth));
        }
        let windows = view.live_window_count() as f64;
        let agreement = agree as f64 / queries.len().max(1) as f64;
        let (p50, p99) = (percentile(&mut ms, 50.0), percentile(&mut ms, 99.0));
        println!(
            "{name:>9} {:>11.0} {build_s:>10.1} {p50:>10.2} {p99:>11.2} {:>10.1}%",
            windows / add_s.max(1e-9),
            100.0 * agreement
        );
        println!(
            "{}",
            json!({"store": name, "windows": windows, "dim": args.dim, "ef": args.ef, "load_windows_per_s": windows / add_s.max(1e-9),
                "build_s": build_s, "p50_ms": p50, "p99_ms": p99, "top10_equals_exact": agreement})
        );
    }
    drop(rt);
    Ok(())
}
