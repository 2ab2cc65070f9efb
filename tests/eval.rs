//! `panoloc make-queries` + `panoloc eval` end to end: the query formats, predictions, the report.

mod common;

use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;

use common::geovisio;

fn panoloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_panoloc"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// `panoloc eval --json --gallery GALLERY --queries QUERIES FLAGS...`: its summary.
fn eval_json(gallery: &Path, queries: &Path, flags: &[&dyn AsRef<OsStr>]) -> serde_json::Value {
    let mut cmd = panoloc();
    cmd.args(["eval", "--json", "--gallery"]).arg(gallery).arg("--queries").arg(queries);
    cmd.args(flags.iter().map(|f| f.as_ref()));
    serde_json::from_str(&run_ok(&mut cmd)).unwrap()
}

/// Three real panoramas named by external id only (no GPS), indexed with the defaults, and one
/// synthetic query from each.
fn setup(dir: &Path) {
    let manifest = dir.join("manifest.csv");
    let rows: Vec<String> = [("1.jpg", "street_1"), ("5.jpg", "street_5"), ("d1.jpg", "sphere")]
        .iter()
        .map(|(f, id)| format!("{},,,,,{id}", geovisio(f).display()))
        .collect();
    std::fs::write(&manifest, format!("file,lat,lon,heading_deg,captured_at,external_id\n{}\n", rows.join("\n")))
        .unwrap();
    run_ok(panoloc().arg("index").arg("--gallery").arg(dir.join("g")).arg(&manifest));
    run_ok(
        panoloc()
            .args(["make-queries", "--seed", "1", "--per-panorama", "1", "--panoramas"])
            .arg(&manifest)
            .arg("--out")
            .arg(dir.join("q")),
    );
}

#[test]
fn eval_writes_summary_predictions_and_a_self_contained_report() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let (predictions, report) = (dir.path().join("p.jsonl"), dir.path().join("r.html"));
    let (gallery, queries) = (dir.path().join("g"), dir.path().join("q/queries.csv"));
    let s = eval_json(&gallery, &queries, &[&"--predictions", &predictions, &"--report", &report]);
    assert_eq!(s["queries"], 3);
    assert_eq!(s["queries_without_positives"], 0);
    assert_eq!(s["queries_naming_a_panorama"], 3);
    // Three panoramas: every query's own panorama is in its top 20.
    assert_eq!(s["recall"]["r@20"], 100.0);
    assert_eq!(s["own_panorama_recall"]["r@20"], 100.0);
    assert!(s["ann_top10_equals_exact"].is_number() && s["ms_per_query"]["exact_search"].as_f64().unwrap() > 0.0);

    // `--ann-only`: the same answers, without the brute-force search beside them.
    let a = eval_json(&gallery, &queries, &[&"--ann-only"]);
    assert_eq!(a["recall"], s["recall"]);
    assert!(a["ann_top10_equals_exact"].is_null(), "{a}");
    assert_eq!(a["ms_per_query"]["exact_search"], 0.0, "{a}");
    assert!(a["ms_per_query"]["ann"].as_f64().unwrap() > 0.0, "{a}");

    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(&predictions).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3, "one line per query");
    for (line, own) in lines.iter().zip(["street_1", "street_5", "sphere"]) {
        let answers = line["answers"].as_array().unwrap();
        assert_eq!(answers.len(), 3);
        assert_eq!(answers.iter().map(|a| a["rank"].as_u64().unwrap()).collect::<Vec<_>>(), vec![1, 2, 3]);
        // The order follows the rank score (the cosine plus the verified share, when re-ranked).
        let scores: Vec<f64> = answers.iter().map(|a| a["rank_score"].as_f64().unwrap()).collect();
        assert!(scores.windows(2).all(|w| w[0] >= w[1]), "ranked by rank score: {scores:?}");
        let owns: Vec<&serde_json::Value> = answers.iter().filter(|a| a["own"] == true).collect();
        assert_eq!(owns.len(), 1);
        assert_eq!(owns[0]["external_id"], own);
        assert_eq!(line["found_at"], owns[0]["rank"]);
    }

    let html = std::fs::read_to_string(&report).unwrap();
    assert!(html.starts_with("<!doctype html>") && html.trim_end().ends_with("</html>"));
    assert_eq!(html.matches("<img ").count(), 3, "each query shown");
    assert_eq!(html.matches("<image ").count(), 9, "top 3 panoramas of each");
    assert!(html.matches("<svg").count() >= 11, "9 panoramas, a recall curve and a yaw histogram");
    assert!(html.contains("Recall@N") && html.contains("yaw error") && html.contains("<rect"));
    for attr in ["http://", "https://", "url(", "<link", "<script", "<iframe"] {
        assert!(!html.contains(attr), "the report must fetch nothing: found {attr}");
    }
    for uri in html.split("data:image/jpeg;base64,").skip(1) {
        let data: String = uri.chars().take_while(|c| *c != '"').collect();
        assert!(data.len() > 100 && data.len().is_multiple_of(4), "a whole base64 JPEG");
        assert!(data.starts_with("/9j/"), "JPEG magic FF D8 FF");
    }

    // An unreadable photo is a miss that the run reports; it does not void the other queries.
    let broken = dir.path().join("q/broken.jpg");
    std::fs::write(&broken, b"\xFF\xD8 not a JPEG").unwrap();
    let listed = std::fs::read_to_string(dir.path().join("q/queries.csv")).unwrap();
    let with_broken = dir.path().join("q/with_broken.csv");
    std::fs::write(&with_broken, format!("{}broken.jpg,street_1,,,,,,,,\n", listed)).unwrap();
    let s = eval_json(&gallery, &with_broken, &[]);
    assert_eq!(s["queries"], 4);
    assert_eq!(s["recall"]["r@20"], 75.0, "the unreadable query counts as a miss: {s}");
    let unreadable = s["unreadable_queries"].as_array().unwrap();
    assert_eq!(unreadable.len(), 1, "{s}");
    assert!(unreadable[0]["file"].as_str().unwrap().ends_with("broken.jpg"), "{s}");
    assert!(!unreadable[0]["error"].as_str().unwrap().is_empty());
}

