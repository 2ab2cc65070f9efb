//! The HNSW path finds the same top-10 panoramas as brute force, at the default search settings.
//!
//! On real queries this is measured by `panoloc eval` (docs/RESULTS.md: 99.5-100 % over 400 queries
//! against 200 panoramas). Here a 10^4-window gallery of clustered vectors, built and reopened
//! through the real gallery code, checks it in every CI run.

use panoloc::encoder::Descriptor;
use panoloc::eval::synthetic::{self, ClusteredVectors};
use panoloc::gallery::{Access, Dtype, Gallery};
use panoloc::search::{self, SearchParams};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ann_top_10_matches_exact_for_99_percent_of_queries() {
    let dir = tempfile::tempdir().unwrap();
    let config = synthetic::gallery_config(1280, Dtype::F32);
    let encoder = config.encoder.clone();
    let mut gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    gallery.set_seal_threshold(usize::MAX);
    let mut vectors = ClusteredVectors::new(11, 1280, 625 / 8);
    let queries = synthetic::fill_gallery(&gallery, &mut vectors, 625, 200).await.unwrap();
    gallery.seal().await.unwrap();
    drop(gallery);
    let gallery = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    let snapshot = gallery.snapshot();
    assert_eq!(snapshot.live_window_count(), 10_000);
    let params = SearchParams { top_n: 10, ..Default::default() };
    let mut same = 0;
    for q in &queries {
        let d = Descriptor { encoder: encoder.clone(), values: q.clone() };
        let (ann, timing) = search::search(&snapshot, &d, &params).unwrap();
        let (exact, _) = search::search(&snapshot, &d, &SearchParams { exact: true, ..params }).unwrap();
        assert!(timing.candidates < 625, "the graph narrowed the candidates ({})", timing.candidates);
        let ids = |hits: &[search::Hit]| hits.iter().map(|h| h.panorama.id).collect::<Vec<_>>();
        same += usize::from(ids(&ann) == ids(&exact));
    }
    let rate = same as f64 / queries.len() as f64;
    println!("ANN top-10 = exact top-10 for {same}/{} queries", queries.len());
    assert!(rate >= 0.99, "{rate}");
}
