//! `panoloc gallery migrate`: a gallery copied from a directory into PostgreSQL + pgvector (a fresh
//! database on the server `scripts/postgres.sh` runs) and back holds the same panoramas under the
//! same ids with the same descriptors, settings and calibration, and answers the same; a
//! destination that is not empty, or holds other settings, is refused and left as it was; and a
//! migration that fails half-way writes nothing. `eval --database-url` ranks as `eval --gallery` does.

mod common;

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::Arc;

use common::Lcg;
use common::server::{base_gallery_copy, panoloc, rendered_view};
use common::synthetic::SyntheticPanorama as Synthetic;
use panoloc::encoder::Descriptor;
use panoloc::eval::synthetic::{self, ClusteredVectors, WINDOWS_PER_PANORAMA};
use panoloc::gallery::{Access, AddOutcome, Dtype, Gallery, GalleryConfig, PanoramaRecord, Store, StoreView};
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::search::{self, SearchParams};
use serde_json::Value;
use sqlx::Connection;

const DIM: usize = 64;
const PANORAMAS: u32 = 30;
/// The panorama deleted from the source before it is copied: a tombstone, which stays behind.
const DELETED: usize = 4;
const CALIBRATION: &str = r#"{"kind":"test","points":[[0.5,0.9]]}"#;

fn runtime() -> tokio::runtime::Runtime {
    // Postgres views wait on the runtime's workers from the test thread (see `pgstore::view`).
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

fn migrate(from: impl AsRef<OsStr>, to: impl AsRef<OsStr>, extra: &[&str]) -> Output {
    panoloc()
        .args(["gallery", "migrate", "--from"])
        .arg(from)
        .arg("--to")
        .arg(to)
        .args(extra)
        .env_remove("PANOLOC_DATABASE_URL")
        .env_remove("PANOLOC_GALLERY")
        .output()
        .unwrap()
}

/// The JSON report of a migration that succeeded.
fn succeeded(out: &Output) -> Value {
    assert!(out.status.success(), "migrate failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: not a JSON report: {}", String::from_utf8_lossy(&out.stdout)))
}

/// A migration refused (or failed) with a message saying `why`, and no report.
fn refused(out: &Output, why: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "migrate should have failed ({why}); stdout {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(stderr.contains(why), "the message should say {why:?}: {stderr}");
    assert!(out.stdout.is_empty(), "no report on failure: {}", String::from_utf8_lossy(&out.stdout));
}

fn synthetic_panorama(vectors: &mut ClusteredVectors, image: u32) -> Synthetic {
    let mut rng = Lcg(u64::from(image));
    let position = Some((rng.range(45.0, 46.0), rng.range(6.0, 7.0)));
    let external_id = format!("p{image}");
    Synthetic::new(image.to_le_bytes().repeat(8), Some(&external_id), position, vectors.panorama(WINDOWS_PER_PANORAMA))
}

