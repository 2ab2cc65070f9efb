//! `panoloc make-queries`: render synthetic query photos from panoramas, with ground truth.

use std::fs;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use panoloc::encoder::preprocess;
use panoloc::eval::queries::{QueryParams, Rng, render_query};
use panoloc::indexer;
use rayon::prelude::*;

#[derive(Args)]
pub struct MakeQueriesArgs {
    /// Panorama inputs, as for `panoloc index` (a folder, a manifest CSV, files).
    #[arg(long = "panoramas", required = true, num_args = 1..)]
    panoramas: Vec<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 2)]
    per_panorama: usize,
    /// Use only the first N panoramas.
    #[arg(long)]
    limit: Option<usize>,
}

pub fn run(args: MakeQueriesArgs) -> anyhow::Result<()> {
    let mut sources = indexer::discover(&args.panoramas, None)?;
    if let Some(limit) = args.limit {
        sources.truncate(limit);
    }
    if sources.is_empty() {
        bail!("no panoramas found");
    }
    fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // Draw every query's parameters up front, in order, so the set depends only on the seed.
    let mut rng = Rng::new(args.seed);
    let jobs: Vec<(usize, usize, QueryParams)> = (0..sources.len())
        .flat_map(|i| (0..args.per_panorama).map(move |k| (i, k)))
        .map(|(i, k)| (i, k, QueryParams::draw(&mut rng)))
        .collect();
    let unmatched = sources.iter().filter(|s| s.meta.external_id.is_none() && s.meta.position.is_none()).count();
    if unmatched > 0 {
        tracing::warn!(unmatched, "panoramas without external_id or GPS: their queries will have no ground truth");
    }
    let rows: Vec<Vec<String>> = jobs
        .par_chunks(args.per_panorama.max(1))
        .map(|chunk| -> anyhow::Result<Vec<Vec<String>>> {
            let source = &sources[chunk[0].0];
            let pano = preprocess::open_image(&source.path, preprocess::DEFAULT_MAX_PIXELS)?;
            chunk
                .iter()
                .map(|(i, k, q)| {
                    let name = format!("q{i:05}_{k}.jpg");
                    fs::write(args.out.join(&name), render_query(&pano, q)?)?;
                    let (lat, lon) = source.meta.position.map(|(a, b)| (a.to_string(), b.to_string())).unzip();
                    Ok(vec![
                        name,
                        source.meta.external_id.clone().unwrap_or_default(),
                        lat.unwrap_or_default(),
                        lon.unwrap_or_default(),
                        format!("{:.3}", q.yaw_deg),
                        format!("{:.3}", q.pitch_deg),
                        format!("{:.3}", q.roll_deg),
                        format!("{:.3}", q.hfov_deg),
                        q.width.to_string(),
                        q.height.to_string(),
                    ])
                })
                .collect()
        })
        .collect::<anyhow::Result<Vec<_>>>()?
        .concat();
    let path = args.out.join("queries.csv");
    let mut csv = csv::Writer::from_path(&path)?;
    csv.write_record([
        "file",
        "external_id",
        "lat",
        "lon",
        "yaw_deg",
        "pitch_deg",
        "roll_deg",
        "hfov_deg",
        "width",
        "height",
    ])?;
    for row in &rows {
        csv.write_record(row)?;
    }
    csv.flush()?;
    eprintln!("wrote {} queries and {}", rows.len(), path.display());
    Ok(())
}