#[test]
fn eval_reads_positive_ids_and_pitts_folders_and_counts_queries_without_positives() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let gallery = dir.path().join("g");
    let q = dir.path().join("q");

    // `positives` by gallery id: ids 1-3 in indexing order, so every query lists them all.
    let csv = dir.path().join("by_id.csv");
    let files = ["q00000_0.jpg", "q00001_0.jpg", "q00002_0.jpg"];
    let rows: Vec<String> = files.iter().map(|f| format!("{},1;2;3", q.join(f).display())).collect();
    std::fs::write(&csv, format!("file,positives\n{}\n", rows.join("\n"))).unwrap();
    let predictions = dir.path().join("p.csv");
    let s = eval_json(&gallery, &csv, &[&"--exact", &"--predictions", &predictions]);
    assert_eq!(s["recall"]["r@1"], 100.0, "every panorama is a positive");
    let table = std::fs::read_to_string(&predictions).unwrap();
    assert!(table.starts_with("query,rank,panorama_id,external_id,score,"));
    assert_eq!(table.lines().count(), 1 + 3 * 3, "a header and a row per answer");

    // A Pitts250k-P2E split folder: positions from the names (zone from the flag), and a gallery
    // without GPS, so no query has a positive and recall is 0 with all of them in the denominator.
    let split = dir.path().join("pitts").join("queries_split");
    std::fs::create_dir_all(&split).unwrap();
    for (i, f) in files.iter().enumerate() {
        std::fs::copy(q.join(f), split.join(format!("@58481{i}.00@4477300.00@@@.jpg"))).unwrap();
    }
    let out = run_ok(
        panoloc()
            .args(["eval", "--utm-zone", "17T", "--gallery"])
            .arg(&gallery)
            .arg("--queries")
            .arg(dir.path().join("pitts")),
    );
    assert!(out.contains("3 queries over 3 panoramas"), "{out}");
    assert!(out.contains("queries without any positive: 3") && out.contains("denominator"), "{out}");
    assert!(out.contains("R@20   0.00 %"), "{out}");
    // Without a zone in the names or a flag, the folder is refused.
    let out = panoloc().args(["eval", "--gallery"]).arg(&gallery).arg("--queries").arg(&split).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("UTM zone"));
}