/// A source gallery of 30 synthetic panoramas, some sealed into segments and some in the head, one
/// deleted, with a calibration and a window encoding; queries near some of its windows.
async fn source_gallery(dir: &Path, config: &GalleryConfig) -> Vec<Vec<f32>> {
    let mut gallery = Gallery::open(dir, Access::Write, Some(config)).await.unwrap();
    gallery.set_seal_threshold(200);
    let mut vectors = ClusteredVectors::new(3, DIM, 10);
    let plan = config.windows.plan(2048, 1024).unwrap();
    let ps: Vec<Synthetic> = (0..PANORAMAS).map(|i| synthetic_panorama(&mut vectors, i)).collect();
    let mut ids = Vec::new();
    for chunk in ps.chunks(7) {
        for outcome in gallery.add_many(chunk.iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap() {
            ids.push(outcome.unwrap().panorama_id());
        }
    }
    assert!(gallery.delete(ids[DELETED]).await.unwrap());
    gallery.set_stored_calibration(CALIBRATION).await.unwrap();
    gallery.set_window_encoding("per-window").await.unwrap();
    let stats = gallery.stats().await.unwrap();
    assert!(stats.segments > 0 && stats.head_windows > 0, "sealed and unsealed windows both: {stats:?}");
    let queries = (0..12).map(|i| vectors.noisy(&ps[2 * i].descriptors[i % WINDOWS_PER_PANORAMA])).collect();
    gallery.close().await;
    queries
}

/// A panorama as a migration must keep it: id, metadata, image and every window's descriptor.
#[derive(Debug, PartialEq)]
struct Kept {
    id: i64,
    external_id: Option<String>,
    position: Option<(f64, f64)>,
    size: (u32, u32),
    sha256: String,
    windows: u32,
    descriptors: Vec<Vec<f32>>,
}

fn contents(view: &dyn StoreView) -> Vec<Kept> {
    let panoramas: Vec<&Arc<PanoramaRecord>> = view.panoramas().collect();
    let descriptors = view.window_descriptors(&panoramas).unwrap();
    panoramas
        .iter()
        .zip(descriptors)
        .map(|(p, descriptors)| Kept {
            id: p.id,
            external_id: p.external_id.clone(),
            position: p.position,
            size: (p.width, p.height),
            sha256: p.image_sha256.clone(),
            windows: p.windows.count(),
            descriptors,
        })
        .collect()
}

/// Each query's top 5 by ANN and by exact search: (panorama, best window, score).
fn answers(view: &dyn StoreView, config: &GalleryConfig, queries: &[Vec<f32>]) -> Vec<Vec<(i64, u32, f32)>> {
    let params = SearchParams { top_n: 5, ..Default::default() };
    let exact = SearchParams { exact: true, ..params };
    let mut all = Vec::new();
    for query in queries {
        let query = Descriptor { encoder: config.encoder.clone(), values: query.clone() };
        for params in [&params, &exact] {
            let (hits, _) = search::search(view, &query, params).unwrap();
            all.push(hits.iter().map(|h| (h.panorama.id, h.window.index, h.score)).collect());
        }
    }
    all
}

/// The same panoramas and windows in the same order, scores equal to float rounding (each store
/// sums its dot products in its own order).
fn assert_same_answers(got: &[Vec<(i64, u32, f32)>], want: &[Vec<(i64, u32, f32)>]) {
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        let places = |a: &[(i64, u32, f32)]| a.iter().map(|&(id, window, _)| (id, window)).collect::<Vec<_>>();
        assert_eq!(places(g), places(w), "answers {g:?} against {w:?}");
        assert!(g.iter().zip(w).all(|(a, b)| (a.2 - b.2).abs() < 1e-5), "scores {g:?} against {w:?}");
    }
}

fn entries(dir: &Path) -> Vec<PathBuf> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    names
}

