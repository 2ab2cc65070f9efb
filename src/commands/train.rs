//! `panoloc train --panoramas INPUT... --out run/`: trains a linear head, a NetVLAD layer, GeM's
//! exponent or DINOv2's last blocks with PanoVPR's window triplet loss (see `panoloc::train`);
//! `--head run/best.safetensors` then uses it everywhere.

use std::path::PathBuf;

use anyhow::{Context, bail};
use candle_core::Device;
use clap::Args;
use panoloc::encoder::netvlad::{self, NetVlad};
use panoloc::encoder::trained::GemExponent;
use panoloc::encoder::tuned::TunedBlocks;
use panoloc::encoder::vlad::Vocabulary;
use panoloc::encoder::whiten::{self, Whitening, WhiteningInfo};
use panoloc::encoder::{Aggregator, Encoder};
use panoloc::eval::queries::Protocol;
use panoloc::eval::query_set::QuerySetOptions;
use panoloc::indexer;
use panoloc::rng::Rng;
use panoloc::train::blocks::{Aggregation, LastBlocks};
use panoloc::train::data::{self, Cached, QueryInput, TrainingData};
use panoloc::train::gem::GemLayer;
use panoloc::train::head::LinearHead;
use panoloc::train::netvlad::NetVladLayer;
use panoloc::train::{self, Model, TrainOptions};
use panoloc::weights;

use super::embed::EncoderArgs;
use super::gallery_args::WindowArgs;

/// What learns.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Trainable {
    /// A linear projection + L2 after the frozen aggregator, initialised from a PCA-whitening.
    Head,
    /// A NetVLAD layer in place of VLAD (its centres and soft assignment), initialised from the
    /// VLAD vocabulary the encoder flags name.
    Netvlad,
    /// GeM's exponent p, starting from the encoder flags' GeM (`--aggregator gem`: p = 3).
    Gem,
    /// DINOv2's last K blocks of the readout (`last-k-blocks K`; `all`, None: every block the
    /// readout runs and the embedding before them), under the frozen VLAD or NetVLAD.
    LastBlocks(Option<usize>),
}

