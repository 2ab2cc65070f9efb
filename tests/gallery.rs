//! The gallery end to end on real panoramas: index, reopen, search, delete, compact.

mod common;

use std::path::Path;
use std::sync::Arc;

use common::synthetic::SyntheticPanorama;
use common::{Lcg, cpu, default_encoder_config, default_gallery_config, geovisio, geovisio_panoramas};
use panoloc::encoder::{Descriptor, Encoder, preprocess};
use panoloc::gallery::{Access, Gallery, Snapshot, StoreView};
use panoloc::indexer::{self, IndexOptions};
use panoloc::localize;
use panoloc::search::{self, SearchParams};
use panoloc::weights;
use panoloc::windows::View;

fn encoder() -> Arc<Encoder> {
    Arc::new(
        Encoder::load(default_encoder_config(), weights::var_builder(default_encoder_config().model, &cpu()).unwrap())
            .unwrap(),
    )
}

async fn build(dir: &Path, encoder: &Arc<Encoder>, seal_threshold: usize) -> Gallery {
    let config = default_gallery_config(encoder.config());
    let mut gallery = Gallery::open(dir, Access::Write, Some(&config)).await.unwrap();
    gallery.set_seal_threshold(seal_threshold);
    let sources = indexer::discover(&geovisio_panoramas(), None).unwrap();
    let options = IndexOptions { progress: false, ..Default::default() };
    let report = indexer::index(&gallery, Arc::clone(encoder), sources, options, None).await.unwrap();
    assert_eq!(report.added, 5, "{report:?}");
    assert!(report.failed.is_empty());
    gallery
}

/// Everything a search can observe: each live panorama's record and every window's score.
fn observe(snapshot: &Snapshot, queries: &[Descriptor]) -> Vec<String> {
    let mut seen = Vec::new();
    for p in snapshot.panoramas() {
        let scores: Vec<Vec<f32>> =
            queries.iter().map(|q| snapshot.window_scores(&[p], &q.values).unwrap().remove(0)).collect();
        let mut p = (**p).clone();
        p.windows = panoloc::gallery::WindowSpan::Head { count: p.windows.count() };
        seen.push(format!("{p:?} {scores:?}"));
    }
    seen
}

