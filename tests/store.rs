//! The store contract, one test body run against both stores: the embedded gallery (a directory)
//! and PostgreSQL + pgvector (a fresh database on the server `scripts/postgres.sh` runs).

mod common;

use std::time::Duration;

use common::Lcg;
use common::synthetic::SyntheticPanorama as Synthetic;
use panoloc::eval::synthetic::{self, ClusteredVectors, WINDOWS_PER_PANORAMA};
use panoloc::gallery::{
    Access, AddOutcome, Dtype, EnqueueError, Gallery, GalleryConfig, IndexedPanorama, JobCancelled, JobState,
    LocalFeatureView, LocalLayout, Store, StoreView,
};
use panoloc::pgstore::{AnnIndex, PgOptions, PgStore};
use panoloc::search::{self, SearchParams};

fn synthetic(vectors: &mut ClusteredVectors, image: u32, external_id: Option<&str>) -> Synthetic {
    let mut rng = Lcg(u64::from(image));
    let position = Some((rng.range(45.0, 46.0), rng.range(6.0, 7.0)));
    Synthetic::new(image.to_le_bytes().repeat(8), external_id, position, vectors.panorama(WINDOWS_PER_PANORAMA))
}

fn describe(r: &anyhow::Result<AddOutcome>) -> String {
    match r {
        Ok(o) => format!("{o:?}"),
        Err(e) => format!("error: {e:#}"),
    }
}

/// The panorama ids of a search's answers.
fn answer(view: &dyn StoreView, query: &[f32], params: &SearchParams, encoder: &GalleryConfig) -> Vec<i64> {
    let query = panoloc::encoder::Descriptor { encoder: encoder.encoder.clone(), values: query.to_vec() };
    let (hits, _) = search::search(view, &query, params).unwrap();
    hits.iter().map(|h| h.panorama.id).collect()
}

