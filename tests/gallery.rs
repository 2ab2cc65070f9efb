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