impl Trainable {
    /// `--trainable`'s one or two words.
    fn parse(words: &[String]) -> anyhow::Result<Self> {
        let words: Vec<&str> = words.iter().map(String::as_str).collect();
        Ok(match words[..] {
            ["head"] => Self::Head,
            ["netvlad"] => Self::Netvlad,
            ["gem"] => Self::Gem,
            ["all"] => Self::LastBlocks(None),
            ["last-k-blocks", k] => match k.parse() {
                Ok(k) if k > 0 => Self::LastBlocks(Some(k)),
                _ => bail!("--trainable last-k-blocks K needs a block count of at least 1, got {k:?}"),
            },
            ["last-k-blocks"] => bail!("--trainable last-k-blocks needs K, e.g. --trainable last-k-blocks 2"),
            _ => bail!("--trainable takes head, netvlad, gem, last-k-blocks K or all, got {:?}", words.join(" ")),
        })
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// Training panoramas: a manifest CSV, folders or Pitts250k-P2E `database_pano_clean` (as
    /// `index` reads them). Use the training split only.
    #[arg(long, required = true, num_args = 1..)]
    panoramas: Vec<PathBuf>,
    /// Where checkpoints (last/best.safetensors), state.json, log.csv and curves.svg go.
    #[arg(long)]
    out: PathBuf,
    /// Real training photos: query CSVs or Pitts250k-P2E `queries_split` folders with coordinates.
    #[arg(long, num_args = 1..)]
    queries: Vec<PathBuf>,
    /// Render K views per panorama with the `hard` protocol's augmentations (once, kept in the cache).
    #[arg(long, default_value_t = 0)]
    synthetic_queries: usize,
    /// Render K views per panorama that has a geotagged neighbour; its positives are the
    /// neighbours, the panorama itself excluded.
    #[arg(long, default_value_t = 0)]
    neighbour_queries: usize,
    /// How near a neighbour must be for a `--neighbour-queries` view to name it as a positive
    /// (m); default: --train-positive-dist.
    #[arg(long)]
    neighbour_radius: Option<f64>,
    /// Seed of the rendered training views (the dev protocols use 1-4: keep clear of them).
    #[arg(long, default_value_t = 14)]
    query_seed: u64,
    /// What learns: head, netvlad, gem, `last-k-blocks K` (DINOv2's last K blocks of the readout)
    /// or all (every block the readout runs).
    #[arg(long, num_args = 1..=2, value_names = ["MODE", "K"], default_values_t = ["head".to_string()])]
    trainable: Vec<String>,
    /// The table training starts from. A head: a whitening of the encoder's output (`vocab
    /// whiten`) or an earlier head; without it, a PCA-whitening is fitted on a sample of training
    /// windows. NetVLAD: an earlier layer; without it, the VLAD vocabulary with NetVLAD's α. GeM:
    /// an earlier exponent; without it, the --aggregator's. Blocks: earlier fine-tuned blocks of
    /// the same count; without it, the pinned weights.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Without --init: the head's output dimensions.
    #[arg(long, default_value_t = 512)]
    dims: usize,
    /// Without --init: the training windows sampled for the head's PCA or NetVLAD's α.
    #[arg(long, default_value_t = 800)]
    init_samples: usize,
    /// Without --init, NetVLAD's start: how many times its nearest centre outweighs the second,
    /// on average over the sampled patches (100, as NetVLAD's authors start; larger is nearer hard VLAD).
    #[arg(long, default_value_t = 100.0)]
    init_ratio: f32,
    #[arg(long, default_value_t = 30)]
    epochs: usize,
    /// Adam's learning rate; default 1e-3 for a head and for NetVLAD (1e-4 barely moved either in an
    /// epoch on the odd split; see docs/RESULTS.md "Training (issue 14)"), 1e-2 for GeM's exponent,
    /// 1e-5 for backbone blocks.
    #[arg(long)]
    lr: Option<f64>,
    /// Queries per step; default 64 (a batch of 64 shares most of its panoramas, so an epoch costs
    /// about a third of what batches of 16 cost), 8 for blocks, whose graph holds every token's
    /// activations.
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long, default_value_t = train::loss::DEFAULT_MARGIN)]
    margin: f64,
    /// Hard negatives per query.
    #[arg(long, default_value_t = 10)]
    negatives: usize,
    /// A panorama within this distance (m) of a query, or named by it, may be its positive.
    #[arg(long, default_value_t = 10.0)]
    train_positive_dist: f64,
    /// Negatives lie farther than this (m), or at an unknown distance.
    #[arg(long, default_value_t = 25.0)]
    train_negative_dist: f64,
    /// The share of panoramas held out for validation, by whole places.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Queries and panoramas sampled by each cache refresh (partial mining).
    #[arg(long, default_value_t = 1000)]
    mining_queries: usize,
    #[arg(long, default_value_t = 200)]
    mining_panoramas: usize,
    /// Epochs without a better validation R@5 before stopping.
    #[arg(long, default_value_t = 5)]
    patience: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Where the encoded windows and queries are cached; default OUT/cache.
    #[arg(long)]
    cache: Option<PathBuf>,
    #[command(flatten)]
    encoder: EncoderArgs,
    #[command(flatten)]
    windows: WindowArgs,
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let trainable = Trainable::parse(&args.trainable)?;
    let config = args.encoder.config()?;
    if config.whiten.is_some() || config.tuned.is_some() {
        bail!("training runs on the aggregator's output: leave --whiten/--head out and give the start as --init");
    }
    let last_blocks = match trainable {
        Trainable::LastBlocks(k) => {
            // Refused here, before the cache is built, rather than after.
            let aggregation = Aggregation::resolve(&config)?;
            let weights = weights::var_builder(config.model, &Device::Cpu)?;
            Some(match k {
                Some(k) => LastBlocks::new(weights, &config, k, &aggregation)?,
                None => LastBlocks::whole(weights, &config, &aggregation)?,
            })
        }
        _ => None,
    };
    match (trainable, config.aggregator) {
        (Trainable::Head | Trainable::LastBlocks(_), _)
        | (Trainable::Netvlad, Aggregator::Vlad { .. })
        | (Trainable::Gem, Aggregator::Gem { .. }) => {}
        (Trainable::Netvlad, other) => {
            bail!("--trainable netvlad starts from VLAD's vocabulary; the encoder's aggregator is {}", other.id())
        }
        (Trainable::Gem, other) => {
            bail!("--trainable gem learns GeM's exponent; give --aggregator gem (the encoder's is {})", other.id())
        }
    }
    let windows = args.windows.gallery_config(&config)?.windows;
    let sources = indexer::discover(&args.panoramas, None)?;
    if sources.is_empty() {
        bail!("no panoramas found in {:?}", args.panoramas);
    }
    let mut inputs: Vec<QueryInput> = args.queries.iter().cloned().map(QueryInput::Listed).collect();
    let rendered = |protocol, per_panorama| QuerySetOptions {
        protocol,
        seed: args.query_seed,
        per_panorama,
        ..Default::default()
    };
    if args.synthetic_queries > 0 {
        inputs.push(QueryInput::Rendered(rendered(Protocol::Hard, args.synthetic_queries)));
    }
    if args.neighbour_queries > 0 {
        // The neighbours a view names are its positives, so they are chosen by the training radius.
        let options = QuerySetOptions {
            neighbour_radius_m: args.neighbour_radius.unwrap_or(args.train_positive_dist),
            ..rendered(Protocol::Neighbour, args.neighbour_queries)
        };
        inputs.push(QueryInput::Rendered(options));
    }
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
    let cache = args.cache.clone().unwrap_or_else(|| args.out.join("cache"));
    let cached = match (trainable, &last_blocks) {
        (Trainable::Head, _) => Cached::Descriptors,
        (Trainable::Netvlad | Trainable::Gem, _) => Cached::Patches,
        (Trainable::LastBlocks(_), Some(model)) => model.cached(),
        (Trainable::LastBlocks(_), None) => unreachable!("built above"),
    };
    let started = std::time::Instant::now();
    let data = data::prepare(&encoder, &windows, &sources, &inputs, cached, &cache, true)?;
    eprintln!(
        "{} panoramas x {} windows and {} queries ready in {:.0} s",
        data.places.len(),
        data.windows_per_panorama,
        data.queries.len(),
        started.elapsed().as_secs_f64()
    );
    let init = match &args.init {
        Some(path) => Some(std::fs::read(path).with_context(|| format!("reading {}", path.display()))?),
        None => None,
    };
    let model: Box<dyn Model> = match (trainable, config.aggregator) {
        (Trainable::Head, _) => {
            let table = match &init {
                Some(bytes) => Whitening::from_bytes(bytes).context("reading --init")?,
                None => fit_init(&data, args.dims, args.init_samples, args.seed)?,
            };
            Box::new(LinearHead::from_table(&table, &Device::Cpu)?)
        }
        (Trainable::Netvlad, Aggregator::Vlad { vocab, .. }) => {
            let table = match &init {
                Some(bytes) => NetVlad::from_bytes(bytes).context("reading --init")?,
                None => {
                    let vocabulary = Vocabulary::resolve(vocab)?;
                    netvlad_start(&data, &vocabulary, args.init_samples, args.init_ratio, args.seed)?
                }
            };
            Box::new(NetVladLayer::from_table(&table, &Device::Cpu)?)
        }
        (Trainable::Gem, Aggregator::Gem { p }) => {
            let p = match &init {
                Some(bytes) => GemExponent::from_bytes(bytes).context("reading --init")?.p,
                None => p,
            };
            Box::new(GemLayer::new(p, config.readout(), &Device::Cpu)?)
        }
        (Trainable::LastBlocks(_), _) => {
            let model = last_blocks.expect("built above");
            if let Some(bytes) = &init {
                // The same readout, block count and tensors, or refused.
                model.load(bytes).context("reading --init")?;
            }
            Box::new(model)
        }
        _ => unreachable!("checked above"),
    };
    let learning_rate = args.lr.unwrap_or(match trainable {
        Trainable::Head | Trainable::Netvlad => 1e-3,
        Trainable::Gem => 1e-2,
        Trainable::LastBlocks(_) => 1e-5,
    });
    let batch = args.batch.unwrap_or(match trainable {
        Trainable::LastBlocks(_) => 8,
        _ => 64,
    });
    let options = TrainOptions {
        out: args.out.clone(),
        epochs: args.epochs,
        learning_rate,
        batch,
        margin: args.margin,
        negatives: args.negatives,
        positive_dist_m: args.train_positive_dist,
        negative_dist_m: args.train_negative_dist,
        val_fraction: args.val_fraction,
        mining_queries: args.mining_queries,
        mining_panoramas: args.mining_panoramas,
        patience: args.patience,
        seed: args.seed,
        resume: args.resume,
        progress: true,
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let summary = train::train(&data, model.as_ref(), &options)?;
    let best = std::fs::read(&summary.best)?;
    eprintln!(
        "trained {} epochs in {:.0} s on {} queries of {} panoramas ({} validation queries of {} held-out panoramas, \
         {} queries without a positive skipped)",
        summary.state.epoch,
        started.elapsed().as_secs_f64(),
        summary.train_queries,
        summary.train_panoramas,
        summary.val_queries,
        summary.val_panoramas,
        summary.skipped_queries
    );
    let named = match trainable {
        Trainable::Head => {
            let head = Whitening::from_bytes(&best)?;
            format!("+head{}-{}", head.out_dim, head.hash)
        }
        Trainable::Netvlad => {
            let layer = NetVlad::from_bytes(&best)?;
            Aggregator::NetVlad { k: layer.k, layer: layer.hash }.id()
        }
        Trainable::Gem => Aggregator::Gem { p: GemExponent::from_bytes(&best)?.p }.id(),
        Trainable::LastBlocks(_) => {
            let tuned = TunedBlocks::from_bytes(&best)?;
            format!("{}{}", tuned.info.readout, tuned.reference().suffix())
        }
    };
    println!(
        "{}  {named}  best epoch {} (validation R@1 {:.2}, R@5 {:.2})",
        summary.best.display(),
        summary.state.best_epoch,
        summary.state.best_r1,
        summary.state.best_r5
    );
    Ok(())
}