/// Everything the store promises, asserted the same way whichever store it is.
async fn the_store_contract<S: Store>(store: &S, config: &GalleryConfig, vectors: &mut ClusteredVectors) {
    let plan = config.windows.plan(2048, 1024).unwrap();
    let short = plan[..15].to_vec();
    let ps: Vec<Synthetic> = (0..40).map(|i| synthetic(vectors, i, Some(&format!("p{i}")))).collect();
    let twin = Synthetic { external_id: Some("twin".into()), ..synthetic(vectors, 0, None) };
    let taken = Synthetic { external_id: Some("p1".into()), ..synthetic(vectors, 1000, None) };

    // A batch: fresh panoramas, a duplicate image inside the batch, an external id already taken,
    // a panorama a window short.
    let mut batch: Vec<IndexedPanorama> = ps[..20].iter().map(|p| p.indexed(&plan, None)).collect();
    batch.push(twin.indexed(&plan, None));
    batch.push(taken.indexed(&plan, None));
    batch.push(ps[20].indexed(&short, None));
    let outcomes = store.add_many(batch).await.unwrap();
    let ids: Vec<i64> = outcomes[..20].iter().map(|o| o.as_ref().unwrap().panorama_id()).collect();
    assert!(outcomes[..20].iter().all(|o| matches!(o, Ok(AddOutcome::Added(_)))), "{outcomes:?}");
    assert_eq!(describe(&outcomes[20]), format!("Duplicate({})", ids[0]), "the same image twice in one batch");
    assert!(describe(&outcomes[21]).contains("external id"), "{}", describe(&outcomes[21]));
    assert!(describe(&outcomes[22]).contains("15 windows but 16 descriptors"), "{}", describe(&outcomes[22]));
    // One by one, then the same image again.
    for p in &ps[20..] {
        assert!(matches!(store.add(p.indexed(&plan, None)).await.unwrap(), AddOutcome::Added(_)));
    }
    assert!(matches!(store.add(ps[3].indexed(&plan, None)).await.unwrap(), AddOutcome::Duplicate(id) if id == ids[3]));

    let view = store.snapshot();
    assert_eq!(view.panorama_count(), 40);
    assert_eq!(view.live_window_count(), 40 * WINDOWS_PER_PANORAMA);
    assert_eq!(view.dim(), Some(vectors.dim()));
    let p3 = view.panorama(ids[3]).unwrap();
    assert_eq!((p3.external_id.as_deref(), p3.position, p3.width), (Some("p3"), ps[3].position, 2048));
    assert_eq!(p3.image_sha256, ps[3].sha256);
    let image = store.read_image(&p3.image_path, &p3.image_sha256).await.unwrap();
    assert!(image == ps[3].bytes, "the stored image reads back as it was added");
    store.ping().await.unwrap();
    let scores = view.window_scores(&[p3], &ps[3].descriptors[5]).unwrap().remove(0);
    assert_eq!(scores.len(), WINDOWS_PER_PANORAMA);
    assert!((scores[5] - 1.0).abs() < 1e-5, "a window scores 1 against its own descriptor: {scores:?}");

    // Search: a noisy copy of a window finds its panorama by brute force, and by ANN but for at
    // most one query in ten: ANN is approximate, and this checks that it works, not that it is
    // exact. (A cluster of near-identical windows was once cut off from the rest of a 200-row
    // embedded graph, 1 run in about 50; a segment no larger than `ef` is now scanned instead.)
    let params = SearchParams { top_n: 5, ..Default::default() };
    let exact = SearchParams { exact: true, ..params };
    let mut ann_misses = Vec::new();
    for (i, id) in ids.iter().enumerate().take(10) {
        let query = vectors.noisy(&ps[i].descriptors[7]);
        let brute = answer(&*view, &query, &exact, config);
        assert_eq!(brute[0], *id, "exact query of panorama {id}: {brute:?}");
        let ann = answer(&*view, &query, &params, config);
        if ann != brute {
            ann_misses.push((*id, ann));
        }
    }
    assert!(ann_misses.len() <= 1, "ANN differs from exact search for {ann_misses:?}");
    let bbox = panoloc::gallery::BBox { min_lat: 45.0, min_lon: 6.0, max_lat: 45.5, max_lon: 7.0 };
    let inside = view.panoramas_in(Some(bbox), 100);
    assert!(!inside.is_empty() && inside.iter().all(|p| bbox.contains(p.position.unwrap())));

    // A delete is a tombstone: gone from the view and from search; the old view still reads.
    assert!(store.delete(ids[4]).await.unwrap());
    assert!(!store.delete(ids[4]).await.unwrap(), "deleting twice");
    let after = store.snapshot();
    assert!(after.panorama(ids[4]).is_none());
    let query = vectors.noisy(&ps[4].descriptors[2]);
    assert!(!answer(&*after, &query, &params, config).contains(&ids[4]));
    assert_eq!(after.panorama_count(), 39);

    // The ingest queue: idempotent per image, an id reserved, claimed, finished.
    let upload = Synthetic { external_id: Some("queued".into()), ..synthetic(vectors, 2000, None) };
    let (job, fresh) = store.enqueue(upload.upload()).await.unwrap();
    assert!(fresh && job.state == JobState::Queued, "{job:?}");
    let (again, fresh) = store.enqueue(upload.upload()).await.unwrap();
    assert!(!fresh && again.id == job.id, "re-posting a queued image returns its job");
    let moved = Synthetic::new(upload.bytes.clone(), Some("queued"), Some((10.0, 20.0)), upload.descriptors.clone());
    match store.enqueue(moved.upload()).await {
        Err(EnqueueError::QueuedWithOtherFields(queued)) => assert_eq!(queued.id, job.id),
        other => panic!("re-posting a queued image with other fields must be refused: {other:?}"),
    }
    let clash = Synthetic { external_id: Some("queued".into()), ..synthetic(vectors, 2001, None) };
    assert!(
        matches!(store.enqueue(clash.upload()).await, Err(EnqueueError::ExternalIdTaken(_, id)) if id == job.panorama_id)
    );
    let (indexed_job, fresh) = store.enqueue(ps[6].upload()).await.unwrap();
    assert!(!fresh && indexed_job.state == JobState::Done && indexed_job.panorama_id == ids[6], "{indexed_job:?}");
    assert_eq!(store.queued_job_count().await.unwrap(), 1);
    let queued_image = store.read_image(&job.image_path, &job.image_sha256).await.unwrap();
    assert!(queued_image == upload.bytes, "a queued upload's image reads back before it is indexed");
    let claimed = store.claim_job(Duration::from_secs(60)).await.unwrap().expect("a queued job");
    assert_eq!(
        (claimed.id, claimed.panorama_id, claimed.meta.external_id.as_deref()),
        (job.id, job.panorama_id, Some("queued"))
    );
    let added = store.add(upload.indexed(&plan, Some(job.panorama_id))).await.unwrap();
    assert_eq!(added, AddOutcome::Added(job.panorama_id), "the panorama gets the id its job reserved");
    let twice = store.add(upload.indexed(&plan, Some(job.panorama_id))).await.unwrap();
    assert_eq!(twice, AddOutcome::Duplicate(job.panorama_id), "a job indexed twice finds its panorama");
    assert!(store.finish_job(job.id, Ok(())).await.unwrap());
    assert!(!store.finish_job(job.id, Ok(())).await.unwrap(), "no longer queued");
    assert_eq!(store.job(job.id).await.unwrap().unwrap().state, JobState::Done);
    assert_eq!(store.job_for_panorama(job.panorama_id).await.unwrap().unwrap().id, job.id);
    let cancelled = Synthetic { external_id: None, ..synthetic(vectors, 2002, None) };
    let (c, _) = store.enqueue(cancelled.upload()).await.unwrap();
    assert!(store.cancel_queued(c.panorama_id).await.unwrap());
    assert!(!store.cancel_queued(c.panorama_id).await.unwrap());
    // The worker's add of a cancelled job (deleted while it was indexed) is refused at its commit.
    let late = store.add(cancelled.indexed(&plan, Some(c.panorama_id))).await;
    assert!(late.as_ref().is_err_and(|e| e.is::<JobCancelled>()), "{}", describe(&late));
    assert!(store.snapshot().panorama(c.panorama_id).is_none(), "a cancelled job's panorama is never searchable");
    assert!(store.queued_jobs().await.unwrap().is_empty());
    assert!(store.claim_job(Duration::from_secs(60)).await.unwrap().is_none());

    // Settings kept as data.
    assert_eq!(store.stored_calibration().await.unwrap(), None);
    store.set_stored_calibration("{\"a\":1}").await.unwrap();
    store.set_stored_calibration("{\"a\":2}").await.unwrap();
    assert_eq!(store.stored_calibration().await.unwrap().as_deref(), Some("{\"a\":2}"));
    store.set_window_encoding("per-window").await.unwrap();
    store.set_window_encoding("per-window").await.unwrap();
    assert!(store.set_window_encoding("shared-map").await.is_err(), "one window encoding for good");
    assert_eq!(store.window_encoding().await.unwrap().as_deref(), Some("per-window"));

    // Compaction purges the tombstone; nothing is amiss.
    store.seal().await.unwrap();
    let stats = store.stats().await.unwrap();
    assert_eq!((stats.panoramas, stats.tombstones, stats.windows), (40, 1, 40 * WINDOWS_PER_PANORAMA), "{stats:?}");
    let report = store.compact().await.unwrap();
    assert_eq!(report.purged_panoramas, 1, "{report:?}");
    assert_eq!(store.stats().await.unwrap().tombstones, 0);
    assert_eq!(store.verify().await.unwrap(), Vec::<String>::new());
    let query = vectors.noisy(&ps[9].descriptors[0]);
    assert_eq!(answer(&*store.snapshot(), &query, &params, config)[0], ids[9]);

    the_local_features_contract(store, config, vectors).await;
}

