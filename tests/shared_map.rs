//! Encoding a panorama's windows from one shared CNN feature map, against per-window encoding.

mod common;

use std::time::Instant;

use common::{cosine, cpu, geovisio};
use panoloc::encoder::{Encoder, EncoderConfig, preprocess};
use panoloc::weights::{self, ModelKind};
use panoloc::windows::{WindowConfig, WindowKind, crop_wrapped};

#[test]
fn shared_map_windows_agree_with_per_window_encoding() {
    let pano = preprocess::open_image(&geovisio("1.jpg"), preprocess::DEFAULT_MAX_PIXELS).unwrap();
    let plan = WindowConfig::ring(WindowKind::Band, 16, 224, 224);
    let (windows, crops) = plan.render(&pano).unwrap();
    let band_box = windows[0].bbox;
    let band = crop_wrapped(&pano, 0, band_box.y, pano.width(), band_box.height);
    let encoder = Encoder::load(
        EncoderConfig::default_for(ModelKind::MobileNetV2),
        weights::var_builder(ModelKind::MobileNetV2, &cpu()).unwrap(),
    )
    .unwrap();

    let start = Instant::now();
    let per_window = encoder.encode_images(&crops).unwrap();
    let per_window_ms = start.elapsed().as_secs_f64() * 1e3;
    let spans: Vec<_> = windows.iter().map(|w| (w.bbox.x, w.bbox.width)).collect();
    let start = Instant::now();
    let shared = encoder.encode_band_windows(&band, &spans).unwrap();
    let shared_ms = start.elapsed().as_secs_f64() * 1e3;
    assert_eq!(shared.len(), windows.len());

    let mut agreement = Vec::new();
    for (i, own) in per_window.iter().enumerate() {
        let scores: Vec<f32> = shared.iter().map(|s| own.similarity(s).unwrap()).collect();
        let best = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        assert_eq!(best, i, "window {i}'s own descriptor is closest to its shared-map descriptor: {scores:?}");
        agreement.push(cosine(&own.values, &shared[i].values));
    }
    let mean = agreement.iter().sum::<f32>() / agreement.len() as f32;
    println!("shared map vs per window: mean cosine {mean:.3}, {per_window_ms:.0} ms vs {shared_ms:.0} ms");
    assert!(mean > 0.8, "mean cosine {mean}: {agreement:?}");
}

#[test]
fn transformers_refuse_shared_map_encoding() {
    let encoder = Encoder::load(
        EncoderConfig::default_for(ModelKind::Dinov2S14),
        weights::var_builder(ModelKind::Dinov2S14, &cpu()).unwrap(),
    )
    .unwrap();
    let band = image::RgbImage::new(1024, 128);
    let err = encoder.encode_band_windows(&band, &[(0, 128)]).unwrap_err();
    assert!(err.to_string().contains("not a CNN"), "{err}");
}
