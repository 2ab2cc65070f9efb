//! The gallery's file readers, reachable by the fuzz targets (`crate::fuzzing`), which live outside it.

use std::path::Path;

use super::ann::{AnnIndex, AnnParams};
use super::catalog::SegmentRow;
use super::segment::{Dtype, Segment, SegmentWriter};
use crate::encoder::EncoderId;

/// A graph reader over a damaged copy of a seed's files.
pub type GraphCheck = Box<dyn Fn(&[u8]) -> anyhow::Result<usize>>;

fn encoder() -> EncoderId {
    EncoderId("mobilenetv2/mean/224x224/bilinear".into())
}

fn rows(n: usize, dim: usize) -> Vec<Vec<f32>> {
    (0..n)
        .map(|i| {
            let v: Vec<f32> = (0..dim).map(|j| ((i * 31 + j * 17) % 23) as f32 - 11.0).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.into_iter().map(|x| x / norm).collect()
        })
        .collect()
}

/// Valid segments (f32 and f16) as bytes.
pub fn segment_seeds(dir: &Path) -> Vec<Vec<u8>> {
    [Dtype::F32, Dtype::F16]
        .into_iter()
        .map(|dtype| {
            let path = dir.join(format!("seed-{dtype:?}.seg"));
            let mut writer = SegmentWriter::create(&path, &encoder(), 8, dtype).unwrap();
            rows(6, 8).iter().for_each(|r| writer.push(r).unwrap());
            std::fs::read(writer.finish().unwrap()).unwrap()
        })
        .collect()
}

/// Opens a segment as start-up does and reads every row of it.
pub fn read_segment(path: &Path) -> anyhow::Result<usize> {
    let segment = Segment::open(path)?;
    let query = vec![0.25f32; segment.dim()];
    for row in 0..segment.len() {
        let _ = (segment.row(row), segment.dot(row, &query));
    }
    Ok(segment.len())
}

/// A valid segment with its graph, as seeds (the graph file's bytes), and the start-up reader
/// over a damaged copy of them: the segment row's checksums are the intact ones.
pub fn graph_seeds(dir: &Path) -> (Vec<Vec<u8>>, GraphCheck) {
    graph_target(dir, true)
}

/// As [`graph_seeds`], but the reader is the graph parser alone, without the checksum in front.
pub fn raw_graph_seeds(dir: &Path) -> (Vec<Vec<u8>>, GraphCheck) {
    graph_target(dir, false)
}

fn graph_target(dir: &Path, verified: bool) -> (Vec<Vec<u8>>, GraphCheck) {
    let data = rows(24, 8);
    let seg = dir.join("segments/seg-000001.seg");
    std::fs::create_dir_all(seg.parent().unwrap()).unwrap();
    let mut writer = SegmentWriter::create(&seg, &encoder(), 8, Dtype::F32).unwrap();
    data.iter().for_each(|r| writer.push(r).unwrap());
    writer.finish().unwrap();
    let refs: Vec<&[f32]> = data.iter().map(Vec::as_slice).collect();
    let ann_dir = dir.join("segments/seg-000001.ann");
    // On one thread, so the insertion order and hence the dump's bytes are the same in every process.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| AnnIndex::build(&refs, AnnParams::default())).unwrap().dump(&ann_dir).unwrap();
    let row = SegmentRow {
        id: 1,
        file: "segments/seg-000001.seg".into(),
        ann_dir: Some("segments/seg-000001.ann".into()),
        row_count: 24,
        file_sha256: Some(super::checksum::of_file(&seg).unwrap()),
        ann_sha256: Some(AnnIndex::checksum(&ann_dir).unwrap()),
    };
    let seed = std::fs::read(ann_dir.join("graph.flat")).unwrap();
    let dir = dir.to_path_buf();
    let check = move |bytes: &[u8]| -> anyhow::Result<usize> {
        if !verified {
            return super::graph::read_for_fuzzing(bytes);
        }
        std::fs::write(ann_dir.join("graph.flat"), bytes)?;
        match super::repair::check_segment(&dir, &row, &encoder()) {
            Ok((_, ann)) => Ok(ann.map(|a| a.len()).unwrap_or(0)),
            Err(damage) => Err(damage.error(&dir)),
        }
    };
    (vec![seed], Box::new(check))
}
