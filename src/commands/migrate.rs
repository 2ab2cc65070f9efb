//! `panoloc gallery migrate --from SRC --to DST`: copies a gallery between a directory and a
//! PostgreSQL + pgvector database, either way (the library's [`panoloc::migrate`] does the work).

use clap::Args;
use panoloc::migrate::{self, Location};

#[derive(Args)]
pub struct MigrateArgs {
    /// The gallery to copy: a gallery directory, or a postgres:// URL.
    #[arg(long)]
    from: String,
    /// Where to copy it: the other kind of store. A directory that does not exist yet (or is
    /// empty), or the URL of a database that holds no gallery.
    #[arg(long)]
    to: String,
    /// Panoramas read and written per batch (default: about 256 MB of descriptors, 256 at most).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    batch: Option<u64>,
}

pub async fn run(args: MigrateArgs) -> anyhow::Result<()> {
    let (from, to) = (Location::parse(&args.from), Location::parse(&args.to));
    let report = migrate::migrate(&from, &to, args.batch).await?;
    eprintln!(
        "migrated {} panoramas ({} windows, {} with local features) from {} to {} in {:.1} s",
        report.panoramas, report.windows, report.local_features, report.from, report.to, report.seconds
    );
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
