//! A hit's confidence rests on its margin over the best candidate at another place: the same first
//! hit keeps it whatever `top_n` is, and a neighbour of the same street does not lower it.

use panoloc::encoder::Descriptor;
use panoloc::eval::synthetic;
use panoloc::gallery::{Access, Dtype, Gallery, IndexedPanorama, PanoramaMeta};
use panoloc::search::{self, SearchParams};

/// A 4-d unit vector whose cosine with the query `[1, 0, 0, 0]` is `score`.
fn scoring(score: f32) -> Vec<f32> {
    vec![score, (1.0 - score * score).sqrt(), 0.0, 0.0]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_margin_is_over_another_place_whatever_top_n_is() {
    let dir = tempfile::tempdir().unwrap();
    let config = synthetic::gallery_config(4, Dtype::F32);
    let gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
    let plan = config.windows.plan(2048, 1024).unwrap();
    // (name, lat, best window's score): B stands 9 m from A, C 1.1 km away, D farther still.
    let places = [("a", 48.0, 0.95), ("b", 48.000081, 0.90), ("c", 48.01, 0.80), ("d", 48.5, 0.50)];
    let descriptors: Vec<Vec<Vec<f32>>> = places
        .iter()
        .map(|&(_, _, score)| {
            let mut windows = vec![vec![0.0, 0.0, 0.0, 1.0]; plan.len()];
            windows[3] = scoring(score);
            windows
        })
        .collect();
    let bytes: Vec<Vec<u8>> = places.iter().map(|p| p.0.as_bytes().to_vec()).collect();
    let batch = places
        .iter()
        .zip(&descriptors)
        .zip(&bytes)
        .map(|((&(name, lat, _), descriptors), bytes)| IndexedPanorama {
            meta: PanoramaMeta { external_id: Some(name.into()), position: Some((lat, 2.0)), ..Default::default() },
            width: 2048,
            height: 1024,
            image_bytes: bytes,
            image_extension: "bin",
            image_sha256: panoloc::sha256::hex(&bytes[..]).unwrap(),
            windows: &plan,
            descriptors,
            reserved_id: None,
            local_features: None,
        })
        .collect();
    for outcome in gallery.add_many(batch).await.unwrap() {
        outcome.unwrap();
    }
    let snapshot = gallery.snapshot();
    let query = Descriptor { encoder: config.encoder.clone(), values: vec![1.0, 0.0, 0.0, 0.0] };
    let search = |top_n| search::search(&snapshot, &query, &SearchParams { top_n, ..Default::default() }).unwrap().0;
    let five = search(5);
    let names: Vec<_> = five.iter().map(|h| h.panorama.external_id.clone().unwrap()).collect();
    assert_eq!(names, ["a", "b", "c", "d"]);
    let margins: Vec<f32> = five.iter().map(|h| h.margin).collect();
    // A's and B's margins are over C (B is A's neighbour, not a rival); C's and D's over A.
    for (got, want) in margins.iter().zip([0.95 - 0.80, 0.90 - 0.80, 0.80 - 0.95, 0.50 - 0.95]) {
        assert!((got - want).abs() < 1e-5, "margins {margins:?}");
    }
    let one = search(1);
    assert_eq!(one.len(), 1);
    assert_eq!((one[0].panorama.id, one[0].margin), (five[0].panorama.id, five[0].margin), "top_n 1 and 5 agree");
}
