//! The `panoloc` binary as a user runs it.

mod common;

use std::process::Command;

use common::{cosine, geovisio};

/// What every command uses with no encoder flag.
const DEFAULT_ENCODER: &str = "dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear";

fn panoloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_panoloc"))
}

#[test]
fn embed_prints_one_json_object_per_image_in_order() {
    let images = [geovisio("e1.jpg"), geovisio("e2.jpg"), geovisio("e1.jpg")];
    let out = panoloc().arg("embed").args(&images).args(["--batch", "2"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3);
    let vectors: Vec<Vec<f32>> = lines
        .iter()
        .map(|l| l["descriptor"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect())
        .collect();
    for (line, image) in lines.iter().zip(&images) {
        assert_eq!(line["file"], image.display().to_string());
        assert_eq!(line["encoder"], DEFAULT_ENCODER);
    }
    assert_eq!(vectors[0].len(), 32 * 384, "VLAD: 32 centres x 384 channels");
    let norm: f32 = vectors[0].iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-4, "descriptors are L2-normalised, norm {norm}");
    assert!(cosine(&vectors[0], &vectors[2]) > 0.9999, "same image, same descriptor across batches");
    assert!(cosine(&vectors[0], &vectors[1]) < 0.99, "different photos differ");
}

#[test]
fn embed_writes_an_npy_matrix() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("d.npy");
    let out = panoloc()
        .args(["embed", "--format", "npy", "--model", "dinov2-s14", "--aggregator", "cls+gem", "--out"])
        .arg(&out_path)
        .arg(geovisio("e1.jpg"))
        .arg(geovisio("e3.jpg"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let matrix = candle_core::Tensor::read_npy(&out_path).unwrap();
    assert_eq!(matrix.dims(), &[2, 768]);
}

#[test]
fn embed_reports_a_bad_image_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.jpg");
    std::fs::write(&bad, b"\xff\xd8\xff\xe0 truncated").unwrap();
    let out = panoloc().arg("embed").arg(&bad).output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("broken.jpg") && stderr.starts_with("error:"), "{stderr}");
    assert!(out.stdout.is_empty());
}

#[test]
fn embed_refuses_a_cls_aggregator_on_a_cnn() {
    let out = panoloc()
        .args(["embed", "--model", "mobilenetv2", "--aggregator", "cls"])
        .arg(geovisio("e1.jpg"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("class token"));
}

#[test]
fn index_then_localize_json_and_text_then_verify() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g");
    let out =
        panoloc().arg("index").arg("--gallery").arg(&gallery).args(common::geovisio_panoramas()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let photos = [geovisio("e1.jpg"), geovisio("e2.jpg")];
    let out = panoloc()
        .args(["localize", "--json", "--top-n", "3", "--gallery"])
        .arg(&gallery)
        .args(&photos)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let answers: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let answers = answers.as_array().unwrap();
    assert_eq!(answers.len(), 2, "one answer per image, in order");
    for answer in answers {
        assert_eq!(answer["encoder"], DEFAULT_ENCODER);
        let results = answer["results"].as_array().unwrap();
        assert_eq!(results.len(), 3);
        for (rank, r) in results.iter().enumerate() {
            assert_eq!(r["rank"], rank + 1);
            assert!(r["panorama_id"].is_i64() && r["lat"].is_f64() && r["lon"].is_f64() && r["score"].is_f64());
            let w = &r["window"];
            assert!(w["index"].is_u64() && w["yaw_deg"].is_f64());
            // A window of one of the default plan's banks: 60° level or tilted 20°, 45°, 90°.
            let bank = (w["fov_deg"].as_f64().unwrap(), w["pitch_deg"].as_f64().unwrap());
            assert!([(60.0, 0.0), (60.0, 20.0), (45.0, 0.0), (90.0, 0.0)].contains(&bank), "{w}");
            assert_eq!(
                w["index"].as_u64().unwrap() / 16,
                [(60.0, 0.0), (60.0, 20.0), (45.0, 0.0), (90.0, 0.0)].iter().position(|b| *b == bank).unwrap() as u64,
                "index = bank * 16 + i: {w}"
            );
            assert!(w["heading_deg"].is_f64(), "geovisio panoramas have a heading");
            assert!(w["bbox"]["width"].as_u64().unwrap() > 0);
        }
        for key in ["decode", "encode", "search", "total"] {
            assert!(answer["timing_ms"][key].is_f64(), "{key}");
        }
    }
    // The text output: a calibrated confidence and the refined heading of the JSON answer, nothing
    // about the window's own yaw.
    let out = panoloc().args(["localize", "--top-n", "3", "--gallery"]).arg(&gallery).args(&photos).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| l.trim_start().starts_with(|c: char| c.is_ascii_digit())).collect();
    assert_eq!(lines.len(), 6, "{text}");
    let json_results = answers.iter().flat_map(|a| a["results"].as_array().unwrap());
    for (line, r) in lines.iter().zip(json_results) {
        let confidence = format!("confidence {:.2}", r["confidence"].as_f64().unwrap());
        let heading = format!("heading {:.0}°", r["window"]["heading_deg"].as_f64().unwrap());
        assert!(line.contains(&confidence) && line.contains(&heading), "{line:?} lacks {confidence:?}, {heading:?}");
        assert!(!line.contains("yaw"), "the window's yaw is not printed: {line:?}");
    }

    let out = panoloc().args(["gallery", "verify", "--gallery"]).arg(&gallery).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    let out = panoloc().args(["gallery", "verify", "--json", "--gallery"]).arg(&gallery).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let verified: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(verified, serde_json::json!({"ok": true, "panoramas": 5, "problems": [], "repair": null}));
    refuses_other_window_settings(&["--gallery".as_ref(), gallery.as_os_str()]);
}

