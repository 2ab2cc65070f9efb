//! `panoloc::train` end to end on hand-made descriptors: the loss falls, the checkpoints and the
//! log are written, the best head loads as a table, and `--resume` continues the same run.

use panoloc::encoder::EncoderId;
use panoloc::encoder::whiten::{Whitening, WhiteningInfo, fit_pca};
use panoloc::eval::QueryTruth;
use panoloc::rng::Rng;
use panoloc::train::data::TrainingData;
use panoloc::train::mining::PanoramaPlace;
use panoloc::train::{TrainOptions, curves, train};

const DIM: usize = 16;
const WINDOWS: usize = 4;
const PANORAMAS: usize = 12;

/// Panoramas 1 km apart with random windows, and three noisy views of windows of each.
fn data() -> TrainingData {
    let mut rng = Rng::new(21);
    let mut gauss = |n: usize, s: f64| (0..n).map(|_| (rng.gaussian() * s) as f32).collect::<Vec<f32>>();
    let windows = gauss(PANORAMAS * WINDOWS * DIM, 1.0);
    let places: Vec<PanoramaPlace> = (0..PANORAMAS)
        .map(|i| PanoramaPlace { external_id: Some(format!("p{i}")), position: Some((48.0 + i as f64 * 0.01, 7.0)) })
        .collect();
    let mut queries = Vec::new();
    let mut query_descriptors = Vec::new();
    for (p, place) in places.iter().enumerate() {
        for view in 0..3 {
            let window = &windows[(p * WINDOWS + view % WINDOWS) * DIM..][..DIM];
            let noise = gauss(DIM, 0.9);
            query_descriptors.extend(window.iter().zip(&noise).map(|(w, n)| w + n));
            queries.push(QueryTruth {
                file: format!("q{p}_{view}.jpg").into(),
                external_ids: vec![place.external_id.clone().unwrap()],
                position: place.position,
                ..Default::default()
            });
        }
    }
    TrainingData {
        encoder: EncoderId("test/vlad/1x1/bilinear".into()),
        dim: DIM,
        places,
        windows_per_panorama: WINDOWS,
        windows,
        queries,
        query_descriptors,
    }
}

fn init(data: &TrainingData) -> Whitening {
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
    let mut other = init(&data);
    other.info.input = "another/encoder/1x1/bilinear".into();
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
    let resume = TrainOptions { epochs: 2, resume: true, mining_panoramas: PANORAMAS, negatives: 3, ..options };
    let err = train(&data, &narrower, &resume).err().unwrap().to_string();
    assert!(err.contains("--resume"), "{err}");
}
