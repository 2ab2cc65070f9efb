//! `panoloc::train` end to end on hand-made descriptors and patch features: the loss falls, the
//! checkpoints and the log are written, the best head or NetVLAD layer loads as a table, and
//! `--resume` continues the same run.

use candle_core::Device;
use panoloc::encoder::EncoderId;
use panoloc::encoder::netvlad::NetVlad;
use panoloc::encoder::vlad::{TableHash, Vocabulary, VocabularyInfo, spherical_kmeans};
use panoloc::encoder::whiten::{Whitening, WhiteningInfo, fit_pca};
use panoloc::eval::QueryTruth;
use panoloc::rng::Rng;
use panoloc::train::data::{Cached, TrainingData};
use panoloc::train::head::LinearHead;
use panoloc::train::mining::PanoramaPlace;
use panoloc::train::netvlad::NetVladLayer;
use panoloc::train::{TrainOptions, curves, train};

const DIM: usize = 16;
const WINDOWS: usize = 4;
const PANORAMAS: usize = 12;

/// Panoramas 1 km apart with random windows of `item` values, and three views of windows of each
/// (the window plus noise of `noise`), from `encoder`.
fn dataset(encoder: &str, item_shape: Vec<usize>, noise: f64, seed: u64) -> TrainingData {
    let mut rng = Rng::new(seed);
    let mut gauss = |n: usize, s: f64| (0..n).map(|_| (rng.gaussian() * s) as f32).collect::<Vec<f32>>();
    let item: usize = item_shape.iter().product();
    let windows = gauss(PANORAMAS * WINDOWS * item, 1.0);
    let places: Vec<PanoramaPlace> = (0..PANORAMAS)
        .map(|i| PanoramaPlace { external_id: Some(format!("p{i}")), position: Some((48.0 + i as f64 * 0.01, 7.0)) })
        .collect();
    let mut queries = Vec::new();
    let mut query_descriptors = Vec::new();
    for (p, place) in places.iter().enumerate() {
        for view in 0..3 {
            let window = &windows[(p * WINDOWS + view % WINDOWS) * item..][..item];
            let noise = gauss(item, noise);
            query_descriptors.extend(window.iter().zip(&noise).map(|(w, n)| w + n));
            queries.push(QueryTruth {
                file: format!("q{p}_{view}.jpg").into(),
                external_ids: vec![place.external_id.clone().unwrap()],
                position: place.position,
                ..Default::default()
            });
        }
    }
    let cached = if item_shape.len() == 1 { Cached::Descriptors } else { Cached::Patches };
    TrainingData {
        encoder: EncoderId(encoder.into()),
        cached,
        dim: item,
        item_shape,
        places,
        windows_per_panorama: WINDOWS,
        windows,
        queries,
        query_descriptors,
    }
}

/// Descriptors of DIM values.
fn data() -> TrainingData {
    dataset("test/vlad/1x1/bilinear", vec![DIM], 0.9, 21)
}

fn init(data: &TrainingData) -> LinearHead {
    LinearHead::from_table(&init_table(data), &Device::Cpu).unwrap()
}

fn init_table(data: &TrainingData) -> Whitening {
    let (mean, projection) = fit_pca(&data.windows, DIM, 8, 1.0).unwrap();
    let info = WhiteningInfo { input: data.encoder.0.clone(), fitted_with: "test".into() };
    Whitening::from_bytes(&Whitening::to_bytes(&mean, &projection, &info).unwrap()).unwrap()
}

#[test]
fn training_lowers_the_loss_writes_checkpoints_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = data();
    let init = init(&data);
    let options = TrainOptions {
        out: dir.path().to_path_buf(),
        epochs: 6,
        learning_rate: 1e-2,
        batch: 4,
        negatives: 3,
        val_fraction: 0.25,
        mining_panoramas: PANORAMAS,
        patience: 100,
        seed: 3,
        ..Default::default()
    };
    let summary = train(&data, &init, &options).unwrap();
    assert_eq!(summary.state.epoch, 6);
    assert_eq!(summary.val_panoramas, 3, "25 % of 12 places, each panorama its own place");
    assert_eq!((summary.train_queries, summary.val_queries), (27, 9));
    let log = curves::read(&dir.path().join("log.csv")).unwrap();
    assert_eq!(log.iter().map(|r| r.epoch).collect::<Vec<_>>(), (0..=6).collect::<Vec<_>>());
    assert!(log[6].loss < log[0].loss, "loss {} -> {}", log[0].loss, log[6].loss);
    assert!(std::fs::read_to_string(dir.path().join("curves.svg")).unwrap().contains("<polyline"));
    let best = Whitening::from_bytes(&std::fs::read(&summary.best).unwrap()).unwrap();
    assert_eq!((best.in_dim, best.out_dim, best.info.input.as_str()), (DIM, 8, data.encoder.0.as_str()));
    assert!(best.info.fitted_with.contains(&format!("epoch {}", summary.state.best_epoch)));
    let chosen = log.iter().find(|r| r.epoch == summary.state.best_epoch).unwrap();
    assert!(log.iter().all(|r| (r.val_r5, r.val_r1) <= (chosen.val_r5, chosen.val_r1)), "best is the best epoch");

    let resumed = train(&data, &init, &TrainOptions { epochs: 8, resume: true, ..options.clone() }).unwrap();
    assert_eq!(resumed.state.epoch, 8);
    let log = curves::read(&dir.path().join("log.csv")).unwrap();
    assert_eq!(log.iter().map(|r| r.epoch).collect::<Vec<_>>(), (0..=8).collect::<Vec<_>>(), "the log continues");
}

