//! A crash at any point of indexing leaves a consistent gallery: each panorama fully indexed or
//! absent. The indexer runs as a child process and is killed (SIGKILL) at staggered moments.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::geovisio_panoramas;
use panoloc::gallery::{Access, Gallery, StoreView};

fn index_command(gallery: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_panoloc"));
    // Seal after every panorama, so kills also land while segments and graphs are written.
    cmd.arg("index").arg("--gallery").arg(gallery).arg("--seal-threshold").arg("16");
    cmd.args(geovisio_panoramas()).stdout(Stdio::null()).stderr(Stdio::null());
    cmd
}

/// Opens the gallery as a writer (which sweeps crash leftovers) and checks every promise.
async fn check_consistent(dir: &Path) -> usize {
    if !dir.join("catalog.sqlite").exists() {
        return 0;
    }
    // With the settings `index` uses: a kill before a new gallery recorded them leaves a catalog
    // without them, which the next `index` run (like this open) completes.
    let encoder = common::default_encoder_config();
    let config = common::default_gallery_config(&encoder);
    let gallery = Gallery::open(dir, Access::Write, Some(&config)).await.unwrap();
    let problems = gallery.verify().await.unwrap();
    assert!(problems.is_empty(), "{problems:?}");
    let snapshot = gallery.snapshot();
    for p in snapshot.panoramas() {
        assert_eq!(p.windows.count(), 16, "panorama {} is fully indexed", p.id);
        assert_eq!(snapshot.window_scores(&[p], &vec![0.0; encoder.dim()])[0].len(), 16);
    }
    let leftovers: Vec<_> = std::fs::read_dir(dir.join("segments"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".part"))
        .collect();
    assert!(leftovers.is_empty(), "swept: {leftovers:?}");
    snapshot.panorama_count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_the_indexer_at_any_moment_leaves_a_consistent_gallery() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g");
    // How long a full run takes here, to spread the kills over it.
    let start = Instant::now();
    let clean = tempfile::tempdir().unwrap();
    assert!(index_command(&clean.path().join("g")).status().unwrap().success());
    let full = start.elapsed();

    let mut counts = Vec::new();
    let mut finished = false;
    for step in 1..=12 {
        let mut child = index_command(&gallery).spawn().unwrap();
        let kill_at = full.mul_f64(f64::from(step) / 14.0);
        let deadline = Instant::now() + kill_at;
        while Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = child.kill();
        let status = child.wait().unwrap();
        let count = check_consistent(&gallery).await;
        counts.push(count);
        if status.success() {
            finished = true;
            break;
        }
    }
    println!("panoramas after each kill: {counts:?} (a full run takes {full:?})");
    assert!(counts.windows(2).all(|w| w[0] <= w[1]), "an acknowledged panorama is never lost: {counts:?}");
    if !finished {
        assert!(index_command(&gallery).status().unwrap().success(), "a run after the crashes completes");
    }
    assert_eq!(check_consistent(&gallery).await, 5);
}