#[test]
fn a_gallery_moves_to_postgres_and_back_unchanged_and_a_full_destination_is_refused() {
    let rt = runtime();
    let Some(url) = rt.block_on(common::postgres::fresh_database("migrate_round_trip")) else { return };
    let config = synthetic::gallery_config(DIM, Dtype::F32);
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    let queries = rt.block_on(source_gallery(&src, &config));
    let source = rt.block_on(Gallery::open(&src, Access::ReadOnly, None)).unwrap();
    let original = contents(&*source.snapshot());
    assert_eq!(original.len(), PANORAMAS as usize - 1);
    let want = answers(&*source.snapshot(), &config, &queries);
    let max_id = original.iter().map(|p| p.id).max().unwrap();

    // Into Postgres, four panoramas a batch: the same panoramas under the same ids, bit for bit.
    let report = succeeded(&migrate(&src, &url, &["--batch", "4"]));
    let windows = (PANORAMAS as usize - 1) * WINDOWS_PER_PANORAMA;
    assert_eq!(
        (report["panoramas"].as_u64(), report["windows"].as_u64()),
        (Some(29), Some(windows as u64)),
        "{report}"
    );
    assert_eq!(report["image_bytes"].as_u64(), Some(29 * 32), "{report}");
    assert_eq!((report["calibration"].as_bool(), report["window_encoding"].as_str()), (Some(true), Some("per-window")));
    assert_eq!(report["local_features"].as_u64(), Some(0));
    assert!(report["seconds"].as_f64().unwrap() > 0.0, "{report}");
    let pg = rt.block_on(PgStore::open(&url, None, &PgOptions::default())).unwrap();
    assert_eq!(pg.config(), config);
    assert_eq!(contents(&*pg.snapshot()), original);
    assert_eq!(rt.block_on(pg.stored_calibration()).unwrap().as_deref(), Some(CALIBRATION));
    assert_eq!(rt.block_on(pg.window_encoding()).unwrap().as_deref(), Some("per-window"));
    assert_eq!(rt.block_on(pg.verify()).unwrap(), Vec::<String>::new());
    let stats = rt.block_on(pg.stats()).unwrap();
    assert_eq!((stats.panoramas, stats.tombstones, stats.windows), (29, 0, windows), "the tombstone stays behind");
    assert_same_answers(&answers(&*pg.snapshot(), &config, &queries), &want);

    // And back into a new directory: it verifies, and holds and answers the same.
    let back = tmp.path().join("back");
    let report = succeeded(&migrate(&url, &back, &["--batch", "5"]));
    assert_eq!((report["panoramas"].as_u64(), report["windows"].as_u64()), (Some(29), Some(windows as u64)));
    let verify = panoloc().args(["gallery", "verify", "--gallery"]).arg(&back).output().unwrap();
    let verified = String::from_utf8_lossy(&verify.stdout);
    assert!(verify.status.success() && verified.contains("ok: 29 panoramas verified"), "{verified}");
    assert_eq!(entries(tmp.path()), vec![back.clone(), src.clone()], "no staging directory is left beside it");
    let copy = rt.block_on(Gallery::open(&back, Access::ReadOnly, None)).unwrap();
    assert_eq!(copy.config(), config);
    assert_eq!(contents(&*copy.snapshot()), original);
    assert_eq!(rt.block_on(copy.stored_calibration()).unwrap().as_deref(), Some(CALIBRATION));
    assert_eq!(rt.block_on(copy.window_encoding()).unwrap().as_deref(), Some("per-window"));
    assert_eq!(rt.block_on(copy.stats()).unwrap().head_windows, 0, "the copy is sealed");
    assert_same_answers(&answers(&*copy.snapshot(), &config, &queries), &want);
    rt.block_on(copy.close());

    // A destination that is not empty is refused, and left as it was.
    refused(&migrate(&src, &url, &[]), "is not empty");
    rt.block_on(pg.refresh()).unwrap();
    assert_eq!(contents(&*pg.snapshot()), original);
    refused(&migrate(&url, &back, &[]), "holds a gallery already");
    let copy = rt.block_on(Gallery::open(&back, Access::ReadOnly, None)).unwrap();
    assert_eq!(contents(&*copy.snapshot()), original);
    rt.block_on(copy.close());
    let other = tmp.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "mine").unwrap();
    refused(&migrate(&url, &other, &[]), "is not empty");
    assert_eq!(entries(&other), vec![other.join("notes.txt")]);
    // An empty directory takes the copy.
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    assert_eq!(succeeded(&migrate(&url, &empty, &[]))["panoramas"].as_u64(), Some(29));

    // A database whose gallery was built otherwise is refused, even empty.
    let Some(url2) = rt.block_on(common::postgres::fresh_database("migrate_other_settings")) else { return };
    let other_config = synthetic::gallery_config(DIM + 1, Dtype::F32);
    drop(rt.block_on(PgStore::open(&url2, Some(&other_config), &PgOptions::default())).unwrap());
    refused(&migrate(&src, &url2, &[]), "was built with encoder synthetic-d65");
    let pg2 = rt.block_on(PgStore::open(&url2, None, &PgOptions::default())).unwrap();
    assert_eq!((pg2.config(), pg2.snapshot().panorama_count()), (other_config, 0));
    refused(&migrate(&src, tmp.path().join("x"), &[]), "between a gallery directory and a postgres");

    // Ingest after a migration takes fresh ids, past the copied ones.
    let mut vectors = ClusteredVectors::new(99, DIM, 4);
    let plan = config.windows.plan(2048, 1024).unwrap();
    let fresh = synthetic_panorama(&mut vectors, 1000);
    assert_eq!(rt.block_on(pg.add(fresh.indexed(&plan, None))).unwrap(), AddOutcome::Added(max_id + 1));
}

#[test]
fn a_migration_that_fails_half_way_writes_nothing() {
    let rt = runtime();
    let Some(url) = rt.block_on(common::postgres::fresh_database("migrate_fails_half_way")) else { return };
    let config = synthetic::gallery_config(DIM, Dtype::F32);
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    rt.block_on(source_gallery(&src, &config));
    let source = rt.block_on(Gallery::open(&src, Access::ReadOnly, None)).unwrap();
    let last = Arc::clone(source.snapshot().panoramas().last().unwrap());
    let image = source.image_path(&last);
    let bytes = std::fs::read(&image).unwrap();

    // The last panorama's image is damaged: the batches before it went into the transaction, which
    // rolls back, settings and all.
    std::fs::write(&image, b"damaged").unwrap();
    refused(&migrate(&src, &url, &["--batch", "4"]), &format!("panorama {}: its stored image does not match", last.id));
    let err = rt.block_on(PgStore::open(&url, None, &PgOptions::default())).err().expect("no gallery in the database");
    assert!(format!("{err:#}").contains("holds no gallery yet"), "{err:#}");
    std::fs::write(&image, &bytes).unwrap();
    assert_eq!(succeeded(&migrate(&src, &url, &["--batch", "4"]))["panoramas"].as_u64(), Some(29), "a retry succeeds");

    // Damaged in the database: the directory built beside the destination is removed.
    rt.block_on(async {
        let mut db = sqlx::PgConnection::connect(&url).await.unwrap();
        sqlx::query("UPDATE images SET bytes = 'damaged' WHERE sha256 = $1")
            .bind(&last.image_sha256)
            .execute(&mut db)
            .await
            .unwrap();
        db.close().await.unwrap();
    });
    let back = tmp.path().join("back");
    refused(&migrate(&url, &back, &["--batch", "4"]), "does not match its sha256");
    assert_eq!(entries(tmp.path()), vec![src], "neither the destination nor its staging directory is left");
}