/// Local features (re-ranking's input) are kept by the store: one layout for good, a blob with
/// its panorama, read back a window at a time, refused in another shape, gone with the panorama.
async fn the_local_features_contract<S: Store>(store: &S, config: &GalleryConfig, vectors: &mut ClusteredVectors) {
    let plan = config.windows.plan(2048, 1024).unwrap();
    let layout =
        LocalLayout { encoder: config.encoder.clone(), projection: "rp4-s1".into(), in_dim: 8, dim: 4, grid: (2, 3) };
    let blob = |seed: u8, windows: usize| {
        let mut blob = layout.blob_header(windows).unwrap();
        blob.extend((0..windows * layout.window_bytes()).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)));
        blob
    };
    let with = synthetic(vectors, 5000, None);
    let without = synthetic(vectors, 5001, None);
    let with_blob = blob(7, plan.len());
    assert!(store.snapshot().local_layout().is_none());
    let cut = blob(7, plan.len() - 1);
    assert!(
        add_with(store, with.indexed(&plan, None), Some(&with_blob)).await.is_err(),
        "no layout set: features refused"
    );
    store.set_local_layout(&layout).await.unwrap();
    store.set_local_layout(&layout).await.unwrap();
    let other = LocalLayout { dim: 2, ..layout.clone() };
    assert!(store.set_local_layout(&other).await.is_err(), "one layout for good");
    assert!(add_with(store, with.indexed(&plan, None), Some(&cut)).await.is_err(), "a blob for fewer windows");
    let id = add_with(store, with.indexed(&plan, None), Some(&with_blob)).await.unwrap().panorama_id();
    let bare = add_with(store, without.indexed(&plan, None), None).await.unwrap().panorama_id();

    let view = store.snapshot();
    assert_eq!(view.local_layout(), Some(&layout));
    let (p, q) = (view.panorama(id).unwrap().clone(), view.panorama(bare).unwrap().clone());
    let last = plan.len() as u32 - 1;
    let asked = [(&*p, 2), (&*q, 0), (&*p, last), (&*p, last + 1)];
    let got = view.local_windows(&asked).unwrap();
    let window = |i: u32| Some(panoloc::gallery::local_values(&with_blob[layout.window_range(i)]));
    assert_eq!(got, vec![window(2), None, window(last), None]);
    assert_eq!(view.local_blob(&p).unwrap().as_deref(), Some(&with_blob[..]));
    assert_eq!(view.local_blob(&q).unwrap(), None);

    // Added later to a panorama indexed without them (`gallery local-features`).
    let late = blob(9, plan.len());
    store.put_local_features(&q, &late).await.unwrap();
    assert_eq!(store.snapshot().local_blob(&q).unwrap().as_deref(), Some(&late[..]));
    assert!(store.put_local_features(&q, &late[..late.len() - 1]).await.is_err(), "a cut blob");

    assert!(store.delete(id).await.unwrap());
    assert!(store.snapshot().panorama(id).is_none());
}