/// `train --trainable gem` on MobileNetV2's feature maps: the exponent learns from p = 3 and
/// `embed --head` names the trained value in the id.
#[test]
fn a_trained_gem_exponent_is_named_by_its_value() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = panoloc()
        .args(["train", "--trainable", "gem", "--model", "mobilenetv2", "--aggregator", "gem", "--window-count", "4"])
        .args(["--synthetic-queries", "2", "--epochs", "2", "--val-fraction", "0", "--negatives", "2", "--lr", "0.1"])
        .args(["--train-positive-dist", "0", "--train-negative-dist", "0", "--out"])
        .arg(&run)
        .arg("--panoramas")
        .args(common::geovisio_panoramas())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let named = stdout.split_whitespace().nth(1).unwrap().to_string();
    let p: f32 = named.strip_prefix("gem").and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("{stdout}"));
    assert!(p > 0.0 && p != 3.0, "the exponent moved from 3: {stdout}");
    let best = run.join("best.safetensors");
    let embed = |extra: &[&str]| {
        panoloc().arg("embed").args(extra).arg("--head").arg(&best).arg(geovisio("e1.jpg")).output().unwrap()
    };
    let out = embed(&["--model", "mobilenetv2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(line["encoder"], format!("mobilenetv2/{named}/224x224+crop/bilinear").as_str());
    let out = embed(&[]);
    assert!(!out.status.success(), "trained on MobileNetV2, refused on DINOv2");
    assert!(String::from_utf8_lossy(&out.stderr).contains("trained on mobilenetv2"), "{out:?}");
}

/// `train --trainable netvlad` on the demo panoramas, then its checkpoint everywhere: `embed`
/// names the layer by hash, `index --head` builds a gallery of it, and `localize` answers from it,
/// refusing another checkpoint. (One epoch: this checks the plumbing, not what training gains.)
#[test]
fn a_trained_netvlad_layer_is_used_by_embed_index_and_localize() {
    let dir = tempfile::tempdir().unwrap();
    let panoramas = common::geovisio_panoramas();
    let run = dir.path().join("run");
    let out = panoloc()
        .args(["train", "--trainable", "netvlad", "--window-count", "4", "--synthetic-queries", "2"])
        .args(["--epochs", "1", "--val-fraction", "0", "--negatives", "2", "--batch", "4", "--init-samples", "8"])
        .args(["--train-positive-dist", "0", "--train-negative-dist", "0", "--out"])
        .arg(&run)
        .arg("--panoramas")
        .args(&panoramas)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let named = stdout.split_whitespace().nth(1).unwrap().to_string();
    assert!(named.starts_with("netvlad32-") && named.len() == "netvlad32-".len() + 8, "{stdout}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("NetVLAD starts from vocabulary 03e5c0b4"));
    let best = run.join("best.safetensors");
    let encoder = format!("dinov2-s14.b7v/{named}/224x224+crop/bilinear");

    let out = panoloc().arg("embed").arg("--head").arg(&best).arg(geovisio("e1.jpg")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(line["encoder"], encoder.as_str());
    assert_eq!(line["descriptor"].as_array().unwrap().len(), 32 * 384);
    let out = panoloc().args(["embed", "--aggregator", "vlad", "--head"]).arg(&best).arg(geovisio("e1.jpg")).output();
    let out = out.unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("leave --aggregator and --vocab out"), "{out:?}");

    let table = format!("netvlad-{}.safetensors", &named["netvlad32-".len()..]);
    index_and_localize_with(&run, &dir.path().join("g"), &table, &encoder);
}

/// Indexes two demo panoramas with `--head run/best.safetensors` into `gallery`, which must carry
/// the checkpoint as `table`; localizes with it (answering under `encoder`), and with the untrained
/// `run/start.safetensors`, another checkpoint, which the gallery refuses.
fn index_and_localize_with(run: &std::path::Path, gallery: &std::path::Path, table: &str, encoder: &str) {
    let out = panoloc()
        .args(["index", "--window-count", "4", "--banks", "none", "--head"])
        .arg(run.join("best.safetensors"))
        .arg("--gallery")
        .arg(gallery)
        .args(&common::geovisio_panoramas()[..2])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(gallery.join("tables").join(table).exists(), "the gallery carries {table}");
    let localize = |checkpoint: &str| {
        panoloc()
            .args(["localize", "--json", "--top-n", "2", "--gallery"])
            .arg(gallery)
            .arg("--head")
            .arg(run.join(checkpoint))
            .arg(geovisio("e1.jpg"))
            .output()
            .unwrap()
    };
    let out = localize("best.safetensors");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let answers: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(answers[0]["encoder"], encoder, "{answers}");
    assert!(!answers[0]["results"].as_array().unwrap().is_empty(), "{answers}");
    let out = localize("start.safetensors");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not name the trained"), "{out:?}");
}

/// `train --trainable last-k-blocks 2` fine-tunes DINOv2 blocks 6 and 7 (block 7's value facet:
/// its norm1 and value projection) over the cached residual stream, and `all` every block and the
/// embedding over the cached pixels; `--head` then loads them over the pinned weights in `embed`,
/// `index` and `localize`, which name them by hash.
#[test]
fn fine_tuned_blocks_are_used_by_embed_index_and_localize() {
    let dir = tempfile::tempdir().unwrap();
    let panoramas = common::geovisio_panoramas();
    let run = dir.path().join("run");
    let train = |trainable: &[&str], run: &std::path::Path| {
        panoloc()
            .arg("train")
            .arg("--trainable")
            .args(trainable)
            .args(["--window-count", "4", "--synthetic-queries", "2", "--epochs", "1", "--val-fraction", "0"])
            .args(["--negatives", "2", "--lr", "1e-3", "--train-positive-dist", "0", "--train-negative-dist", "0"])
            .arg("--out")
            .arg(run)
            .arg("--panoramas")
            .args(&panoramas)
            .output()
            .unwrap()
    };
    // Trains, and returns the id the run prints for its checkpoint, checked for its form.
    let trained = |trainable: &[&str], run: &std::path::Path, prefix: &str| {
        let out = train(trainable, run);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout);
        let named = stdout.split_whitespace().nth(1).unwrap().to_string();
        assert!(named.starts_with(prefix) && named.len() == prefix.len() + 8, "{stdout}");
        named
    };
    for (bad, says) in [(&["last-k-blocks"][..], "needs K"), (&["last-k-blocks", "8"][..], "K in 1..=7")] {
        let out = train(bad, &run);
        assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains(says), "{out:?}");
    }
    let named = trained(&["last-k-blocks", "2"], &run, "dinov2-s14.b7v+last2-");
    let best = run.join("best.safetensors");
    let encoder = format!("{named}/vlad32-03e5c0b4/224x224+crop/bilinear");

    let embed = |head: Option<&std::path::Path>| {
        let mut command = panoloc();
        command.arg("embed");
        if let Some(head) = head {
            command.arg("--head").arg(head);
        }
        let out = command.arg(geovisio("e1.jpg")).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let tuned = embed(Some(&best));
    assert_eq!(tuned["encoder"], encoder.as_str());
    let start = embed(Some(&run.join("start.safetensors")));
    let pinned = embed(None);
    assert_eq!(start["descriptor"], pinned["descriptor"], "the untrained start is the pinned weights");
    assert_ne!(tuned["descriptor"], pinned["descriptor"], "the trained blocks change the descriptor");
    let table = format!("blocks-{}.safetensors", &named[named.len() - 8..]);
    index_and_localize_with(&run, &dir.path().join("g"), &table, &encoder);

    // `all`: the embedding trains too, from the cached pixels, and the id says so.
    let whole = dir.path().join("whole");
    let named = trained(&["all"], &whole, "dinov2-s14.b7v+all7-");
    let tuned = embed(Some(&whole.join("best.safetensors")));
    assert_eq!(tuned["encoder"], format!("{named}/vlad32-03e5c0b4/224x224+crop/bilinear").as_str());
    assert_ne!(tuned["descriptor"], pinned["descriptor"], "the whole trained backbone changes the descriptor");
    let start = embed(Some(&whole.join("start.safetensors")));
    assert_eq!(start["descriptor"], pinned["descriptor"], "the untrained embedding is the pinned one");
}

/// `index --reduce D` fits a whitening on a new gallery's first panoramas, names it in the
/// gallery's encoder id, keeps it when more is indexed, and refuses another D. A fit without enough
/// windows fails before a gallery is created.
#[test]
fn index_reduce_fits_the_gallery_whitening_once_and_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g");
    let panoramas = common::geovisio_panoramas();
    let index = |extra: &[&str], inputs: &[std::path::PathBuf]| {
        panoloc()
            .args(["index", "--model", "mobilenetv2", "--window-count", "8", "--banks", "none", "--json", "--gallery"])
            .arg(&gallery)
            .args(extra)
            .args(inputs)
            .output()
            .unwrap()
    };
    // 3 panoramas of 8 windows: 24 samples cannot fit 64 dimensions.
    let out = index(&["--reduce", "64", "--reduce-sample", "24"], &panoramas[..3]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs more than 64 samples"), "{out:?}");
    assert!(!gallery.exists(), "a failed fit creates no gallery");

    let out = index(&["--reduce", "16", "--reduce-sample", "24"], &panoramas[..3]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("24 windows of 3 panoramas"), "{stderr}");
    let stats = |gallery: &std::path::Path| -> serde_json::Value {
        let out = panoloc().args(["gallery", "stats", "--gallery"]).arg(gallery).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let encoder = stats(&gallery)["encoder"].as_str().unwrap().to_string();
    assert!(encoder.starts_with("mobilenetv2/mean+pca16-"), "{encoder}");
    // The gallery carries its table, so it opens on a machine whose home never saw the fit.
    let hash = encoder["mobilenetv2/mean+pca16-".len()..].split('/').next().unwrap();
    let table = format!("pca-{hash}.safetensors");
    let carried: Vec<String> = std::fs::read_dir(gallery.join("tables"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(carried, std::slice::from_ref(&table));
    assert_eq!(stats(&gallery)["bytes"]["segments"].as_u64().map(|b| b > 0), Some(true));

    // More panoramas with the same flags: the table is kept, not refitted.
    let out = index(&["--reduce", "16"], &panoramas[3..]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("reduced to"), "no second fit");
    let after = stats(&gallery);
    assert_eq!(after["encoder"], encoder.as_str());
    assert_eq!(after["panoramas"], 5);
    let out = index(&["--reduce", "8"], &panoramas[..1]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not of mobilenetv2"), "{out:?}");

    // Queries are reduced by the gallery's table: a photo finds its places at 16 dimensions, here
    // from another home (the models and demo data shared, no tables).
    let other_home = dir.path().join("other-home");
    std::fs::create_dir(&other_home).unwrap();
    std::os::unix::fs::symlink(panoloc::home::models_dir(), other_home.join("models")).unwrap();
    std::os::unix::fs::symlink(panoloc::home::data_dir(), other_home.join("data")).unwrap();
    let out = panoloc()
        .env("PANOLOC_HOME", &other_home)
        .args(["localize", "--json", "--top-n", "2", "--gallery"])
        .arg(&gallery)
        .arg(geovisio("e1.jpg"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(other_home.join("tables").join(&table).exists(), "opening the gallery installed its table");
    let answer: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(answer[0]["encoder"], encoder.as_str());
    assert_eq!(answer[0]["results"].as_array().map(Vec::len), Some(2));
    let out = panoloc().args(["gallery", "verify", "--gallery"]).arg(&gallery).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
}

/// A gallery (the `store` flags) refuses to be extended with other window settings.
fn refuses_other_window_settings(store: &[&std::ffi::OsStr]) {
    let out = panoloc().args(["index", "--window-count", "8"]).args(store).arg(geovisio("1.jpg")).output().unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("was built with"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `index` and `localize` over PostgreSQL (`--database-url`) answer as they do over a directory:
/// the same panoramas, windows and scores (re-ranking off in both: its local features live beside a
/// directory only).
#[test]
fn index_and_localize_through_postgres_answer_as_a_directory_does() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let Some(url) = rt.block_on(common::postgres::fresh_database("index_and_localize_through_postgres")) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g");
    let panoramas = common::geovisio_panoramas();
    let out = panoloc().arg("index").arg("--gallery").arg(&gallery).args(&panoramas).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = panoloc().args(["index", "--database-url", &url]).args(&panoramas).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("indexed 5 panoramas"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let photos = [geovisio("e1.jpg"), geovisio("e2.jpg"), geovisio("b1.jpg")];
    let localize = |store: &[&std::ffi::OsStr]| {
        let out = panoloc()
            .args(["localize", "--json", "--top-n", "3", "--rerank", "0"])
            .args(store)
            .args(&photos)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let answers: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        answers.as_array().unwrap().iter().map(common::server::ranked_results).collect::<Vec<_>>()
    };
    let from_dir = localize(&["--gallery".as_ref(), gallery.as_os_str()]);
    let from_pg = localize(&["--database-url".as_ref(), url.as_ref()]);
    assert_eq!(from_pg.len(), 3);
    for (a, b) in from_dir.iter().zip(&from_pg) {
        assert_eq!(a.len(), 3);
        for (x, y) in a.iter().zip(b) {
            assert_eq!((x.0, x.1), (y.0, y.1), "the same panorama and window: {a:?} vs {b:?}");
            assert!((x.2 - y.2).abs() < 1e-4, "the same score: {a:?} vs {b:?}");
        }
    }
    // Indexing again adds nothing; other window settings are refused.
    let out = panoloc().args(["index", "--database-url", &url]).arg(geovisio("1.jpg")).output().unwrap();
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("1 already there"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    refuses_other_window_settings(&["--database-url".as_ref(), url.as_ref()]);
}

#[test]
fn models_list_and_fetch_speak_json_too() {
    // The weights are cached by now (the other tests fetch them), so neither touches the network.
    for argv in [&["models", "list", "--json"][..], &["models", "fetch", "--json", "--model", "mobilenetv2"]] {
        let out = panoloc().args(argv).output().unwrap();
        assert!(out.status.success(), "{argv:?}: {}", String::from_utf8_lossy(&out.stderr));
        let lines: Vec<serde_json::Value> =
            String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert!(!lines.is_empty(), "{argv:?}");
        for line in &lines {
            assert!(line["model"].is_string() && line["state"].is_string() && line["path"].is_string(), "{line}");
        }
    }
}

#[test]
fn top_n_has_one_bound_for_every_command() {
    // Refused while parsing the flags, before any gallery is opened, with the bound the API checks.
    let commands: [&[&str]; 2] = [
        &["localize", "--gallery", "/nonexistent", "photo.jpg"],
        &["calibrate", "--gallery", "/nonexistent", "--queries", "q.csv"],
    ];
    for argv in commands {
        for n in ["0", "51", "many"] {
            let out = panoloc().args(argv).args(["--top-n", n]).output().unwrap();
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{argv:?} --top-n {n}: {stderr}");
            assert!(stderr.contains("--top-n"), "{argv:?} --top-n {n}: {stderr}");
            if n != "many" {
                assert!(stderr.contains("top_n must be in 1..=50"), "{argv:?} --top-n {n}: {stderr}");
            }
        }
    }
}

#[test]
fn demo_says_what_its_photos_are_and_what_to_try_next() {
    let dir = tempfile::tempdir().unwrap();
    // The gallery and the address come from the environment, as for `serve`.
    let out = panoloc()
        .current_dir(dir.path())
        .args(["demo", "--no-serve"])
        .env("PANOLOC_GALLERY", "g")
        .env("PANOLOC_ADDR", "127.0.0.1:8181")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(dir.path().join("demo-queries/pano1_yaw070.jpg").is_file());
    assert!(dir.path().join("g").is_dir(), "the gallery PANOLOC_GALLERY names");
    // e1..e5 were taken about 280 km from the demo panoramas: "no match" is the right answer.
    assert!(!stdout.contains("taken at the same place"), "{stdout}");
    assert!(stdout.contains("other places") && stdout.contains("no confident match"), "{stdout}");
    // What to try next: the page, one curl, and where the gallery is.
    assert!(stdout.contains("http://127.0.0.1:8181/ "), "{stdout}");
    assert!(
        stdout.contains("curl -F image=@demo-queries/pano1_yaw070.jpg http://127.0.0.1:8181/v1/localize"),
        "{stdout}"
    );
    assert!(stdout.contains("panoloc serve --gallery g --addr 127.0.0.1:8181"), "{stdout}");
    assert!(stdout.contains("gallery: g ("), "{stdout}");
    // And it shows it: its sample photo is found with a high confidence, a photo of another place
    // (e1.jpg) with a low one.
    let confidences: Vec<f64> = stdout
        .lines()
        .filter_map(|line| line.split("  confidence ").nth(1))
        .map(|rest| rest.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(confidences.len(), 2, "{stdout}");
    assert!(confidences[0] > 0.5 && confidences[1] < 0.5, "{confidences:?}\n{stdout}");
}

#[test]
fn an_index_run_where_every_input_failed_lists_each_once_and_leaves_no_gallery() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    std::fs::create_dir(&inputs).unwrap();
    std::fs::write(inputs.join("notes.jpg"), b"not an image").unwrap();
    std::fs::write(inputs.join("manifest.csv"), "file,lat,lon\nnotes.jpg,48.5,7.7\nother.jpg,north,7.7\n").unwrap();
    let gallery = dir.path().join("g");
    let out = panoloc().arg("index").arg("--gallery").arg(&gallery).arg(&inputs).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    // The bad row is named by file and line, the bad image by its file; each once.
    assert_eq!(stderr.matches("manifest.csv line 3: bad lat \"north\"").count(), 1, "{stderr}");
    assert_eq!(stderr.matches("notes.jpg").count(), 1, "{stderr}");
    assert!(stderr.contains("no gallery was created"), "{stderr}");
    assert!(!gallery.exists(), "an empty gallery was left at {}", gallery.display());
}

#[test]
fn serve_without_a_gallery_says_how_to_get_one_before_listening() {
    let dir = tempfile::tempdir().unwrap();
    let out = panoloc()
        .args(["serve", "--addr", "127.0.0.1:0", "--gallery"])
        .arg(dir.path().join("missing"))
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!out.status.success());
    assert!(!stdout.contains("listening"), "{stdout}");
    assert!(stderr.contains("panoloc index --gallery") && stderr.contains("docker run -v"), "{stderr}");
}

#[test]
fn serve_refuses_a_job_lease_out_of_range_before_listening() {
    let dir = tempfile::tempdir().unwrap();
    for lease in ["0.05", "NaN", "1e9"] {
        let out = panoloc()
            .args(["serve", "--addr", "127.0.0.1:0", "--job-lease-s", lease, "--gallery"])
            .arg(dir.path())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "--job-lease-s {lease} was accepted");
        assert!(stderr.contains("--job-lease-s") && stderr.contains("from 0.1 to 86400 seconds"), "{stderr}");
    }
}

#[test]
fn health_reports_an_unreachable_server() {
    // Nothing listens on port 9 of loopback (discard, never served here).
    let out = panoloc().args(["health", "--timeout-s", "2"]).env("PANOLOC_ADDR", "0.0.0.0:9").output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("GET http://127.0.0.1:9/healthz"), "{stderr}");
    let out =
        panoloc().args(["health", "--json", "--timeout-s", "2"]).env("PANOLOC_ADDR", "0.0.0.0:9").output().unwrap();
    assert!(!out.status.success());
    let answer: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(answer, serde_json::json!({"ok": false, "url": "http://127.0.0.1:9/healthz", "status": null}));
}

/// The items of a `--help` page (arguments, options, subcommands) that have no text of their own:
/// none at all, or only clap's `[default: ..]` / `[env: ..]`. Subcommands are returned to visit.
fn undocumented_items(help: &str) -> (Vec<String>, Vec<String>) {
    let (mut bare, mut commands) = (Vec::new(), Vec::new());
    let lines: Vec<&str> = help.lines().collect();
    let mut section = "";
    for (i, line) in lines.iter().enumerate() {
        if !line.starts_with(' ') {
            section = line.trim_end_matches(':');
            continue;
        }
        // Items sit two spaces in (`  -x, --flag <V>`, `      --flag`, `  name`); wrapped text deeper.
        let item = line.trim_start();
        let is_item =
            item.starts_with('-') || item.starts_with('<') || (section == "Commands" && line.len() - item.len() == 2);
        if !is_item || !matches!(section, "Arguments" | "Options" | "Commands") {
            continue;
        }
        let (name, text) = item.split_once("  ").map_or((item, ""), |(n, t)| (n, t.trim()));
        // clap puts the text on the next line when the name is long.
        let text = if text.is_empty() { lines.get(i + 1).map_or("", |l| l.trim()) } else { text };
        if text.is_empty() || text.starts_with('[') || text.starts_with('-') {
            bare.push(format!("{section}: {name}"));
        }
        if section == "Commands" && name != "help" {
            commands.push(name.to_string());
        }
    }
    (bare, commands)
}

#[test]
fn every_help_line_has_text() {
    let mut queue: Vec<Vec<String>> = vec![vec![]];
    let (mut pages, mut bare) = (0, Vec::new());
    while let Some(path) = queue.pop() {
        let out = panoloc().args(&path).arg("--help").output().unwrap();
        assert!(out.status.success(), "panoloc {} --help", path.join(" "));
        let (missing, commands) = undocumented_items(&String::from_utf8_lossy(&out.stdout));
        bare.extend(missing.into_iter().map(|m| format!("panoloc {}: {m}", path.join(" "))));
        queue.extend(commands.into_iter().map(|c| [path.clone(), vec![c]].concat()));
        pages += 1;
    }
    assert!(pages > 15, "only {pages} help pages");
    assert!(bare.is_empty(), "items without help text:\n{}", bare.join("\n"));
}
