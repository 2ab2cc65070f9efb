//! Our own decoding and resizing of the real JPEGs against the reference (Pillow BILINEAR) inputs,
//! and end-to-end descriptors against descriptors made from the reference networks' outputs.

mod common;

use candle_core::{D, IndexOp, Tensor};
use common::{cosine, cpu, fixture, geovisio};
use panoloc::encoder::{Aggregator, Encoder, EncoderConfig, preprocess};
use panoloc::weights::{self, ModelKind};

/// The two images the reference tensors were made from, in order.
const REFERENCE_IMAGES: [&str; 2] = ["e1.jpg", "1.jpg"];

fn own_inputs(config: &EncoderConfig) -> Tensor {
    let images: Vec<_> = REFERENCE_IMAGES
        .iter()
        .map(|name| preprocess::open_image(&geovisio(name), preprocess::DEFAULT_MAX_PIXELS).unwrap())
        .collect();
    config.preprocess.batch(&images, &cpu()).unwrap()
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2::<f32>().unwrap()
}

#[test]
fn own_preprocessing_is_close_to_pillow_bilinear() {
    let ours = own_inputs(&EncoderConfig::default_for(ModelKind::MobileNetV2));
    let reference = fixture("inputs.npy");
    assert_eq!(ours.dims(), reference.dims());
    let diff = (ours - &reference).unwrap().abs().unwrap();
    // Mean error below 1/255 in normalised units (~0.017) means the same filter and geometry.
    let mean = diff.mean_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(mean < 0.02, "mean abs difference {mean}");
}

#[test]
fn mobilenet_gap_descriptor_matches_reference_features() {
    let config = EncoderConfig::default_for(ModelKind::MobileNetV2);
    let encoder = Encoder::load(config, weights::var_builder(config.model, &cpu()).unwrap()).unwrap();
    let ours = rows(&encoder.encode_tensor(&own_inputs(&config)).unwrap());
    let reference = rows(&fixture("mobilenetv2_features.npy").flatten_from(2).unwrap().mean(D::Minus1).unwrap());
    for (i, (a, b)) in ours.iter().zip(&reference).enumerate() {
        let c = cosine(a, b);
        assert!(c >= 0.995, "image {i}: cosine {c}");
    }
}

#[test]
fn dinov2_cls_descriptor_matches_reference_tokens() {
    let mut config = EncoderConfig::default_for(ModelKind::Dinov2S14);
    config.block = None;
    config.aggregator = Aggregator::Cls;
    let encoder = Encoder::load(config, weights::var_builder(config.model, &cpu()).unwrap()).unwrap();
    let ours = rows(&encoder.encode_tensor(&own_inputs(&config)).unwrap());
    let reference = rows(&fixture("dinov2_last_hidden_state.npy").i((.., 0, ..)).unwrap());
    for (i, (a, b)) in ours.iter().zip(&reference).enumerate() {
        let c = cosine(a, b);
        assert!(c >= 0.995, "image {i}: cosine {c}");
    }
}