#[test]
fn bad_options_and_mismatched_tables_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = data();
    let options = TrainOptions { out: dir.path().to_path_buf(), ..Default::default() };
    let mut other = init_table(&data);
    other.info.input = "another/encoder/1x1/bilinear".into();
    let other = LinearHead::from_table(&other, &Device::Cpu).unwrap();
    let err = train(&data, &other, &options).err().unwrap().to_string();
    assert!(err.contains("initial table"), "{err}");
    let err =
        train(&data, &init(&data), &TrainOptions { val_fraction: 1.0, ..options.clone() }).err().unwrap().to_string();
    assert!(err.contains("--val-fraction"), "{err}");
    // A run of an 8-d head cannot be resumed as a 6-d one.
    train(
        &data,
        &init(&data),
        &TrainOptions { epochs: 1, mining_panoramas: PANORAMAS, negatives: 3, ..options.clone() },
    )
    .unwrap();
    let (mean, projection) = fit_pca(&data.windows, DIM, 6, 1.0).unwrap();
    let info = WhiteningInfo { input: data.encoder.0.clone(), fitted_with: "test".into() };
    let narrower = Whitening::from_bytes(&Whitening::to_bytes(&mean, &projection, &info).unwrap()).unwrap();
    let narrower = LinearHead::from_table(&narrower, &Device::Cpu).unwrap();
    let resume = TrainOptions { epochs: 2, resume: true, mining_panoramas: PANORAMAS, negatives: 3, ..options };
    let err = train(&data, &narrower, &resume).err().unwrap().to_string();
    assert!(err.contains("--resume"), "{err}");
}

const TOKENS: usize = 6;

/// Patch features: TOKENS positions of DIM channels a window.
fn patch_data() -> TrainingData {
    dataset("dinov2-s14.b7v/vlad4-00000000/84x56/bilinear", vec![TOKENS, DIM], 1.2, 5)
}

#[test]
fn netvlad_training_lowers_the_loss_and_its_best_layer_loads_as_a_table() {
    let dir = tempfile::tempdir().unwrap();
    let patches = patch_data();
    let centres = spherical_kmeans(&patches.windows, DIM, 4, 20, 1).unwrap();
    let info = VocabularyInfo { readout: "dinov2-s14.b7v".into(), fitted_with: "test".into() };
    let vocab = Vocabulary { k: 4, dim: DIM, centres, info, hash: TableHash(0) };
    let start = NetVlad::from_vocabulary(&vocab, 5.0, "test".into()).unwrap();
    let layer = NetVladLayer::from_table(&start, &Device::Cpu).unwrap();
    let options = TrainOptions {
        out: dir.path().to_path_buf(),
        epochs: 5,
        learning_rate: 2e-2,
        batch: 4,
        negatives: 3,
        val_fraction: 0.25,
        mining_panoramas: PANORAMAS,
        patience: 100,
        seed: 3,
        ..Default::default()
    };
    let summary = train(&patches, &layer, &options).unwrap();
    let log = curves::read(&dir.path().join("log.csv")).unwrap();
    assert_eq!(log.len(), 6);
    assert!(log[5].loss < log[0].loss, "loss {} -> {}", log[0].loss, log[5].loss);
    let best = NetVlad::from_bytes(&std::fs::read(&summary.best).unwrap()).unwrap();
    assert_eq!((best.k, best.dim, best.info.readout.as_str()), (4, DIM, "dinov2-s14.b7v"));
    assert!(best.info.fitted_with.contains("--trainable netvlad"), "{}", best.info.fitted_with);
    let last = NetVlad::from_bytes(&std::fs::read(dir.path().join("last.safetensors")).unwrap()).unwrap();
    assert_ne!(last.centres, start.centres, "the centres moved");
    assert_ne!(last.weight, start.weight, "the assignment moved");
    let untrained = NetVlad::from_bytes(&std::fs::read(dir.path().join("start.safetensors")).unwrap()).unwrap();
    assert_eq!((untrained.centres, untrained.bias), (start.centres, start.bias), "start.safetensors is the start");
    // A head cannot train on patch features, nor the layer on another readout's.
    let head = init(&data());
    assert!(train(&patches, &head, &options).err().unwrap().to_string().contains("initial table"));
    let other = TrainingData { encoder: EncoderId("dinov2-s14.b8v/vlad4-00000000/84x56/bilinear".into()), ..patches };
    assert!(train(&other, &layer, &options).err().unwrap().to_string().contains("NetVLAD"));
}