/// NetVLAD's start: `vocabulary`'s centres, with the α at which a patch's nearest centre
/// outweighs its second `ratio` times on average over up to `samples` training windows.
fn netvlad_start(
    data: &TrainingData,
    vocabulary: &Vocabulary,
    samples: usize,
    ratio: f32,
    seed: u64,
) -> anyhow::Result<NetVlad> {
    let order = sampled_windows(data, samples, seed);
    let patches: Vec<f32> =
        order.iter().flat_map(|&w| data.windows[w * data.dim..(w + 1) * data.dim].iter().copied()).collect();
    let alpha = netvlad::initial_alpha(&patches, vocabulary, ratio)?;
    eprintln!(
        "NetVLAD starts from vocabulary {} with α {alpha:.2} ({} training windows)",
        vocabulary.hash,
        order.len()
    );
    let fitted_with = format!(
        "NetVLAD start: vocabulary {}, α {alpha} (first/second assignment {ratio} on {} training windows, seed {seed})",
        vocabulary.hash,
        order.len()
    );
    NetVlad::from_vocabulary(vocabulary, alpha, fitted_with)
}

/// Up to `samples` window indices drawn with `seed`.
fn sampled_windows(data: &TrainingData, samples: usize, seed: u64) -> Vec<usize> {
    let windows = data.windows.len() / data.dim;
    let mut order: Vec<usize> = (0..windows).collect();
    let mut rng = Rng::new(seed);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i + 1));
    }
    order.truncate(samples);
    order
}

/// A PCA-whitening (power 1) of up to `samples` training windows drawn with `seed`.
fn fit_init(data: &TrainingData, dims: usize, samples: usize, seed: u64) -> anyhow::Result<Whitening> {
    let order = sampled_windows(data, samples, seed);
    let rows: Vec<f32> =
        order.iter().flat_map(|&w| data.windows[w * data.dim..(w + 1) * data.dim].iter().copied()).collect();
    eprintln!("fitting the initial PCA-whitening to {dims} dimensions on {} windows", order.len());
    let (mean, projection) = whiten::fit_pca(&rows, data.dim, dims, 1.0)?;
    let info = WhiteningInfo {
        input: data.encoder.0.clone(),
        fitted_with: format!("PCA to {dims} dimensions, power 1; {} training windows, seed {seed}", order.len()),
    };
    Whitening::from_bytes(&Whitening::to_bytes(&mean, &projection, &info)?)
}
