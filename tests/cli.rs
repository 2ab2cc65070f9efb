//! The `panoloc` binary as a user runs it.

mod common;

use std::process::Command;

use common::{cosine, geovisio};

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
        assert_eq!(line["encoder"], "mobilenetv2/mean/224x224/bilinear");
    }
    assert_eq!(vectors[0].len(), 1280);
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
    let out = panoloc().args(["embed", "--aggregator", "cls"]).arg(geovisio("e1.jpg")).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("class token"));
}
