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
            assert!(w["index"].is_u64() && w["yaw_deg"].is_f64() && w["fov_deg"] == 60.0);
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
    // A gallery refuses to be extended with other settings.
    let out = panoloc()
        .args(["index", "--window-count", "8", "--gallery"])
        .arg(&gallery)
        .arg(geovisio("1.jpg"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("was built with"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn demo_says_what_its_photos_are_and_what_to_try_next() {
    let dir = tempfile::tempdir().unwrap();
    let out = panoloc().current_dir(dir.path()).args(["demo", "--no-serve", "--gallery", "g"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(dir.path().join("demo-queries/pano1_yaw070.jpg").is_file());
    // e1..e5 were taken about 280 km from the demo panoramas: "no match" is the right answer.
    assert!(!stdout.contains("taken at the same place"), "{stdout}");
    assert!(stdout.contains("other places") && stdout.contains("no confident match"), "{stdout}");
    // What to try next: the page, one curl, and where the gallery is.
    assert!(stdout.contains("http://127.0.0.1:8080/ "), "{stdout}");
    assert!(
        stdout.contains("curl -F image=@demo-queries/pano1_yaw070.jpg http://127.0.0.1:8080/v1/localize"),
        "{stdout}"
    );
    assert!(stdout.contains("gallery: g ("), "{stdout}");
}