fn photos(encoder: &Encoder) -> Vec<Descriptor> {
    let images: Vec<_> = ["e1.jpg", "e2.jpg", "e3.jpg", "b1.jpg"]
        .iter()
        .map(|f| preprocess::open_image(&geovisio(f), preprocess::DEFAULT_MAX_PIXELS).unwrap())
        .collect();
    encoder.encode_images(&images).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gallery_reopens_identical_and_deletes_and_compacts_cleanly() {
    let encoder = encoder();
    let dir = tempfile::tempdir().unwrap();
    let queries = photos(&encoder);
    // Sealing every two panoramas gives several segments, so compaction has work to do.
    let gallery = build(dir.path(), &encoder, 128).await;
    let stats = gallery.stats().await.unwrap();
    let per_panorama = default_gallery_config(encoder.config()).windows.plan(5760, 2880).unwrap().len();
    assert_eq!(per_panorama, 64, "four banks of 16");
    assert_eq!((stats.panoramas, stats.windows, stats.head_windows), (5, 5 * per_panorama, 0), "{stats:?}");
    assert_eq!(stats.segments, 3, "{stats:?}");
    let before = observe(&gallery.snapshot(), &queries);
    let hits_before: Vec<_> = queries
        .iter()
        .map(|q| {
            let (hits, _) = search::search(&gallery.snapshot(), q, &SearchParams::default()).unwrap();
            hits.iter().map(|h| (h.panorama.id, h.score, h.window.index)).collect::<Vec<_>>()
        })
        .collect();
    drop(gallery);

    let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    assert_eq!(observe(&reopened.snapshot(), &queries), before, "a reopened gallery is identical");
    assert!(reopened.verify().await.unwrap().is_empty());
    assert!(reopened.delete(1).await.is_err(), "a read-only gallery refuses writes");
    drop(reopened);

    let gallery = Gallery::open(dir.path(), Access::Write, None).await.unwrap();
    let victim = hits_before[0][0].0;
    let victim_image = gallery.image_path(gallery.snapshot().panorama(victim).unwrap());
    assert!(gallery.delete(victim).await.unwrap());
    assert!(!gallery.delete(victim).await.unwrap(), "deleting twice finds nothing");
    for q in &queries {
        let (hits, _) =
            search::search(&gallery.snapshot(), q, &SearchParams { exact: true, ..Default::default() }).unwrap();
        assert!(hits.iter().all(|h| h.panorama.id != victim), "a tombstoned panorama is never returned");
        assert_eq!(hits.len(), 4);
    }
    let stats = gallery.stats().await.unwrap();
    assert_eq!((stats.panoramas, stats.tombstones, stats.dead_rows), (4, 1, per_panorama), "{stats:?}");

    let report = gallery.compact().await.unwrap();
    assert_eq!((report.segments_before, report.segments_after, report.purged_panoramas), (3, 1, 1), "{report:?}");
    let stats = gallery.stats().await.unwrap();
    assert_eq!(
        (stats.panoramas, stats.tombstones, stats.dead_rows, stats.sealed_rows),
        (4, 0, 0, 4 * per_panorama),
        "{stats:?}"
    );
    assert!(gallery.verify().await.unwrap().is_empty(), "{:?}", gallery.verify().await);
    assert!(!victim_image.exists(), "compaction removed the deleted panorama's image");
    let survivors: Vec<String> =
        before.iter().filter(|s| !s.starts_with(&format!("PanoramaRecord {{ id: {victim},"))).cloned().collect();
    assert_eq!(observe(&gallery.snapshot(), &queries), survivors, "compaction keeps every other window exactly");
    drop(gallery);
    let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    assert_eq!(observe(&reopened.snapshot(), &queries), survivors);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rendered_views_localize_to_their_own_panorama_and_yaw() {
    let encoder = encoder();
    let dir = tempfile::tempdir().unwrap();
    let gallery = build(dir.path(), &encoder, 4096).await;
    let snapshot = gallery.snapshot();
    let stride = 360.0 / f64::from(snapshot.config().windows.count);
    let mut rng = Lcg(2024);
    let (mut total, mut own, mut yaw_ok) = (0, 0, 0);
    for p in snapshot.panoramas() {
        let pano = preprocess::open_image(&gallery.image_path(p), preprocess::DEFAULT_MAX_PIXELS).unwrap();
        for _ in 0..6 {
            // Level pinhole views at any yaw. Pitch, roll and photometric changes are the
            // evaluation protocol's business (`panoloc eval`).
            let yaw = rng.range(0.0, 360.0);
            let photo = View::level(yaw, 60.0, 300, 300).render(&pano);
            let answer = localize::localize(
                &encoder,
                &snapshot,
                &photo,
                &Default::default(),
                &SearchParams::default(),
                None,
                None,
                0.0,
            )
            .unwrap();
            let best = &answer.results[0];
            total += 1;
            assert!(best.window.heading_deg.is_some(), "geovisio panoramas carry a GPano heading");
            // The five panoramas stand 1-3 m apart along one street, so a neighbour may look the
            // same; it must still be close, and the view's own panorama must be among the top 2.
            let found = snapshot.panorama(best.panorama_id).unwrap();
            let metres = panoloc::geo::haversine_m(found.position.unwrap(), p.position.unwrap());
            assert!(
                metres < 5.0,
                "panorama {} view at yaw {yaw:.1} matched panorama {} {metres:.1} m away",
                p.id,
                found.id
            );
            let rank = answer.results.iter().position(|r| r.panorama_id == p.id);
            assert!(rank.is_some_and(|r| r < 2), "panorama {} at yaw {yaw:.1}: own panorama ranked {rank:?}", p.id);
            if best.panorama_id == p.id {
                own += 1;
                let yaw_error = ((best.yaw_deg - yaw + 540.0) % 360.0 - 180.0).abs();
                if yaw_error < stride / 2.0 {
                    yaw_ok += 1;
                } else {
                    println!("panorama {} yaw {yaw:.1}: estimated {:.1}", p.id, best.yaw_deg);
                }
            } else {
                println!("panorama {} yaw {yaw:.1}: neighbour {} first ({metres:.1} m)", p.id, found.id);
            }
        }
    }
    println!(
        "{own}/{total} views found their own panorama first; {yaw_ok} of those within half a stride ({:.2}°)",
        stride / 2.0
    );
    assert!(own * 10 >= total * 8, "{own}/{total} own-panorama hits");
    assert_eq!(yaw_ok, own, "every own-panorama hit has a yaw error under half a stride");

    // A GPS prior returns exactly the exact search's answers that lie inside its radius.
    let centre = snapshot.panorama(3).unwrap().position.unwrap();
    let prior = search::GpsPrior { lat: centre.0, lon: centre.1, radius_m: 2.5 };
    for q in photos(&encoder) {
        let all = SearchParams { top_n: 5, exact: true, ..Default::default() };
        let (everything, _) = search::search(&snapshot, &q, &all).unwrap();
        let inside: Vec<_> = everything
            .iter()
            .filter(|h| panoloc::geo::haversine_m(h.panorama.position.unwrap(), centre) <= 2.5)
            .map(|h| (h.panorama.id, h.score))
            .collect();
        let (near, _) = search::search(&snapshot, &q, &SearchParams { prior: Some(prior), ..all }).unwrap();
        let near: Vec<_> = near.iter().map(|h| (h.panorama.id, h.score)).collect();
        assert!(!near.is_empty() && near.len() < 5, "the radius keeps some panoramas out: {near:?}");
        assert_eq!(near, inside);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_image_deleted_and_ingested_again_survives_compaction() {
    let encoder = encoder();
    let dir = tempfile::tempdir().unwrap();
    let config = default_gallery_config(encoder.config());
    let mut gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    gallery.set_seal_threshold(16);
    let first = geovisio_panoramas()[..1].to_vec();
    let options = IndexOptions { progress: false, ..Default::default() };
    let sources = || indexer::discover(&first, None).unwrap();
    let report = indexer::index(&gallery, Arc::clone(&encoder), sources(), options, None).await.unwrap();
    assert_eq!(report.added, 1);
    let old = gallery.snapshot().panoramas().next().unwrap().clone();
    assert!(gallery.delete(old.id).await.unwrap());
    let again = indexer::index(&gallery, Arc::clone(&encoder), sources(), options, None).await.unwrap();
    assert_eq!((again.added, again.skipped_duplicates), (1, 0), "a tombstoned image can be ingested again");
    let new = gallery.snapshot().panoramas().next().unwrap().clone();
    assert_ne!(new.id, old.id);
    assert_eq!(new.image_path, old.image_path, "the same bytes, the same stored file");
    let report = gallery.compact().await.unwrap();
    assert_eq!(report.purged_panoramas, 1, "{report:?}");
    assert!(gallery.image_path(&new).exists(), "the live panorama keeps its image");
    assert!(gallery.verify().await.unwrap().is_empty());
}

/// A synthetic panorama for the batch tests: 16 band windows of 8-d unit vectors.
fn synthetic_panorama(seed: u64, image: u8, external_id: Option<&str>) -> SyntheticPanorama {
    let mut rng = Lcg(seed);
    let descriptors = (0..16)
        .map(|_| {
            let v: Vec<f32> = (0..8).map(|_| rng.range(-1.0, 1.0) as f32).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter().map(|x| x / norm).collect()
        })
        .collect();
    SyntheticPanorama::new(vec![image; 4], external_id, None, descriptors)
}

/// Records (without timestamps or row placement) and every window's score for a few queries.
fn observe_synthetic(snapshot: &Snapshot) -> Vec<String> {
    let queries: Vec<Vec<f32>> = (0..3).map(|i| synthetic_panorama(100 + i, 0, None).descriptors[0].clone()).collect();
    snapshot
        .panoramas()
        .map(|p| {
            let scores: Vec<Vec<f32>> =
                queries.iter().map(|q| snapshot.window_scores(&[p], q).unwrap().remove(0)).collect();
            format!("{} {:?} {} {} {} {scores:?}", p.id, p.external_id, p.image_sha256, p.image_path, p.windows.count())
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_add_stores_what_one_by_one_adds_store() {
    use panoloc::gallery::AddOutcome::{Added, Duplicate};
    let config = panoloc::eval::synthetic::gallery_config(8, panoloc::gallery::Dtype::F32);
    let plan = config.windows.plan(2048, 1024).unwrap();
    // Images 1-7; image 2 comes twice in the first batch and again in the second; two different
    // images share external id "x"; panorama 5 has a window too few and is refused.
    let ps = [
        synthetic_panorama(1, 1, Some("a")),
        synthetic_panorama(2, 2, Some("x")),
        synthetic_panorama(3, 2, Some("b")),
        synthetic_panorama(4, 3, Some("x")),
        synthetic_panorama(5, 4, None),
        synthetic_panorama(6, 5, None),
        synthetic_panorama(7, 2, None),
        synthetic_panorama(8, 6, Some("c")),
        synthetic_panorama(9, 7, None),
    ];
    let short = plan[..15].to_vec();
    let input = |i: usize| ps[i].indexed(if i == 4 { &short } else { &plan }, None);
    let describe = |r: &anyhow::Result<panoloc::gallery::AddOutcome>| match r {
        Ok(o) => format!("{o:?}"),
        Err(e) => format!("error: {e:#}"),
    };

    let one_dir = tempfile::tempdir().unwrap();
    let mut one = Gallery::open(one_dir.path(), Access::Write, Some(&config)).await.unwrap();
    one.set_seal_threshold(48);
    let mut one_outcomes = Vec::new();
    for i in 0..ps.len() {
        one_outcomes.push(describe(&one.add(input(i)).await));
    }

    let many_dir = tempfile::tempdir().unwrap();
    let mut many = Gallery::open(many_dir.path(), Access::Write, Some(&config)).await.unwrap();
    many.set_seal_threshold(48);
    let first = many.add_many((0..6).map(input).collect()).await.unwrap();
    let second = many.add_many((6..ps.len()).map(input).collect()).await.unwrap();
    let outcomes: Vec<String> = first.iter().chain(&second).map(describe).collect();
    assert_eq!(outcomes, one_outcomes, "a batch gives each panorama the outcome a lone add gives it");
    assert!(matches!(first[0], Ok(Added(1))) && matches!(first[1], Ok(Added(2))));
    assert!(matches!(first[2], Ok(Duplicate(2))), "a duplicate inside one batch: {:?}", first[2]);
    assert!(first[3].as_ref().unwrap_err().to_string().contains("external id"), "{:?}", first[3]);
    assert!(first[4].as_ref().unwrap_err().to_string().contains("15 windows but 16 descriptors"), "{:?}", first[4]);
    assert!(matches!(second[0], Ok(Duplicate(2))), "a duplicate of an earlier batch: {:?}", second[0]);
    assert_eq!(many.stats().await.unwrap().segments, 1, "the first batch reached the threshold and was sealed");

    let expected = observe_synthetic(&one.snapshot());
    assert_eq!(expected.len(), 5);
    assert_eq!(observe_synthetic(&many.snapshot()), expected);
    drop((one, many));
    for dir in [one_dir.path(), many_dir.path()] {
        let reopened = Gallery::open(dir, Access::Write, None).await.unwrap();
        assert_eq!(observe_synthetic(&reopened.snapshot()), expected, "{} after a reopen", dir.display());
        assert!(reopened.verify().await.unwrap().is_empty());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_partial_panorama_with_declared_coverage_is_indexed_and_localized() {
    let encoder = encoder();
    let dir = tempfile::tempdir().unwrap();
    // The left half of geovisio panorama 1, latitudes ±30°: 180° x 60°, 2880x960 (3:1).
    let full = preprocess::open_image(&geovisio("1.jpg"), preprocess::DEFAULT_MAX_PIXELS).unwrap();
    assert_eq!(full.dimensions(), (5760, 2880));
    let crop = image::imageops::crop_imm(&full, 0, 960, 2880, 960).to_image();
    crop.save(dir.path().join("half.jpg")).unwrap();
    let bare = dir.path().join("bare.csv");
    std::fs::write(&bare, "file\nhalf.jpg\n").unwrap();
    let declared = dir.path().join("declared.csv");
    std::fs::write(&declared, "file,heading_deg,h_coverage_deg,v_coverage_deg\nhalf.jpg,100,180,60\n").unwrap();

    // One bank of the default's 60° windows: the checks below follow their geometry.
    let mut config = default_gallery_config(encoder.config());
    config.windows.extra_banks.clear();
    let gallery = Gallery::open(&dir.path().join("g"), Access::Write, Some(&config)).await.unwrap();
    let options = IndexOptions { progress: false, ..Default::default() };
    let sources = indexer::discover(std::slice::from_ref(&bare), None).unwrap();
    let report = indexer::index(&gallery, Arc::clone(&encoder), sources, options, None).await.unwrap();
    assert_eq!(report.added, 0);
    let error = &report.failed[0].error;
    assert!(error.contains("2:1") && error.contains("h_coverage_deg"), "{error}");

    let sources = indexer::discover(&[declared], None).unwrap();
    let report = indexer::index(&gallery, Arc::clone(&encoder), sources, options, None).await.unwrap();
    assert_eq!((report.added, report.windows), (1, 6), "60° windows at 22.5° strides fit six times: {report:?}");
    drop(gallery);
    let gallery = Gallery::open(&dir.path().join("g"), Access::ReadOnly, None).await.unwrap();
    let snapshot = gallery.snapshot();
    let p = snapshot.panoramas().next().unwrap();
    assert_eq!(p.coverage, Some(panoloc::windows::Coverage { horizontal_deg: 180.0, vertical_deg: 60.0 }));
    assert!(gallery.verify().await.unwrap().is_empty());

    let stride = 360.0 / f64::from(config.windows.count);
    for yaw in [40.0, 75.0, 101.0, 138.0] {
        // A level 60° x 60° view of the full panorama at this yaw, inside the crop.
        let photo = View::level(yaw, 60.0, 300, 300).render(&full);
        let answer = localize::localize(
            &encoder,
            &snapshot,
            &photo,
            &Default::default(),
            &SearchParams::default(),
            None,
            None,
            0.0,
        )
        .unwrap();
        let best = &answer.results[0];
        let error = (best.yaw_deg - yaw).abs();
        assert!(error < stride / 2.0, "view at yaw {yaw}: estimated {:.1}", best.yaw_deg);
        let b = best.window.bbox;
        assert!(b.x + b.width <= 2880 && b.y + b.height <= 960, "{b:?} lies inside the crop");
        // The box is the window's 60° of yaw at 16 px per degree.
        let left = (best.window.yaw_deg - 30.0) * 16.0;
        assert!((f64::from(b.x) - left).abs() <= 1.0 && (960..=962).contains(&b.width), "{b:?}");
        // heading_deg is the bearing of the crop's centre column, yaw 90°.
        let heading = best.window.heading_deg.unwrap();
        assert!((heading - (100.0 + best.yaw_deg - 90.0)).abs() < 1e-9, "{heading}");
    }
}

/// Rewrites a catalog to the layout before migration 0006: one `windows` row per sealed window
/// (segment and row, no descriptor) and no `sealed_panoramas`, as a gallery sealed then would be.
async fn downgrade_to_one_row_per_window(catalog: &Path) {
    use sqlx::Connection;
    let url = format!("sqlite://{}", catalog.display());
    let mut conn = sqlx::SqliteConnection::connect(&url).await.unwrap();
    for sql in [
        "INSERT INTO windows (panorama_id, window_index, yaw_deg, fov_deg, segment_id, row) \
         SELECT s.panorama_id, json_extract(j.value, '$[0]'), json_extract(j.value, '$[1]'), \
         json_extract(j.value, '$[2]'), s.segment_id, s.first_row + j.key \
         FROM sealed_panoramas s, json_each(s.windows) j",
        "DROP TABLE sealed_panoramas",
        "DELETE FROM _sqlx_migrations WHERE version = 6",
    ] {
        sqlx::query(sql).execute(&mut conn).await.unwrap();
    }
    conn.close().await.unwrap();
}

async fn count(catalog: &Path, sql: &str) -> i64 {
    use sqlx::Connection;
    let mut conn = sqlx::SqliteConnection::connect(&format!("sqlite://{}", catalog.display())).await.unwrap();
    let n = sqlx::query_scalar(sql).fetch_one(&mut conn).await.unwrap();
    conn.close().await.unwrap();
    n
}

/// The catalog holds one row per sealed panorama, not per window; a gallery sealed with one row
/// per window (before migration 0006) is carried over and answers exactly as before.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gallery_sealed_with_one_catalog_row_per_window_migrates_and_answers_the_same() {
    let config = panoloc::eval::synthetic::gallery_config(8, panoloc::gallery::Dtype::F32);
    let plan = config.windows.plan(2048, 1024).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let catalog = dir.path().join("catalog.sqlite");
    let ps: Vec<SyntheticPanorama> = (0..7).map(|i| synthetic_panorama(40 + i, i as u8 + 1, None)).collect();
    let gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    // Two segments, a tombstone in the first, one panorama left in the head.
    gallery.add_many(ps[..3].iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap();
    gallery.seal().await.unwrap().unwrap();
    gallery.add_many(ps[3..6].iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap();
    gallery.seal().await.unwrap().unwrap();
    gallery.add(ps[6].indexed(&plan, None)).await.unwrap();
    assert!(gallery.delete(2).await.unwrap());
    let queries: Vec<Vec<f32>> = ps.iter().map(|p| p.descriptors[3].clone()).collect();
    let answers = |snapshot: &Snapshot| -> Vec<Vec<(i64, u32, String)>> {
        queries
            .iter()
            .map(|q| {
                let q = Descriptor { encoder: config.encoder.clone(), values: q.clone() };
                let (hits, _) =
                    search::search(snapshot, &q, &SearchParams { exact: true, ..Default::default() }).unwrap();
                hits.iter().map(|h| (h.panorama.id, h.window.index, format!("{:.6}", h.score))).collect()
            })
            .collect()
    };
    let before = (observe_synthetic(&gallery.snapshot()), answers(&gallery.snapshot()));
    drop(gallery);
    let window_rows = "SELECT count(*) FROM windows";
    assert_eq!(count(&catalog, window_rows).await, 16, "only the head's panorama has window rows");
    assert_eq!(count(&catalog, "SELECT count(*) FROM sealed_panoramas").await, 6, "one row per sealed panorama");

    downgrade_to_one_row_per_window(&catalog).await;
    assert_eq!(count(&catalog, window_rows).await, 7 * 16, "the old layout: a row per window");
    let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    assert_eq!(
        (observe_synthetic(&reopened.snapshot()), answers(&reopened.snapshot())),
        before,
        "read-only, unmigrated"
    );
    // The reader stays open while a writer migrates the catalog under it, and follows.
    let migrated = Gallery::open(dir.path(), Access::Write, None).await.unwrap();
    assert_eq!((observe_synthetic(&migrated.snapshot()), answers(&migrated.snapshot())), before, "migrated");
    assert!(reopened.refresh().await.unwrap(), "the migration is a commit the reader sees");
    assert_eq!(
        (observe_synthetic(&reopened.snapshot()), answers(&reopened.snapshot())),
        before,
        "a reader that followed the migration"
    );
    drop(reopened);
    assert!(migrated.verify().await.unwrap().is_empty());
    assert_eq!(count(&catalog, window_rows).await, 16, "the migration collapsed every sealed panorama");
    // The migrated rows are the ones a seal writes: compaction moves them, and a reopen reads them.
    let report = migrated.compact().await.unwrap();
    // Compaction seals the head first: three segments in.
    assert_eq!((report.segments_before, report.segments_after, report.purged_panoramas), (3, 1, 1), "{report:?}");
    let after: Vec<String> = before.0.iter().filter(|s| !s.starts_with("2 ")).cloned().collect();
    assert_eq!(observe_synthetic(&migrated.snapshot()), after);
    drop(migrated);
    let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    assert_eq!(observe_synthetic(&reopened.snapshot()), after);
    assert!(reopened.verify().await.unwrap().is_empty());
    assert_eq!(count(&catalog, window_rows).await, 0, "compaction sealed the head too");
    assert_eq!(count(&catalog, "SELECT count(*) FROM sealed_panoramas").await, 6);
}

/// Segments merge (as the policy picks them) while another task adds and deletes panoramas and a
/// third searches: every search sees each finished panorama whole, with its own scores, and at
/// the end nothing is lost, `verify` passes and a reopen reads the same gallery.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn merges_under_concurrent_reads_and_ingest_lose_nothing() {
    use panoloc::gallery::{AddOutcome, MergePolicy};
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, Ordering};
    let config = panoloc::eval::synthetic::gallery_config(8, panoloc::gallery::Dtype::F32);
    let plan = config.windows.plan(2048, 1024).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    gallery.set_seal_threshold(32);
    gallery.set_merge_policy(MergePolicy { merge_factor: 2, max_segment_rows: usize::MAX });
    let gallery = Arc::new(gallery);
    let ps: Arc<Vec<SyntheticPanorama>> =
        Arc::new((0..60).map(|i| synthetic_panorama(500 + i, i as u8, None)).collect());
    // (id, index into ps) of each panorama added and not deleted, in the order they finished.
    let live: Arc<Mutex<Vec<(i64, usize)>>> = Arc::default();
    let adding = Arc::new(AtomicBool::new(true));

    let ingest = {
        let (gallery, ps, live, adding) =
            (Arc::clone(&gallery), Arc::clone(&ps), Arc::clone(&live), Arc::clone(&adding));
        tokio::spawn(async move {
            for (i, p) in ps.iter().enumerate() {
                let AddOutcome::Added(id) = gallery.add(p.indexed(&plan, None)).await.unwrap() else { panic!() };
                if i % 7 == 3 {
                    assert!(gallery.delete(id).await.unwrap());
                } else {
                    live.lock().unwrap().push((id, i));
                }
                tokio::task::yield_now().await;
            }
            adding.store(false, Ordering::Release);
        })
    };
    let merges = {
        let (gallery, adding) = (Arc::clone(&gallery), Arc::clone(&adding));
        tokio::spawn(async move {
            let mut merges = 0;
            while adding.load(Ordering::Acquire) {
                merges += gallery.merge_until_settled().await.unwrap();
                tokio::task::yield_now().await;
            }
            merges
        })
    };
    let searches = {
        let (gallery, ps, live, adding) =
            (Arc::clone(&gallery), Arc::clone(&ps), Arc::clone(&live), Arc::clone(&adding));
        tokio::spawn(async move {
            let mut checked = 0;
            while adding.load(Ordering::Acquire) {
                let done = live.lock().unwrap().clone();
                let snapshot = gallery.snapshot();
                for &(id, i) in &done {
                    let p = snapshot.panorama(id).unwrap_or_else(|| panic!("panorama {id} vanished"));
                    let scores = snapshot.window_scores(&[p], &ps[i].descriptors[5]).unwrap().remove(0);
                    assert_eq!(scores.len(), 16);
                    assert!((scores[5] - 1.0).abs() < 1e-5, "panorama {id} has its own rows: {scores:?}");
                    checked += 1;
                }
                tokio::task::yield_now().await;
            }
            checked
        })
    };
    ingest.await.unwrap();
    let merges = merges.await.unwrap();
    let checked = searches.await.unwrap();
    assert!(merges > 0 && checked > 0, "{merges} merges, {checked} panoramas checked while adding");

    gallery.seal().await.unwrap();
    gallery.merge_until_settled().await.unwrap();
    let expected = live.lock().unwrap().clone();
    assert_eq!(expected.len(), 60 - 9);
    let snapshot = gallery.snapshot();
    assert_eq!(snapshot.panorama_count(), expected.len());
    for &(id, i) in &expected {
        let q = Descriptor { encoder: config.encoder.clone(), values: ps[i].descriptors[2].clone() };
        let (hits, _) = search::search(&snapshot, &q, &SearchParams::default()).unwrap();
        assert_eq!((hits[0].panorama.id, hits[0].window.index), (id, 2), "panorama {id} is found by its own window");
    }
    assert!(gallery.verify().await.unwrap().is_empty(), "{:?}", gallery.verify().await);
    let stats = gallery.stats().await.unwrap();
    assert!(stats.segments <= 6, "merging keeps few segments: {stats:?}");
    let seen = observe_synthetic(&snapshot);
    drop(snapshot);
    drop(Arc::into_inner(gallery).expect("every task is done"));
    let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    assert_eq!(observe_synthetic(&reopened.snapshot()), seen);
    assert!(reopened.verify().await.unwrap().is_empty());
}

/// A read-only gallery beside its writer picks up each commit with `refresh`: added panoramas, a
/// seal, a delete and a merge; with nothing new, a refresh changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reader_follows_the_writers_commits() {
    use panoloc::gallery::MergePolicy;
    let config = panoloc::eval::synthetic::gallery_config(8, panoloc::gallery::Dtype::F32);
    let plan = config.windows.plan(2048, 1024).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut writer = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    writer.set_seal_threshold(usize::MAX);
    writer.set_merge_policy(MergePolicy { merge_factor: 2, max_segment_rows: usize::MAX });
    let ps: Vec<SyntheticPanorama> = (0..6).map(|i| synthetic_panorama(900 + i, i as u8 + 1, None)).collect();
    writer.add_many(ps[..2].iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap();
    let reader = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
    assert_eq!(observe_synthetic(&reader.snapshot()), observe_synthetic(&writer.snapshot()));
    assert!(!reader.refresh().await.unwrap(), "nothing new yet");

    writer.seal().await.unwrap().unwrap();
    writer.add_many(ps[2..4].iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap();
    writer.seal().await.unwrap().unwrap();
    writer.add(ps[4].indexed(&plan, None)).await.unwrap();
    assert!(reader.refresh().await.unwrap());
    assert_eq!(observe_synthetic(&reader.snapshot()), observe_synthetic(&writer.snapshot()), "two seals and a head");
    assert_eq!(reader.snapshot().segment_count(), 2);
    assert!(!reader.refresh().await.unwrap());

    assert!(writer.delete(1).await.unwrap());
    let merged = writer.merge_once().await.unwrap().expect("two segments of one tier merge");
    assert_eq!(merged.dead_rows, 16, "the deleted panorama's rows are left out");
    assert!(reader.refresh().await.unwrap());
    let seen = observe_synthetic(&reader.snapshot());
    assert_eq!(seen, observe_synthetic(&writer.snapshot()), "after a delete and a merge");
    assert_eq!((seen.len(), reader.snapshot().segment_count()), (4, 1));
    assert!(reader.verify().await.unwrap().is_empty());
}