/// `--protocol neighbour` end to end: two panoramas 11 m apart and one far away. Each view of one
/// of the pair excludes its source, so eval must find it through the other one; the far panorama
/// has no neighbour and yields no query.
#[test]
fn neighbour_queries_exclude_their_source_from_the_ranking() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("manifest.csv");
    let rows = [("1.jpg", "48.0", "street_1"), ("5.jpg", "48.0001", "street_5"), ("d1.jpg", "49.0", "sphere")];
    let rows: Vec<String> =
        rows.iter().map(|(f, lat, id)| format!("{},{lat},7.0,,,{id}", geovisio(f).display())).collect();
    std::fs::write(&manifest, format!("file,lat,lon,heading_deg,captured_at,external_id\n{}\n", rows.join("\n")))
        .unwrap();
    let gallery = dir.path().join("g");
    run_ok(panoloc().arg("index").arg("--gallery").arg(&gallery).arg(&manifest));
    let q = dir.path().join("q");
    let out = panoloc()
        .args(["make-queries", "--protocol", "neighbour", "--seed", "1", "--per-panorama", "2", "--panoramas"])
        .arg(&manifest)
        .arg("--out")
        .arg(&q)
        .output()
        .unwrap();
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("2 of 3 panoramas") && stderr.contains("1 without a neighbour"), "{stderr}");
    let csv = std::fs::read_to_string(q.join("queries.csv")).unwrap();
    assert!(csv.starts_with("file,lat,lon,positives,exclude,protocol,source_yaw_deg,"), "{csv}");
    assert_eq!(csv.lines().count(), 1 + 4);

    let predictions = dir.path().join("p.jsonl");
    // Every panorama scored (the graphs' top windows may all be the excluded source's and one
    // other's among 3 x 64 windows), so the two that are left both rank.
    let s = eval_json(&gallery, &q.join("queries.csv"), &[&"--exact", &"--predictions", &predictions]);
    assert_eq!(s["protocol"], "neighbour");
    assert_eq!((s["queries"].as_u64(), s["queries_with_exclusions"].as_u64()), (Some(4), Some(4)));
    assert_eq!(s["queries_without_positives"], 0);
    assert_eq!(s["recall"]["r@20"], 100.0, "the neighbour is always among the two answers left");
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(&predictions).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for (line, (own, other)) in lines.iter().zip([
        ("street_1", "street_5"),
        ("street_1", "street_5"),
        ("street_5", "street_1"),
        ("street_5", "street_1"),
    ]) {
        let answers = line["answers"].as_array().unwrap();
        let names: Vec<&str> = answers.iter().map(|a| a["external_id"].as_str().unwrap()).collect();
        assert_eq!(names.len(), 2, "3 panoramas less the excluded one: {names:?}");
        assert!(!names.contains(&own), "the source never ranks: {names:?}");
        let positive: Vec<&str> =
            answers.iter().filter(|a| a["positive"] == true).map(|a| a["external_id"].as_str().unwrap()).collect();
        assert_eq!(positive, vec![other], "the other panorama within 25 m, not the source");
        assert_eq!(line["excluded"].as_array().unwrap().len(), 1);
        assert!(line["yaw_error_deg"].is_null(), "a yaw in the source is not compared with the neighbour's");
    }
}

/// `--protocol hard` renders through the same CLI and `eval` names it; the same seed gives the
/// same bytes.
#[test]
fn hard_queries_are_reproducible_and_named_by_eval() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let make = |name: &str| {
        let out = dir.path().join(name);
        run_ok(
            panoloc()
                .args(["make-queries", "--protocol", "hard", "--seed", "4", "--per-panorama", "1", "--panoramas"])
                .arg(dir.path().join("manifest.csv"))
                .arg("--out")
                .arg(&out),
        );
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
            .collect();
        files.sort();
        files
    };
    let (a, b) = (make("h1"), make("h2"));
    assert_eq!(a.len(), 4, "3 photos and queries.csv");
    assert_eq!(a, b, "same seed, same files");
    let s = eval_json(&dir.path().join("g"), &dir.path().join("h1/queries.csv"), &[&"--exact"]);
    assert_eq!((s["protocol"].as_str(), s["queries"].as_u64()), (Some("hard"), Some(3)));
    assert_eq!(s["queries_with_exclusions"], 0);
    // The synthetic set of `setup` has today's columns: eval cannot name its protocol.
    let s = eval_json(&dir.path().join("g"), &dir.path().join("q/queries.csv"), &[&"--exact"]);
    assert!(s["protocol"].is_null());
}