/// The real encoder: the geovisio gallery, moved to Postgres and back, localizes a photo the same.
#[test]
fn localize_answers_the_same_from_the_copies() {
    let rt = runtime();
    let Some(url) = rt.block_on(common::postgres::fresh_database("migrate_localize")) else { return };
    let (tmp, gallery) = base_gallery_copy();
    let report = succeeded(&migrate(&gallery, &url, &[]));
    assert_eq!(report["panoramas"].as_u64(), Some(4), "{report}");
    assert_eq!(report["local_features"].as_u64(), Some(4), "the default encoder stores local features, copied too");
    let back = tmp.path().join("back");
    let report = succeeded(&migrate(&url, &back, &[]));
    assert_eq!((report["panoramas"].as_u64(), report["local_features"].as_u64()), (Some(4), Some(4)), "{report}");
    let verify = panoloc().args(["gallery", "verify", "--gallery"]).arg(&back).output().unwrap();
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stdout));

    let photo = tmp.path().join("photo.jpg");
    std::fs::write(&photo, rendered_view(&common::geovisio("2.jpg"), 100.0)).unwrap();
    // Re-ranked (the default) in each: the local features moved with the panoramas.
    let localize = |store: &[&OsStr]| {
        let out = panoloc()
            .args(["localize", "--json", "--top-n", "3"])
            .args(store)
            .arg(&photo)
            .env_remove("PANOLOC_DATABASE_URL")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let answers: Value = serde_json::from_slice(&out.stdout).unwrap();
        let inliers: Vec<Option<u64>> =
            answers[0]["results"].as_array().unwrap().iter().map(|r| r["inliers"].as_u64()).collect();
        assert!(inliers.iter().all(Option::is_some), "not re-ranked: {inliers:?}");
        common::server::ranked_results(&answers[0])
    };
    let want = localize(&[OsStr::new("--gallery"), gallery.as_os_str()]);
    assert_eq!(want.len(), 3, "{want:?}");
    let copies = [[OsStr::new("--database-url"), OsStr::new(&url)], [OsStr::new("--gallery"), back.as_os_str()]];
    for got in copies.map(|store| localize(&store)) {
        let places = |a: &[(i64, u64, f64)]| a.iter().map(|&(id, w, _)| (id, w)).collect::<Vec<_>>();
        assert_eq!(places(&got), places(&want), "{got:?} against {want:?}");
        assert!(got.iter().zip(&want).all(|(a, b)| (a.2 - b.2).abs() < 1e-5), "{got:?} against {want:?}");
    }

    // `eval --database-url` ranks as `eval --gallery` does, answer for answer (the query placed at
    // panorama 1, a few metres from 2, whose view it is).
    let queries = tmp.path().join("queries.csv");
    std::fs::write(&queries, format!("file,lat,lon\n{},49.00688961988304,1.9191854417991367\n", photo.display()))
        .unwrap();
    let eval = |store: [&OsStr; 2], predictions: &Path| {
        let out = panoloc()
            .args(["eval", "--json", "--rerank", "0", "--queries"])
            .arg(&queries)
            .args(store)
            .arg("--predictions")
            .arg(predictions)
            .env_remove("PANOLOC_DATABASE_URL")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
        // Every answer but its score, which each store sums in its own order.
        let rows: Vec<Vec<String>> = std::fs::read_to_string(predictions)
            .unwrap()
            .lines()
            .map(|line| line.split(',').enumerate().filter(|(i, _)| *i != 4).map(|(_, f)| f.to_owned()).collect())
            .collect();
        (summary, rows)
    };
    let (dir_summary, dir_rows) = eval([OsStr::new("--gallery"), gallery.as_os_str()], &tmp.path().join("dir.csv"));
    let (pg_summary, pg_rows) = eval([OsStr::new("--database-url"), OsStr::new(&url)], &tmp.path().join("pg.csv"));
    assert_eq!(dir_rows.len(), 1 + 4, "a header and all four panoramas: {dir_rows:?}");
    assert_eq!(pg_rows, dir_rows);
    assert_eq!(pg_summary["recall"], dir_summary["recall"]);
    assert_eq!(pg_summary["gallery"].as_str(), Some(panoloc::pgstore::redacted(&url).as_str()));
    assert_eq!(pg_summary["panoramas"].as_u64(), Some(4));
}