async fn add_with<S: Store>(store: &S, p: IndexedPanorama<'_>, local: Option<&[u8]>) -> anyhow::Result<AddOutcome> {
    store.add(IndexedPanorama { local_features: local, ..p }).await
}

const DIM: usize = 64;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_embedded_store_keeps_the_store_contract() {
    let config = synthetic::gallery_config(DIM, Dtype::F32);
    let dir = tempfile::tempdir().unwrap();
    let mut gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    gallery.set_seal_threshold(200);
    the_store_contract(&gallery, &config, &mut ClusteredVectors::new(7, DIM, 30)).await;
}

/// A sealed segment of at most `ef` rows is scanned: every panorama in it is a candidate, and ANN
/// answers as exact search does. A larger one goes through its graph, which yields a few.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_segment_no_larger_than_ef_is_scanned_and_a_larger_one_searched_through_its_graph() {
    let config = synthetic::gallery_config(DIM, Dtype::F32);
    let dir = tempfile::tempdir().unwrap();
    let gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    let plan = config.windows.plan(2048, 1024).unwrap();
    // Few places for many panoramas: clusters of near-identical windows, the graph's hard case.
    let mut vectors = ClusteredVectors::new(11, DIM, 6);
    let ps: Vec<Synthetic> = (0..30).map(|i| synthetic(&mut vectors, 3000 + i, None)).collect();
    gallery.add_many(ps.iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap();
    assert!(gallery.seal().await.unwrap().is_some());
    let view = gallery.snapshot();
    let rows = 30 * WINDOWS_PER_PANORAMA;
    let search = |query: &[f32], ef: usize| {
        let params = SearchParams { top_n: 10, ann_k: 4, ef, ..Default::default() };
        let query = panoloc::encoder::Descriptor { encoder: config.encoder.clone(), values: query.to_vec() };
        let (hits, timing) = search::search(&*view, &query, &params).unwrap();
        (hits.iter().map(|h| h.panorama.id).collect::<Vec<_>>(), timing.candidates)
    };
    for p in &ps {
        let query = vectors.noisy(&p.descriptors[3]);
        let (scanned, candidates) = search(&query, rows);
        assert_eq!(candidates, 30, "a segment of {rows} rows at ef {rows} is scanned");
        let exact = SearchParams { top_n: 10, exact: true, ..Default::default() };
        assert_eq!(scanned, answer(&*view, &query, &exact, &config), "a scan answers as exact search");
        let (_, candidates) = search(&query, rows - 1);
        assert!(candidates <= 4, "at ef {} the graph yields the owners of 4 windows, not {candidates}", rows - 1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_postgres_store_keeps_the_store_contract() {
    let Some(url) = common::postgres::fresh_database("the_postgres_store_keeps_the_store_contract").await else {
        return;
    };
    let config = synthetic::gallery_config(DIM, Dtype::F32);
    let store = PgStore::open(&url, Some(&config), &PgOptions::default()).await.unwrap();
    the_store_contract(&store, &config, &mut ClusteredVectors::new(7, DIM, 30)).await;
    assert_eq!(store.ann_index(), Some(AnnIndex::Vector));
    drop(store);

    // Reopened: the same gallery; asked for another build, refused.
    let reopened = PgStore::open(&url, None, &PgOptions::default()).await.unwrap();
    assert_eq!(reopened.snapshot().panorama_count(), 41, "the contract's 40, and one of its two with local features");
    assert!(reopened.snapshot().local_layout().is_some(), "the layout is kept");
    assert!(reopened.verify().await.unwrap().is_empty());
    // The GPS prior asked of the database (the indexed coordinates) finds what the view's grid finds.
    let view = reopened.snapshot();
    let (mut rng, mut found) = (Lcg(99), 0);
    for _ in 0..20 {
        let centre = (rng.range(45.0, 46.0), rng.range(6.0, 7.0));
        let near: Vec<i64> = view.panoramas_near(centre, 20_000.0).iter().map(|p| p.id).collect();
        assert_eq!(reopened.ids_near(centre, 20_000.0).await.unwrap(), near, "around {centre:?}");
        found += near.len();
    }
    assert!(found > 0, "the priors held panoramas");
    let other = synthetic::gallery_config(DIM + 1, Dtype::F32);
    let err = PgStore::open(&url, Some(&other), &PgOptions::default()).await.err().unwrap();
    assert!(format!("{err:#}").contains("was built with encoder"), "{err:#}");
}

/// Beyond pgvector's indexable lengths (2,000 for `vector`, 4,000 for `halfvec`) the store indexes
/// half precision, then sign bits; each finds what exact search finds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_postgres_store_indexes_long_descriptors() {
    for (dim, kind) in [(3_000, AnnIndex::HalfVector), (4_500, AnnIndex::SignBits)] {
        let Some(url) = common::postgres::fresh_database("the_postgres_store_indexes_long_descriptors").await else {
            return;
        };
        let config = synthetic::gallery_config(dim, Dtype::F32);
        let store = PgStore::open(&url, Some(&config), &PgOptions::default()).await.unwrap();
        let mut vectors = ClusteredVectors::new(11, dim, 20);
        let plan = config.windows.plan(2048, 1024).unwrap();
        let ps: Vec<Synthetic> = (0..30).map(|i| synthetic(&mut vectors, i, None)).collect();
        let outcomes = store.add_many(ps.iter().map(|p| p.indexed(&plan, None)).collect()).await.unwrap();
        assert!(outcomes.iter().all(|o| o.is_ok()));
        assert_eq!(store.ann_index(), Some(kind), "{dim}-d");
        let view = store.snapshot();
        let params = SearchParams::default();
        for (i, p) in ps.iter().enumerate().step_by(3) {
            let query = vectors.noisy(&p.descriptors[i % WINDOWS_PER_PANORAMA]);
            let ann = answer(&*view, &query, &params, &config);
            assert_eq!(ann[0], outcomes[i].as_ref().unwrap().panorama_id(), "{dim}-d");
            assert_eq!(ann, answer(&*view, &query, &SearchParams { exact: true, ..params }, &config), "{dim}-d");
        }
    }
}

/// Two nodes over one database: a claimed job stays with its node while the node renews the lease,
/// passes to the other node once the lease lapses, and the two indexing it at once end in one
/// panorama, the job finished once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_jobs_are_leased_renewed_and_passed_on() {
    let Some(url) = common::postgres::fresh_database("postgres_jobs_are_leased_renewed_and_passed_on").await else {
        return;
    };
    let config = synthetic::gallery_config(DIM, Dtype::F32);
    let a = PgStore::open(&url, Some(&config), &PgOptions::default()).await.unwrap();
    let b = PgStore::open(&url, None, &PgOptions::default()).await.unwrap();
    let mut vectors = ClusteredVectors::new(3, DIM, 10);
    let plan = config.windows.plan(2048, 1024).unwrap();
    let p = synthetic(&mut vectors, 1, Some("leased"));
    let (job, _) = a.enqueue(p.upload()).await.unwrap();
    let lease = Duration::from_millis(1500);
    assert_eq!(a.claim_job(lease).await.unwrap().map(|j| j.id), Some(job.id));
    assert!(b.claim_job(lease).await.unwrap().is_none(), "held by A's lease");
    // Renewed every 0.5 s for 2.5 s, past the lease: still A's.
    for _ in 0..5 {
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert!(a.renew_job(job.id, lease).await.unwrap());
        assert!(b.claim_job(lease).await.unwrap().is_none(), "a renewed lease holds");
    }
    // A stops renewing (as a dead node does): the job passes to B once the lease lapses.
    tokio::time::sleep(lease + Duration::from_millis(200)).await;
    assert_eq!(b.claim_job(lease).await.unwrap().map(|j| j.id), Some(job.id), "taken over after the lease");
    // Both index it at once (A was only slow): one panorama under the reserved id, one duplicate.
    let (x, y) =
        tokio::join!(a.add(p.indexed(&plan, Some(job.panorama_id))), b.add(p.indexed(&plan, Some(job.panorama_id))));
    let mut outcomes = vec![x.unwrap(), y.unwrap()];
    outcomes.sort_by_key(|o| matches!(o, AddOutcome::Duplicate(_)));
    assert_eq!(outcomes, vec![AddOutcome::Added(job.panorama_id), AddOutcome::Duplicate(job.panorama_id)]);
    let (x, y) = tokio::join!(a.finish_job(job.id, Ok(())), b.finish_job(job.id, Ok(())));
    assert_eq!([x.unwrap(), y.unwrap()].iter().filter(|&&f| f).count(), 1, "finished once");
    assert!(!a.renew_job(job.id, lease).await.unwrap(), "a finished job is not renewed");
    b.refresh().await.unwrap();
    assert_eq!(b.snapshot().panorama_count(), 1);
    assert_eq!(b.stats().await.unwrap().sealed_rows, WINDOWS_PER_PANORAMA, "its windows once");
    assert!(b.verify().await.unwrap().is_empty());
}
