//! The `panoloc` command line: one subcommand per job, each a thin layer over the library.

mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "panoloc", version, about = "Localize a photo against geotagged 360° panoramas (PanoVPR).")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Manage pretrained model weights.
    Models {
        #[command(subcommand)]
        command: commands::models::ModelsCommand,
    },
    /// Encode images into descriptors and print (json) or write (npy) them.
    Embed(commands::embed::EmbedArgs),
    /// Add panoramas to a gallery, creating it if needed.
    Index(commands::index::IndexArgs),
    /// Find the panoramas (and windows) that match photos.
    Localize(commands::localize::LocalizeArgs),
    /// Inspect and maintain a gallery.
    Gallery {
        #[command(subcommand)]
        command: commands::gallery::GalleryCommand,
    },
    /// Render synthetic query photos (with ground truth) from panoramas.
    MakeQueries(commands::make_queries::MakeQueriesArgs),
    /// Recall@N of a gallery on a set of queries.
    Eval(commands::eval::EvalArgs),
    /// Fit (or check) the confidence calibration on held-out queries.
    Calibrate(commands::calibrate::CalibrateArgs),
    /// Serve the HTTP API and the web page over a gallery.
    Serve(commands::serve::ServeArgs),
    /// Ask a running server's /healthz (exit 0 when healthy): the Docker image's HEALTHCHECK.
    Health(commands::health::HealthArgs),
    /// Benchmarks that print figures.
    Bench {
        #[command(subcommand)]
        command: commands::bench::BenchCommand,
    },
    /// Fetch the models and the demo panoramas, then encode sample photos.
    Demo(commands::demo::DemoArgs),
    /// Train a linear head with PanoVPR's window triplet loss (use the training split).
    Train(commands::train::TrainArgs),
    /// Fit the VLAD vocabularies that encoder ids pin by hash.
    Vocab {
        #[command(subcommand)]
        command: commands::vocab::VocabCommand,
    },
}

fn main() -> ExitCode {
    init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Models { command } => commands::models::run(command),
        Command::Embed(args) => commands::embed::run(args),
        Command::Index(args) => commands::index::run(args),
        Command::Localize(args) => commands::localize::run(args),
        Command::Gallery { command } => commands::gallery::run(command),
        Command::MakeQueries(args) => commands::make_queries::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Health(args) => commands::health::run(args),
        Command::Calibrate(args) => commands::calibrate::run(args),
        Command::Bench { command } => commands::bench::run(command),
        Command::Demo(args) => commands::demo::run(args),
        Command::Vocab { command } => commands::vocab::run(command),
        Command::Train(args) => commands::train::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

/// Logs go to stderr, so stdout stays machine-readable; `PANOLOC_LOG` sets the filter and
/// `PANOLOC_LOG_FORMAT=json` makes them one JSON object per line.
fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("PANOLOC_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if std::env::var("PANOLOC_LOG_FORMAT").is_ok_and(|f| f.eq_ignore_ascii_case("json")) {
        builder.json().init();
    } else {
        builder.init();
    }
}
