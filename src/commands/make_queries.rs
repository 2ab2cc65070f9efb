//! `panoloc make-queries`: render query photos from panoramas by a protocol, with ground truth.

use std::path::PathBuf;

use clap::Args;
use panoloc::eval::DEFAULT_POSITIVE_DIST_M;
use panoloc::eval::queries::Protocol;
use panoloc::eval::query_set::{self, QuerySetOptions};
use panoloc::indexer;

#[derive(Args)]
pub struct MakeQueriesArgs {
    /// Panorama inputs, as for `panoloc index` (a folder, a manifest CSV, files).
    #[arg(long = "panoramas", required = true, num_args = 1..)]
    panoramas: Vec<PathBuf>,
    /// Folder for the photos and queries.csv.
    #[arg(long)]
    out: PathBuf,
    /// Seed of every draw: the same seed gives the same files.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Queries per panorama (per eligible panorama for `neighbour`).
    #[arg(long, default_value_t = 2)]
    per_panorama: usize,
    /// Use only the first N panoramas.
    #[arg(long)]
    limit: Option<usize>,
    /// `synthetic` (the protocol of ../shared/data/README.md), `hard` (phone-like FoV, tilt,
    /// colour, blur and occluders) or `neighbour` (views of a geotagged panorama that is excluded
    /// from the ranking; the other panoramas within 25 m are the positives).
    #[arg(long, default_value_t = Protocol::Synthetic)]
    protocol: Protocol,
    /// `neighbour`: the radius within which another panorama is a positive.
    #[arg(long, default_value_t = DEFAULT_POSITIVE_DIST_M)]
    neighbour_radius: f64,
}

pub fn run(args: MakeQueriesArgs) -> anyhow::Result<()> {
    let mut sources = indexer::discover(&args.panoramas, None)?;
    if let Some(limit) = args.limit {
        sources.truncate(limit);
    }
    let options = QuerySetOptions {
        protocol: args.protocol,
        seed: args.seed,
        per_panorama: args.per_panorama,
        neighbour_radius_m: args.neighbour_radius,
    };
    let summary = query_set::write_query_set_shown(&sources, &options, &args.out, true)?;
    if let Some(n) = summary.neighbour {
        eprintln!(
            "neighbour: {} of {} panoramas have another within {} m; skipped {} without GPS, {} without a \
             neighbour, {} without an external id",
            n.eligible,
            sources.len(),
            args.neighbour_radius,
            n.without_gps,
            n.without_neighbour,
            n.without_external_id
        );
    }
    eprintln!("wrote {} queries and {}", summary.queries, summary.csv.display());
    Ok(())
}
