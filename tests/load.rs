//! Load (issue 17): `panoloc bench http` against a real `panoloc serve` it starts on loopback, a
//! short run with generous bounds only (the figures are the bench's, in docs/RELIABILITY.md): at
//! 4x the sustained rate the excess gets 503 with Retry-After, nothing else fails, memory and
//! descriptors stay bounded, and the server serves again once the load drops.

mod common;

use common::server::{base_gallery_copy, panoloc, rendered_view};
use serde_json::Value;

#[test]
fn excess_load_is_shed_with_retry_after_and_the_server_recovers() {
    let (dir, gallery) = base_gallery_copy();
    let photo = dir.path().join("photo.jpg");
    std::fs::write(&photo, rendered_view(&common::geovisio_panoramas()[0], 30.0)).unwrap();
    let output = panoloc()
        .args(["bench", "http", "--clients", "1,2", "--seconds", "4", "--json"])
        .arg("--gallery")
        .arg(&gallery)
        .arg("--photo")
        .arg(&photo)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    println!("{stdout}");
    let figures: Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let n = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v} in {figures}"));

    for closed in figures["closed"].as_array().unwrap() {
        assert!(n(&closed["ok"]) >= 1.0, "{closed}");
        assert_eq!(n(&closed["other"]), 0.0, "only 200 or 503: {closed}");
    }
    let open = &figures["open"];
    assert!(n(&open["ok"]) >= 1.0, "the overload served nobody: {open}");
    assert!(n(&open["refused"]) >= 1.0, "4x the sustained rate and nothing was refused: {open}");
    assert_eq!(n(&open["other"]), 0.0, "only 200 or 503: {open}");
    assert_eq!(n(&open["retry_after_share"]), 1.0, "a 503 without Retry-After: {open}");
    // Refusals come before the work: well under a second (the goal is 50 ms; see the bench).
    assert!(n(&open["refused_p99_ms"]) < 1000.0, "{open}");
    // Accepted answers stay bounded (the goal is 3x the unloaded p99; this bound only catches a queue).
    assert!(n(&open["p99_ratio"]) < 8.0, "{open}");

    let recovery = &figures["recovery"];
    assert!(n(&recovery["ok"]) >= 1.0 && n(&recovery["other"]) == 0.0, "{recovery}");
    assert!(n(&recovery["first_ok_after_ms"]) < 10_000.0, "{recovery}");

    let (before, after) = (&figures["before"], &figures["after"]);
    assert!(n(&after["rss_mb"]) < n(&before["rss_mb"]) + 512.0, "RSS {before} -> {after}");
    assert!(n(&after["peak_rss_mb"]) < 3072.0, "{after}");
    assert!(n(&after["fds"]) <= n(&before["fds"]) + 32.0, "descriptors {before} -> {after}");
}
