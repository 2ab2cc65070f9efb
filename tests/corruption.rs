//! A damaged gallery is refused at start-up, and `gallery verify --repair` restores it.
//!
//! Each case damages one file of a copy of the same gallery (a truncated segment, flipped bytes in
//! a graph, a truncated catalog), checks that `gallery verify`, `localize` and `serve` refuse it
//! with an error that names the file and the repair, repairs it, and checks that `gallery verify`
//! passes and `localize` answers exactly as before the damage.

mod common;

use std::path::Path;
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use common::server::{base_gallery_copy, panoloc};

fn run(args: &[&str], gallery: &Path) -> Output {
    panoloc().args(args).arg("--gallery").arg(gallery).output().unwrap()
}

/// localize's answers for two photos, without their timings.
fn answers(gallery: &Path) -> Result<serde_json::Value, String> {
    let out = panoloc()
        .args(["localize", "--json", "--top-n", "4", "--gallery"])
        .arg(gallery)
        .arg(common::geovisio("e1.jpg"))
        .arg(common::geovisio("b1.jpg"))
        .output()
        .unwrap();
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    let mut answers: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for answer in answers.as_array_mut().unwrap() {
        answer.as_object_mut().unwrap().remove("timing_ms");
    }
    Ok(answers)
}

/// `serve` on a damaged gallery exits with an error rather than serving; its stderr.
fn serve_refuses(gallery: &Path) -> String {
    let mut child = panoloc()
        .arg("serve")
        .arg("--gallery")
        .arg(gallery)
        .args(["--addr", "127.0.0.1:0"])
        .env_remove("PANOLOC_READ_ONLY")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("serve kept running on a damaged gallery");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(!status.success(), "serve exits with an error");
    stderr
}

fn assert_refused(text: &str, file: &str) {
    assert!(text.contains(&format!("{file} is damaged")), "names {file}: {text}");
    assert!(text.contains("panoloc gallery verify --repair"), "says how to repair: {text}");
}

/// Damages a copy of the gallery with `damage`, checks that it is refused naming `file`, repairs
/// it and checks the answers. Returns the repair's report.
fn damage_and_repair(file: &str, named: &str, damage: impl FnOnce(&Path)) -> serde_json::Value {
    damage_and_repair_in(file, named, damage).2
}

/// [`damage_and_repair`], handing back the repaired gallery (and the folder that holds it).
fn damage_and_repair_in(
    file: &str,
    named: &str,
    damage: impl FnOnce(&Path),
) -> (tempfile::TempDir, std::path::PathBuf, serde_json::Value) {
    let (dir, gallery) = base_gallery_copy();
    let before = answers(&gallery).unwrap();
    assert!(run(&["gallery", "verify"], &gallery).status.success());
    damage(&gallery.join(file));

    let verify = run(&["gallery", "verify"], &gallery);
    assert!(!verify.status.success(), "verify fails on a damaged {file}");
    assert_refused(&String::from_utf8_lossy(&verify.stderr), named);
    assert_refused(&answers(&gallery).unwrap_err(), named);
    assert_refused(&serve_refuses(&gallery), named);

    let repair = run(&["gallery", "verify", "--repair"], &gallery);
    let stdout = String::from_utf8_lossy(&repair.stdout).into_owned();
    assert!(repair.status.success(), "repair: {stdout} {}", String::from_utf8_lossy(&repair.stderr));
    let report = stdout.lines().find_map(|l| l.strip_prefix("repair: ")).expect("a repair report");
    let verify = run(&["gallery", "verify"], &gallery);
    assert!(verify.status.success(), "verify passes after the repair: {}", String::from_utf8_lossy(&verify.stdout));
    assert_eq!(answers(&gallery).unwrap(), before, "localize answers as before the damage");
    let report = serde_json::from_str(report).unwrap();
    (dir, gallery, report)
}

/// Adds a `gallery_meta` row of `bytes` bytes, which SQLite keeps in overflow pages at the file's end.
fn grow_with_overflow_pages(catalog: &Path, bytes: usize) {
    tokio::runtime::Runtime::new().unwrap().block_on(async {
        use sqlx::Connection;
        let mut conn = sqlx::SqliteConnection::connect(&format!("sqlite://{}", catalog.display())).await.unwrap();
        sqlx::query("INSERT INTO gallery_meta (key, value) VALUES ('padding', ?)")
            .bind("x".repeat(bytes))
            .execute(&mut conn)
            .await
            .unwrap();
        sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(&mut conn).await.unwrap();
        conn.close().await.unwrap();
    });
}

fn truncate(path: &Path, keep: f64) {
    let len = std::fs::metadata(path).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(path).unwrap().set_len((len as f64 * keep) as u64).unwrap();
}

