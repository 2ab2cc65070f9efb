//! `panoloc serve --database-url`: the HTTP service over PostgreSQL + pgvector (a real server, a
//! fresh database on the one `scripts/postgres.sh` runs), against the embedded server over the same
//! panoramas, with two nodes sharing the database, and through an outage of it.

mod common;

use std::process::Stdio;
use std::time::{Duration, Instant};

use common::server::{
    ADMIN_TOKEN, Gallery, Server, base_gallery_copy, error_code, eventually, multipart, panoloc, rendered_view,
};
use serde_json::Value;
use sqlx::Connection;

fn localize(server: &Server, photo: &[u8]) -> (u16, Value) {
    let (ct, body) = multipart(&[("top_n", "3")], Some((photo, "image/jpeg")));
    let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
    (status, serde_json::from_slice(&body).unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(&body))))
}

/// Each result's place (the ids of two stores need not agree), best window and score.
fn places(answer: &Value) -> Vec<(f64, f64, u64, f64)> {
    answer["results"]
        .as_array()
        .unwrap_or_else(|| panic!("no results: {answer}"))
        .iter()
        .map(|r| {
            (
                r["lat"].as_f64().unwrap(),
                r["lon"].as_f64().unwrap(),
                r["window"]["index"].as_u64().unwrap(),
                r["score"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// Runs SQL on the test server's maintenance database (not the one under test).
fn admin_sql(rt: &tokio::runtime::Runtime, sql: &str) {
    let base = std::env::var("PANOLOC_TEST_DATABASE_URL").unwrap();
    rt.block_on(async {
        let mut admin = sqlx::PgConnection::connect(&base).await.unwrap();
        sqlx::query(sql).execute(&mut admin).await.unwrap_or_else(|e| panic!("{sql}: {e}"));
        admin.close().await.unwrap();
    });
}

#[test]
fn serving_postgres_answers_as_a_directory_does_and_nodes_share_uploads() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let Some(url) = rt.block_on(common::postgres::fresh_database("serving_postgres")) else { return };
    let database = url.rsplit_once('/').unwrap().1.to_string();
    let panoramas = common::geovisio_panoramas();
    // The same four panoramas as the embedded base gallery (5 is left for the upload).
    let out = panoloc().args(["index", "--database-url", &url]).args(&panoramas[..4]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // Re-ranking off in both: over a database it is off anyway (local features live beside a directory).
    let (_dir, gallery) = base_gallery_copy();
    let embedded = Server::start(&gallery, &["--rerank", "0"], None);
    let node = |token| Server::start_at(Gallery::Database(&url), &["--rerank", "0"], token, &[], Stdio::inherit());
    let a = node(Some(ADMIN_TOKEN));
    let b = node(Some(ADMIN_TOKEN));
    let (status, ready) = a.json("/readyz");
    assert_eq!((status, ready["panoramas"].as_u64()), (200, Some(4)), "{ready}");
    let (status, _, metrics) = a.get("/metrics").unwrap();
    let metrics = String::from_utf8(metrics).unwrap();
    assert!(status == 200 && metrics.contains("panoloc_gallery_panoramas 4"), "{metrics}");

    // The same panorama, window and score for views of each panorama.
    for (k, path) in panoramas[..4].iter().enumerate() {
        let photo = rendered_view(path, 40.0 + 80.0 * k as f64);
        let (status, from_dir) = localize(&embedded, &photo);
        assert_eq!(status, 200, "{from_dir}");
        let (status, from_pg) = localize(&a, &photo);
        assert_eq!(status, 200, "{from_pg}");
        let (x, y) = (places(&from_dir), places(&from_pg));
        assert_eq!(x.len(), 3);
        for (p, q) in x.iter().zip(&y) {
            assert_eq!((p.0, p.1, p.2), (q.0, q.1, q.2), "the same panorama and window: {x:?} vs {y:?}");
            assert!((p.3 - q.3).abs() < 1e-4, "the same score: {x:?} vs {y:?}");
        }
    }
    drop(embedded);

    // Images come from the database: the stored bytes whole, and a window rendered from them.
    let (_, list) = a.json("/v1/panoramas");
    let first = &list["panoramas"][0];
    let (status, _, stored) = a.get(first["image_url"].as_str().unwrap()).unwrap();
    assert_eq!(status, 200);
    let original = panoramas.iter().map(|p| std::fs::read(p).unwrap()).find(|bytes| bytes == &stored);
    assert!(original.is_some(), "the image route serves one of the indexed files, byte for byte");
    let (status, _, view) = a.get(&format!("{}?window=3", first["image_url"].as_str().unwrap())).unwrap();
    assert_eq!(status, 200);
    assert_eq!(image::load_from_memory(&view).unwrap().width(), 224);

    // An upload to node A, waited for, is found by A, and by B (which shares the database).
    let pano5 = std::fs::read(&panoramas[4]).unwrap();
    let fields = [("lat", "48.8583"), ("lon", "2.2945"), ("heading_deg", "90"), ("external_id", "geovisio-5")];
    let (ct, body) = multipart(&fields, Some((&pano5, "image/jpeg")));
    let (status, _, reply) = a.request("POST", "/v1/admin/panoramas?wait=true", Some(&ct), Some(ADMIN_TOKEN), &body);
    let job: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, job["state"].as_str()), (200, Some("done")), "{job}");
    let id = job["panorama_id"].as_i64().unwrap();
    let view5 = rendered_view(&panoramas[4], 200.0);
    let (status, answer) = localize(&a, &view5);
    assert_eq!((status, answer["results"][0]["panorama_id"].as_i64()), (200, Some(id)), "{answer}");
    let seen_by_b = eventually(Duration::from_secs(10), "node B sees the upload", || {
        b.json(&format!("/v1/panoramas/{id}")).0 == 200
    });
    eprintln!("node B saw node A's upload {} ms after it was done", seen_by_b.as_millis());
    let (status, answer) = localize(&b, &view5);
    assert_eq!((status, answer["results"][0]["panorama_id"].as_i64()), (200, Some(id)), "{answer}");
    let (status, _, from_b) = b.get(&format!("/v1/panoramas/{id}/image")).unwrap();
    assert_eq!((status, from_b == pano5), (200, true), "node B serves the upload's bytes, uploaded to A");
    let (status, _, reply) =
        b.request("GET", &format!("/v1/admin/jobs/{}", job["job_id"]), None, Some(ADMIN_TOKEN), b"");
    let seen: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, seen["state"].as_str()), (200, Some("done")), "{seen}");
    // Indexed once, by one of the two workers: one panorama more, not two.
    assert_eq!(b.json("/readyz").1["panoramas"].as_u64(), Some(5));

    // Deleted through B: gone from A too.
    let (status, _, reply) = b.request("DELETE", &format!("/v1/admin/panoramas/{id}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
    eventually(Duration::from_secs(10), "node A sees the delete", || a.json(&format!("/v1/panoramas/{id}")).0 == 404);
    let (status, answer) = localize(&a, &view5);
    assert_eq!(status, 200);
    assert!(answer["results"].as_array().unwrap().iter().all(|r| r["panorama_id"].as_i64() != Some(id)), "{answer}");
    let (status, _, _) = a.request("DELETE", &format!("/v1/admin/panoramas/{id}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 404);
    drop(b);

    // The database closed to connections (its backends ended): not ready, and localize a clean 503,
    // within the pool's acquire timeout; ready again once it opens, with no restart.
    admin_sql(&rt, &format!("ALTER DATABASE {database} ALLOW_CONNECTIONS false"));
    admin_sql(&rt, &format!("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{database}'"));
    let mut readyz = Value::Null;
    let down = eventually(Duration::from_secs(15), "/readyz turns 503", || {
        let (status, body) = a.json("/readyz");
        readyz = body;
        status == 503
    });
    assert_eq!(error_code(&readyz), "store_unavailable", "{readyz}");
    assert_eq!(a.json("/healthz").0, 200, "alive all the same: liveness says nothing of the database");
    let photo = rendered_view(&panoramas[0], 40.0);
    let start = Instant::now();
    let (status, answer) = localize(&a, &photo);
    let took = start.elapsed();
    assert_eq!((status, error_code(&answer)), (503, "store_unavailable"), "{answer}");
    assert!(took < Duration::from_secs(15), "a clean 503, not a hang: {took:?}");
    admin_sql(&rt, &format!("ALTER DATABASE {database} ALLOW_CONNECTIONS true"));
    let up = eventually(Duration::from_secs(15), "/readyz turns 200 again", || a.json("/readyz").0 == 200);
    let (status, answer) = localize(&a, &photo);
    assert_eq!(status, 200, "{answer}");
    eprintln!(
        "outage: /readyz 503 after {} ms, localize 503 in {} ms, ready again {} ms after the database reopened",
        down.as_millis(),
        took.as_millis(),
        up.as_millis()
    );
    assert_eq!(a.terminate().code(), Some(0), "SIGTERM ends a Postgres node cleanly");
}

/// Image reads over PostgreSQL hold at most a quarter of the pool's connections (issue 33): with
/// every read of the `images` table stuck behind a lock, the reads past those places are refused
/// with 503 after their second of waiting, and photos, whose re-ranking reads local features over
/// the same pool, are answered meanwhile.
#[test]
fn stuck_image_reads_hold_a_quarter_of_the_pool_and_photos_are_still_answered() {
    let Some(base) = common::server::BaseGallery::copy(common::server::StoreKind::Postgres, "stuck_image_reads") else {
        return;
    };
    let common::server::BaseGallery::Database(url) = &base else { unreachable!("a Postgres copy") };
    // The default pool: 8 connections, so 2 places for clients' image reads.
    let server = base.serve(&[], None);
    let (status, list) = server.json("/v1/panoramas");
    assert_eq!(status, 200);
    let id = list["panoramas"][0]["id"].as_i64().unwrap();
    let photo = rendered_view(&common::geovisio_panoramas()[0], 40.0);

    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut blocker = rt.block_on(sqlx::PgConnection::connect(url)).unwrap();
    for sql in ["BEGIN", "LOCK TABLE images IN ACCESS EXCLUSIVE MODE"] {
        rt.block_on(sqlx::query(sql).execute(&mut blocker)).unwrap();
    }
    let readers: Vec<_> = (0..10)
        .map(|_| {
            let (agent, url) = (server.agent.clone(), server.url(&format!("/v1/panoramas/{id}/image")));
            std::thread::spawn(move || {
                let mut r = agent.get(&url).call().unwrap();
                let body = r.body_mut().with_config().limit(256 << 20).read_to_vec().unwrap();
                (r.status().as_u16(), body)
            })
        })
        .collect();
    // Past the readers' second of waiting: those without a place have had their 503.
    std::thread::sleep(Duration::from_millis(1500));
    for _ in 0..3 {
        let (status, answer) = localize(&server, &photo);
        assert_eq!(status, 200, "a photo while image reads are stuck: {answer}");
        assert!(answer["results"][0]["inliers"].as_u64().is_some(), "not re-ranked: {answer}");
    }
    let (status, _) = server.json("/readyz");
    assert_eq!(status, 200, "ready while image reads are stuck");
    rt.block_on(sqlx::query("COMMIT").execute(&mut blocker)).unwrap();

    let answers: Vec<(u16, Vec<u8>)> = readers.into_iter().map(|r| r.join().unwrap()).collect();
    let refused: Vec<_> = answers.iter().filter(|(status, _)| *status == 503).collect();
    let served = answers.iter().filter(|(status, body)| *status == 200 && !body.is_empty()).count();
    let statuses: Vec<u16> = answers.iter().map(|a| a.0).collect();
    assert_eq!((served, refused.len()), (2, 8), "two places, the rest refused: {statuses:?}");
    let body: Value = serde_json::from_slice(&refused[0].1).unwrap();
    assert_eq!(error_code(&body), "overloaded", "{body}");
}
