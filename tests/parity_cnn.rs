//! The CNN backbones against the original torch networks' outputs on two real images
//! (`tests/fixtures/README.md`), run as one batch of two so batching is exercised too.

mod common;

use std::sync::OnceLock;
use std::time::Instant;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use panoloc::encoder::efficientnet_lite0::EfficientNetLite0;
use panoloc::encoder::mobilenetv2::MobileNetV2;
use panoloc::encoder::{Backbone, Features};
use panoloc::weights::ModelKind;

/// The converted checkpoint, fetched into the model cache on first use.
fn var_builder(kind: ModelKind) -> VarBuilder<'static> {
    let path = panoloc::weights::ensure(kind).unwrap_or_else(|e| panic!("fetching {kind}: {e:#}"));
    // SAFETY: `ensure` writes the file once through an atomic rename and never modifies it.
    unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, &Device::Cpu) }.unwrap()
}

fn mobilenet() -> &'static MobileNetV2 {
    static MODEL: OnceLock<MobileNetV2> = OnceLock::new();
    MODEL.get_or_init(|| MobileNetV2::load(var_builder(ModelKind::MobileNetV2)).expect("loading MobileNetV2"))
}

fn lite0() -> &'static EfficientNetLite0 {
    static MODEL: OnceLock<EfficientNetLite0> = OnceLock::new();
    MODEL.get_or_init(|| {
        EfficientNetLite0::load(var_builder(ModelKind::EfficientNetLite0)).expect("loading EfficientNet-Lite0")
    })
}

/// The [2, 3, 224, 224] ImageNet-normalised batch the references were computed from.
fn inputs() -> Tensor {
    common::fixture("inputs.npy")
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

/// Indices of the five largest values of each row.
fn top5(logits: &Tensor) -> Vec<Vec<usize>> {
    let rows = logits.to_vec2::<f32>().unwrap();
    rows.iter()
        .map(|row| {
            let mut order: Vec<usize> = (0..row.len()).collect();
            order.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
            order.truncate(5);
            order
        })
        .collect()
}

/// Each image run alone must agree with its row of the batched run.
fn assert_batch_independent(batched: &Tensor, forward: impl Fn(&Tensor) -> candle_core::Result<Tensor>) {
    let inputs = inputs();
    for i in 0..2 {
        let single = forward(&inputs.i(i..i + 1).unwrap()).unwrap();
        let err = max_abs_diff(&single, &batched.i(i..i + 1).unwrap());
        assert!(err < 1e-4, "image {i} alone differs from the batch by {err}");
    }
}

#[test]
fn mobilenetv2_matches_torch_features() {
    let ours = mobilenet().forward(&inputs()).unwrap();
    let expected = common::fixture("mobilenetv2_features.npy");
    assert_eq!(ours.dims(), expected.dims());

    // Cosine over the 1280 channels at each of the 2 x 7 x 7 positions.
    let dot = (&ours * &expected).unwrap().sum(1).unwrap();
    let norms = (ours.sqr().unwrap().sum(1).unwrap() * expected.sqr().unwrap().sum(1).unwrap()).unwrap().sqrt();
    let cosine = (dot / norms.unwrap()).unwrap().flatten_all().unwrap();
    let min_cosine: f32 = cosine.min(0).unwrap().to_scalar().unwrap();
    println!("mobilenetv2: min cosine {min_cosine}, max abs error {}", max_abs_diff(&ours, &expected));
    assert!(min_cosine >= 0.9999, "min cosine per position {min_cosine}");

    assert_batch_independent(&ours, |x| mobilenet().forward(x));
}

#[test]
fn efficientnet_lite0_matches_torch_logits_and_classes() {
    let logits = lite0().logits(&inputs()).unwrap();
    let err = max_abs_diff(&logits, &common::fixture("efficientnet_lite0_logits.npy"));
    println!("efficientnet-lite0: max abs logit error {err}");
    assert!(err < 1e-3, "max abs logit error {err}");

    let reference = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/reference.json"));
    let reference: serde_json::Value = serde_json::from_str(&reference.unwrap()).unwrap();
    let expected_top5: Vec<Vec<usize>> = serde_json::from_value(reference["efficientnet_lite0_top5"].clone()).unwrap();
    assert_eq!(top5(&logits), expected_top5);

    assert_batch_independent(&logits, |x| lite0().logits(x));
}

#[test]
fn feature_maps_are_a_32nd_of_the_input_rounded_up_through_the_backbone_trait() {
    for ((height, width), map_size) in [((64, 160), [2, 5]), ((100, 72), [4, 3])] {
        let x = Tensor::zeros((3, 3, height, width), DType::F32, &Device::Cpu).unwrap();
        for backbone in [mobilenet() as &dyn Backbone, lite0()] {
            let Features::Map(map) = backbone.forward_features(&x).unwrap() else { panic!("CNNs give feature maps") };
            assert_eq!(map.dims(), [3, 1280, map_size[0], map_size[1]]);
        }
        assert_eq!(lite0().logits(&x).unwrap().dims(), [3, 1000]);
    }
}

/// Rough speed: `cargo test --test parity_cnn -- --ignored --nocapture timing`.
#[test]
#[ignore = "timing printout, run on its own"]
fn timing() {
    let pair = inputs();
    for batch in [1, 8] {
        let x = Tensor::cat(&vec![pair.clone(); 4], 0).unwrap().i(..batch).unwrap().contiguous().unwrap();
        // The best of several runs: other jobs on a shared machine only ever add time.
        let ms_per_image = |f: &dyn Fn() -> candle_core::Result<Tensor>| {
            f().unwrap();
            let best = (0..10)
                .map(|_| {
                    let start = Instant::now();
                    f().unwrap();
                    start.elapsed()
                })
                .min()
                .unwrap();
            best.as_secs_f64() * 1e3 / batch as f64
        };
        let mobilenet_ms = ms_per_image(&|| mobilenet().forward(&x));
        let lite0_ms = ms_per_image(&|| lite0().forward_features(&x));
        println!("batch {batch}: mobilenetv2 {mobilenet_ms:.1} ms/image, efficientnet-lite0 {lite0_ms:.1} ms/image");
    }
}