#[test]
fn a_truncated_segment_is_refused_and_rebuilt_from_the_stored_panoramas() {
    let report = damage_and_repair("segments/seg-000001.seg", "segments/seg-000001.seg", |path| truncate(path, 0.9));
    assert_eq!(report["segments_dropped"].as_array().unwrap().len(), 1, "{report}");
    assert_eq!(report["panoramas_reencoded"], serde_json::json!([1, 2, 3, 4]), "{report}");
    assert!(report["panoramas_lost"].as_array().unwrap().is_empty(), "{report}");
}

#[test]
fn flipped_bytes_in_a_graph_are_refused_and_the_graph_rebuilt_from_its_segment() {
    let report = damage_and_repair("segments/seg-000001.ann/graph.flat", "segments/seg-000001.ann", |path| {
        let mut bytes = std::fs::read(path).unwrap();
        let middle = bytes.len() / 2;
        for b in &mut bytes[middle..middle + 4] {
            *b ^= 0xff;
        }
        std::fs::write(path, bytes).unwrap();
    });
    assert_eq!(report["graphs_rebuilt"].as_array().unwrap().len(), 1, "{report}");
    assert!(report["panoramas_reencoded"].as_array().unwrap().is_empty(), "only the graph: {report}");
}

#[test]
fn a_truncated_catalog_is_refused_and_rebuilt_from_its_readable_rows() {
    // Its last quarter lost: overflow pages, which SQLite still refuses to open past. A catalog of
    // four panoramas fits in some 20 pages, with the schema's leaves last, so a long meta value
    // (planted) gives it the tail of overflow pages that a larger gallery's rows would.
    // And a stored image whose row the damage took (planted: which rows a truncation loses depends
    // on SQLite's page layout). The sweep of leftovers at open must not delete the only copy of it.
    let lost_image = "ff/ff00000000000000000000000000000000000000000000000000000000000000.jpg";
    let (_dir, gallery, report) = damage_and_repair_in("catalog.sqlite", "catalog.sqlite", |path| {
        let image = path.parent().unwrap().join("images").join(lost_image);
        std::fs::create_dir_all(image.parent().unwrap()).unwrap();
        std::fs::write(&image, b"an image whose catalog row was lost").unwrap();
        grow_with_overflow_pages(path, 60_000);
        truncate(path, 0.75)
    });
    assert!(report["catalog_rebuilt"].as_str().unwrap().starts_with("catalog.sqlite.damaged-"), "{report}");
    assert!(report["panoramas_lost"].as_array().unwrap().is_empty(), "{report}");
    let (folder, count) = (report["images_set_aside"][0].as_str().unwrap(), report["images_set_aside"][1].as_u64());
    assert!(folder.starts_with("images.unnamed-") && count == Some(1), "{report}");
    assert_eq!(std::fs::read(gallery.join(folder).join(lost_image)).unwrap(), b"an image whose catalog row was lost");
    assert!(!gallery.join("images").join(lost_image).exists());
}

#[test]
fn a_catalog_whose_schema_is_lost_is_refused_and_kept_for_a_person() {
    let (_dir, gallery) = base_gallery_copy();
    // Page 1 holds the file header and the schema table's root; zeroed, no table can be found (a
    // cut at a fraction of the file may or may not reach them, depending on the catalog's size).
    let catalog = gallery.join("catalog.sqlite");
    let mut bytes = std::fs::read(&catalog).unwrap();
    let page = bytes.len().min(4096);
    bytes[..page].fill(0);
    std::fs::write(&catalog, &bytes).unwrap();
    let damaged = std::fs::read(gallery.join("catalog.sqlite")).unwrap();
    assert_refused(&serve_refuses(&gallery), "catalog.sqlite");
    let repair = run(&["gallery", "verify", "--repair"], &gallery);
    let stderr = String::from_utf8_lossy(&repair.stderr);
    assert!(!repair.status.success(), "nothing can be rebuilt without the schema");
    assert!(stderr.contains("the damaged catalog's schema cannot be read"), "{stderr}");
    assert_eq!(
        std::fs::read(gallery.join("catalog.sqlite")).unwrap(),
        damaged,
        "the damaged catalog is left as it was"
    );
}

#[test]
fn a_repair_of_an_intact_gallery_changes_nothing() {
    let (_dir, gallery) = base_gallery_copy();
    let before = answers(&gallery).unwrap();
    let repair = run(&["gallery", "verify", "--repair"], &gallery);
    assert!(repair.status.success());
    let stdout = String::from_utf8_lossy(&repair.stdout);
    let report: serde_json::Value =
        serde_json::from_str(stdout.lines().find_map(|l| l.strip_prefix("repair: ")).unwrap()).unwrap();
    assert!(report["catalog_rebuilt"].is_null() && report["graphs_rebuilt"].as_array().unwrap().is_empty(), "{report}");
    assert!(report["segments_dropped"].as_array().unwrap().is_empty(), "{report}");
    assert_eq!(answers(&gallery).unwrap(), before);
}
