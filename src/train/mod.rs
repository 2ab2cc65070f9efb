//! Training (issue 14): PanoVPR's window-based triplet loss with partial mining, on a linear head
//! after the aggregator (`--trainable head`), a NetVLAD layer in place of VLAD (`--trainable
//! netvlad`), GeM's exponent (`--trainable gem`) or DINOv2's last blocks (`--trainable
//! last-k-blocks K`, `all`); whatever comes before the trained part is frozen.
//!
//! The pieces, each in its own file: [`data`] encodes the windows and queries once and caches them
//! on disk (descriptors for a head, patch features for NetVLAD and GeM, the residual stream for
//! blocks); [`split`] holds whole places apart for validation; [`mining`] labels positives and
//! negatives by geography and mines the hardest with the current model; [`loss`] is the paper's
//! loss; [`head`], [`netvlad`], [`gem`] and [`blocks`] are the trained [`Model`]s; [`curves`] is the CSV log and its SVG. [`train`] is the loop that joins them:
//! refresh the mining cache, one pass of Adam over the triplets, validation Recall@1/5,
//! checkpoints and early stopping.

pub mod blocks;
pub mod curves;
pub mod data;
pub mod gem;
pub mod head;
pub mod loss;
pub mod mining;
pub mod netvlad;
pub mod split;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use serde::{Deserialize, Serialize};

use self::curves::EpochRecord;
use self::data::TrainingData;
use self::mining::{QueryLabels, Triplet};
use crate::progress::{Progress, Unit};
use crate::rng::Rng;

/// What learns: it maps a batch of cached inputs [n, item shape...] (descriptors, or patch
/// features) to L2-normalised descriptors [n, d], and is saved as the table the encoder applies.
pub trait Model {
    fn forward(&self, inputs: &Tensor) -> candle_core::Result<Tensor>;
    /// [`Model::forward`] without a graph, for mining and validation. A deep model overrides it
    /// so that its activations are freed as it goes rather than kept for a backward pass.
    fn infer(&self, inputs: &Tensor) -> candle_core::Result<Tensor> {
        Ok(self.forward(inputs)?.detach())
    }
    /// The variables the optimiser updates; everything else is frozen.
    fn trainable(&self) -> Vec<Var>;
    /// The checkpoint file of the current values, `fitted_with` saying how they were trained.
    fn to_bytes(&self, fitted_with: String) -> anyhow::Result<Vec<u8>>;
    /// Sets the values from a checkpoint of the same model (`--resume`); refuses any other.
    fn load(&self, bytes: &[u8]) -> anyhow::Result<()>;
    /// `--trainable`'s name for it.
    fn name(&self) -> &'static str;
    /// Refuses training data it cannot take (another encoder's, or another shape).
    fn check_data(&self, data: &TrainingData) -> anyhow::Result<()>;
    /// Whether each step re-finds each pair's nearest window under the current model, which runs
    /// the model over every window of the batch's panoramas. A model too costly for that (a
    /// transformer block) says no, and takes the windows the epoch's refresh found.
    fn reselects_windows(&self) -> bool {
        true
    }
}

/// The training run's knobs (`panoloc train`'s flags).
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub out: PathBuf,
    pub epochs: usize,
    pub learning_rate: f64,
    /// Queries per optimiser step.
    pub batch: usize,
    pub margin: f64,
    /// Hard negatives per query.
    pub negatives: usize,
    /// A panorama this near a query (or named by it) may be its positive.
    pub positive_dist_m: f64,
    /// A panorama must be farther than this (or of unknown distance) to be a negative.
    pub negative_dist_m: f64,
    /// Validation counts a panorama this near as found (`eval`'s 25 m).
    pub val_positive_dist_m: f64,
    /// The share of panoramas held out, by whole places.
    pub val_fraction: f64,
    /// Training queries sampled by each cache refresh.
    pub mining_queries: usize,
    /// Training panoramas sampled by each refresh (the sampled queries' positives join them).
    pub mining_panoramas: usize,
    /// Epochs without a better validation R@5 (then R@1) before stopping.
    pub patience: usize,
    pub seed: u64,
    /// Continue from `out/last.safetensors` and `out/state.json`.
    pub resume: bool,
    pub progress: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("run"),
            epochs: 30,
            learning_rate: 1e-3,
            batch: 64,
            margin: loss::DEFAULT_MARGIN,
            negatives: 10,
            positive_dist_m: 10.0,
            negative_dist_m: 25.0,
            val_positive_dist_m: crate::eval::DEFAULT_POSITIVE_DIST_M,
            val_fraction: 0.1,
            mining_queries: 1000,
            mining_panoramas: 200,
            patience: 5,
            seed: 0,
            resume: false,
            progress: false,
        }
    }
}

impl TrainOptions {
    fn validate(&self) -> anyhow::Result<()> {
        if self.epochs == 0 || self.batch == 0 || self.negatives == 0 || self.mining_queries == 0 {
            bail!("--epochs, --batch, --negatives and --mining-queries must be at least 1");
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.learning_rate) || !positive(self.margin) {
            bail!("the learning rate and the margin must be positive");
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            bail!("--val-fraction must be in [0, 1)");
        }
        if !(self.positive_dist_m >= 0.0 && self.negative_dist_m >= self.positive_dist_m) {
            bail!("--train-positive-dist must be at least 0 and no farther than --train-negative-dist");
        }
        Ok(())
    }
}

/// Where a run stands, written after every epoch so `--resume` can continue it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// The last finished epoch (0: only the untrained model was validated).
    pub epoch: usize,
    pub best_epoch: usize,
    pub best_r1: f64,
    pub best_r5: f64,
    pub stale_epochs: usize,
}

/// What a run ends with.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub state: RunState,
    pub best: PathBuf,
    pub train_queries: usize,
    pub val_queries: usize,
    pub skipped_queries: usize,
    pub train_panoramas: usize,
    pub val_panoramas: usize,
}

/// The queries' roles after the split by place.
struct Roles {
    /// Training labels per query (only training panoramas); empty for a validation query.
    labels: Vec<QueryLabels>,
    train: Vec<usize>,
    val: Vec<usize>,
    /// Per validation query (same order as `val`): its positives among all panoramas, and the
    /// panoramas it takes out of its ranking.
    val_truth: Vec<(Vec<usize>, Vec<usize>)>,
    skipped: usize,
    train_panoramas: Vec<usize>,
    val_panoramas: usize,
}

fn roles(data: &TrainingData, options: &TrainOptions) -> Roles {
    let place_of = split::places(&data.places, options.negative_dist_m);
    let held = split::validation_panoramas(&place_of, options.val_fraction, options.seed);
    let mut roles = Roles {
        labels: Vec::with_capacity(data.queries.len()),
        train: Vec::new(),
        val: Vec::new(),
        val_truth: Vec::new(),
        skipped: 0,
        train_panoramas: (0..data.places.len()).filter(|&p| !held[p]).collect(),
        val_panoramas: held.iter().filter(|&&h| h).count(),
    };
    for (q, truth) in data.queries.iter().enumerate() {
        let wide = mining::label(truth, &data.places, options.val_positive_dist_m, options.val_positive_dist_m);
        let excluded: Vec<usize> = (0..data.places.len())
            .filter(|&p| data.places[p].external_id.as_ref().is_some_and(|e| truth.excluded_external_ids.contains(e)))
            .collect();
        // A query belongs to the place of a panorama it names, excludes or stands near.
        let home = wide.positives.first().or(excluded.first()).copied();
        let mut labels = mining::label(truth, &data.places, options.positive_dist_m, options.negative_dist_m);
        match home {
            Some(p) if held[p] => {
                roles.val.push(q);
                roles.val_truth.push((wide.positives, excluded));
                labels = QueryLabels::default();
            }
            Some(_) => {
                labels.positives.retain(|&p| !held[p]);
                labels.negatives.retain(|&p| !held[p]);
                if labels.positives.is_empty() {
                    roles.skipped += 1;
                } else {
                    roles.train.push(q);
                }
            }
            None => roles.skipped += 1,
        }
        roles.labels.push(labels);
    }
    roles
}

/// Trains `model` (already at its start) on `data`, writing `start.safetensors` (the untrained
/// model), `last.safetensors`, `best.safetensors`, `state.json`, `log.csv` and `curves.svg` into
/// `options.out`.
pub fn train(data: &TrainingData, model: &dyn Model, options: &TrainOptions) -> anyhow::Result<TrainSummary> {
    options.validate()?;
    model.check_data(data)?;
    let out = &options.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (state_path, last_path, best_path, log_path) =
        (out.join("state.json"), out.join("last.safetensors"), out.join("best.safetensors"), out.join("log.csv"));
    let device = Device::Cpu;
    let roles = roles(data, options);
    if roles.train.is_empty() {
        bail!("no training query has a positive among the training panoramas (check --train-positive-dist)");
    }
    tracing::info!(
        train_queries = roles.train.len(),
        val_queries = roles.val.len(),
        skipped = roles.skipped,
        train_panoramas = roles.train_panoramas.len(),
        val_panoramas = roles.val_panoramas,
        "split by place"
    );
    let mut state = if options.resume && state_path.exists() {
        let state: RunState = serde_json::from_slice(&std::fs::read(&state_path)?).context("reading state.json")?;
        let last = std::fs::read(&last_path).context("reading last.safetensors")?;
        model.load(&last).with_context(|| format!("--resume from {}", last_path.display()))?;
        state
    } else {
        if options.resume {
            tracing::warn!("--resume: no state.json in {}; starting afresh", out.display());
        }
        for stale in [&state_path, &log_path] {
            let _ = std::fs::remove_file(stale);
        }
        // The untrained start, for comparing against the same configuration untrained.
        let start = model.to_bytes(format!("the start of a panoloc train --trainable {} run", model.name()))?;
        crate::durable::write_atomic(&out.join("start.safetensors"), |f| Ok(std::io::Write::write_all(f, &start)?))?;
        RunState::default()
    };
    // Adam's moments are not checkpointed: a resumed run restarts them from zero.
    let mut optimiser = AdamW::new(
        model.trainable(),
        ParamsAdamW { lr: options.learning_rate, weight_decay: 0.0, ..Default::default() },
    )?;
    let run = Run { data, options, roles: &roles, model, device: &device };
    if state.epoch == 0 && !log_path.exists() {
        // Epoch 0: the untrained model, so the curves start where training did.
        let started = Instant::now();
        let triplets = run.refresh(0)?;
        let (loss, active) = run.pass(&triplets, None, 0)?;
        let (val_r1, val_r5) = run.validate()?;
        let record = EpochRecord {
            epoch: 0,
            loss,
            active_triplets: active,
            triplets: triplets.len(),
            val_r1,
            val_r5,
            seconds: started.elapsed().as_secs_f64(),
        };
        let paths = Checkpoints { best: &best_path, last: &last_path, state: &state_path, log: &log_path };
        finish_epoch(&mut state, &record, model, options, &paths, true)?;
    }
    while state.epoch < options.epochs && (state.stale_epochs < options.patience || roles.val.is_empty()) {
        let epoch = state.epoch + 1;
        let started = Instant::now();
        let triplets = run.refresh(epoch)?;
        let (loss, active) = run.pass(&triplets, Some(&mut optimiser), epoch)?;
        let (val_r1, val_r5) = run.validate()?;
        let record = EpochRecord {
            epoch,
            loss,
            active_triplets: active,
            triplets: triplets.len(),
            val_r1,
            val_r5,
            seconds: started.elapsed().as_secs_f64(),
        };
        let paths = Checkpoints { best: &best_path, last: &last_path, state: &state_path, log: &log_path };
        // Without validation queries there is nothing to choose by: the latest epoch is the best.
        finish_epoch(&mut state, &record, model, options, &paths, roles.val.is_empty())?;
    }
    Ok(TrainSummary {
        state,
        best: best_path,
        train_queries: roles.train.len(),
        val_queries: roles.val.len(),
        skipped_queries: roles.skipped,
        train_panoramas: roles.train_panoramas.len(),
        val_panoramas: roles.val_panoramas,
    })
}

/// The files a run writes after every epoch.
struct Checkpoints<'a> {
    best: &'a Path,
    last: &'a Path,
    state: &'a Path,
    log: &'a Path,
}

/// Logs an epoch, saves `last` (and `best` when validation improved, or when `take_as_best`),
/// and updates the state.
fn finish_epoch(
    state: &mut RunState,
    record: &EpochRecord,
    model: &dyn Model,
    options: &TrainOptions,
    paths: &Checkpoints,
    take_as_best: bool,
) -> anyhow::Result<()> {
    tracing::info!(
        epoch = record.epoch,
        loss = format!("{:.4}", record.loss),
        active = record.active_triplets,
        val_r1 = format!("{:.2}", record.val_r1),
        val_r5 = format!("{:.2}", record.val_r5),
        seconds = format!("{:.1}", record.seconds),
        "epoch"
    );
    let fitted_with = format!(
        "panoloc train --trainable {}: epoch {}, lr {}, batch {}, margin {}, {} negatives, positives within {} m, \
         negatives past {} m, seed {}; validation R@1 {:.2} R@5 {:.2}",
        model.name(),
        record.epoch,
        options.learning_rate,
        options.batch,
        options.margin,
        options.negatives,
        options.positive_dist_m,
        options.negative_dist_m,
        options.seed,
        record.val_r1,
        record.val_r5
    );
    let bytes = model.to_bytes(fitted_with)?;
    let write = |path: &Path| crate::durable::write_atomic(path, |f| Ok(std::io::Write::write_all(f, &bytes)?));
    write(paths.last)?;
    let better = (record.val_r5, record.val_r1) > (state.best_r5, state.best_r1);
    if take_as_best || better {
        write(paths.best)?;
        state.best_epoch = record.epoch;
        state.best_r1 = record.val_r1;
        state.best_r5 = record.val_r5;
        state.stale_epochs = 0;
    } else {
        state.stale_epochs += 1;
    }
    state.epoch = record.epoch;
    curves::append(paths.log, record)?;
    let svg = curves::svg(&curves::read(paths.log)?);
    let svg_path = paths.log.with_file_name("curves.svg");
    crate::durable::write_atomic(&svg_path, |f| Ok(std::io::Write::write_all(f, svg.as_bytes())?))?;
    let json = serde_json::to_vec_pretty(state)?;
    crate::durable::write_atomic(paths.state, |f| Ok(std::io::Write::write_all(f, &json)?))
}

/// One run's shared inputs, for the refresh, the passes and the validation.
struct Run<'a> {
    data: &'a TrainingData,
    options: &'a TrainOptions,
    roles: &'a Roles,
    model: &'a dyn Model,
    device: &'a Device,
}

/// Input values run through the model at once without a graph (64 Mi floats, 256 MiB), so a
/// refresh over patch features stays within memory.
const CHUNK_VALUES: usize = 1 << 26;

impl Run<'_> {
    /// The epoch's own generator, so a resumed run draws what an uninterrupted one would.
    fn rng(&self, epoch: usize, purpose: u64) -> Rng {
        Rng::new(self.options.seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ purpose)
    }

    /// The cache refresh: samples queries and panoramas, encodes them with the current head and
    /// mines each sampled query's best positive and hardest negatives.
    fn refresh(&self, epoch: usize) -> anyhow::Result<Vec<Triplet>> {
        let mut rng = self.rng(epoch, 1);
        let queries = sample(&self.roles.train, self.options.mining_queries, &mut rng);
        let mut panoramas = sample(&self.roles.train_panoramas, self.options.mining_panoramas, &mut rng);
        panoramas.extend(queries.iter().flat_map(|&q| self.roles.labels[q].positives.iter().copied()));
        panoramas.sort_unstable();
        panoramas.dedup();
        let (distances, nearest) = self.distances(&queries, &panoramas)?;
        let labels = &self.roles.labels;
        let triplets = mining::mine(&distances, &nearest, &queries, &panoramas, labels, self.options.negatives);
        if triplets.is_empty() {
            bail!("mining found no triplet: too few negatives among {} sampled panoramas", panoramas.len());
        }
        Ok(triplets)
    }

    /// One pass over the triplets in a seeded order: with an optimiser, a training step per
    /// batch; without, only the loss. Returns the mean loss per query and the active pairs.
    fn pass(
        &self,
        triplets: &[Triplet],
        mut optimiser: Option<&mut AdamW>,
        epoch: usize,
    ) -> anyhow::Result<(f64, usize)> {
        let mut order: Vec<usize> = (0..triplets.len()).collect();
        let mut rng = self.rng(epoch, 2);
        shuffle(&mut order, &mut rng);
        let what = if optimiser.is_some() { format!("epoch {epoch}") } else { "untrained loss".to_string() };
        let bar = Progress::new(what.clone(), triplets.len() as u64, Unit::Items("queries"), self.options.progress);
        let (mut total, mut active, mut done) = (0.0, 0, 0);
        for batch in order.chunks(self.options.batch) {
            let batch: Vec<&Triplet> = batch.iter().map(|&i| &triplets[i]).collect();
            let loss = self.batch_loss(&batch)?;
            let mean = loss.mean()?;
            total += f64::from(mean.to_scalar::<f32>()?) * batch.len() as f64;
            active += loss.active()?;
            if let Some(optimiser) = optimiser.as_deref_mut() {
                optimiser.backward_step(&mean)?;
            }
            done += batch.len();
            bar.set_message(format!("loss {:.4}", total / done.max(1) as f64));
            bar.inc(batch.len() as u64);
        }
        bar.finish();
        Ok((total / triplets.len().max(1) as f64, active))
    }

    /// The loss of one batch, with the graph that reaches the trainable variables: first, without
    /// a graph, each (query, panorama) pair's nearest window under the current model (or, for a
    /// model that does not re-select them, the one the refresh found); then the queries and those
    /// windows alone through the model (see [`loss::pair_distances`]).
    fn batch_loss(&self, batch: &[&Triplet]) -> anyhow::Result<loss::TripletLoss> {
        let mut panoramas: Vec<usize> =
            batch.iter().flat_map(|t| std::iter::once(t.positive).chain(t.negatives.iter().copied())).collect();
        panoramas.sort_unstable();
        panoramas.dedup();
        let queries: Vec<usize> = batch.iter().map(|t| t.query).collect();
        let nearest = if self.model.reselects_windows() { Some(self.distances(&queries, &panoramas)?.1) } else { None };
        let mut rows = Vec::with_capacity(batch.len() * (1 + self.options.negatives) * self.data.dim);
        for (b, triplet) in batch.iter().enumerate() {
            let pairs = std::iter::once(triplet.positive).chain(triplet.negatives.iter().copied());
            for (i, p) in pairs.enumerate() {
                let window = match &nearest {
                    Some(nearest) => nearest[b * panoramas.len() + panoramas.binary_search(&p).expect("collected")],
                    None => triplet.windows[i],
                } as usize;
                let values = self.data.windows_of(p);
                rows.extend_from_slice(&values[window * self.data.dim..(window + 1) * self.data.dim]);
            }
        }
        let chosen = self.forward_rows(rows, batch.len() * (1 + self.options.negatives), true)?;
        let chosen = chosen.reshape((batch.len(), 1 + self.options.negatives, ()))?;
        let queries = self.forward_queries(&queries, true)?;
        let distances = loss::pair_distances(&queries, &chosen)?;
        // Column 0 is each query's positive, columns 1..=K its negatives.
        let positive = Tensor::zeros(batch.len(), DType::U32, self.device)?;
        let columns: Vec<u32> = (1..=self.options.negatives as u32).collect();
        let negatives = Tensor::new(columns.as_slice(), self.device)?
            .unsqueeze(0)?
            .broadcast_as((batch.len(), self.options.negatives))?;
        Ok(loss::triplet_loss(&distances, &positive, &negatives, self.options.margin)?)
    }

    /// Runs `n` cached items (`values`, [n * item length]) through the model, with a graph to
    /// its variables or without one: [n, d].
    fn forward_rows(&self, values: Vec<f32>, n: usize, graph: bool) -> anyhow::Result<Tensor> {
        let mut shape = vec![n];
        shape.extend_from_slice(&self.data.item_shape);
        let inputs = Tensor::from_vec(values, shape, self.device)?;
        Ok(if graph { self.model.forward(&inputs)? } else { self.model.infer(&inputs)? })
    }

    /// The queries' descriptors: [n, d].
    fn forward_queries(&self, queries: &[usize], graph: bool) -> anyhow::Result<Tensor> {
        let rows: Vec<f32> = queries.iter().flat_map(|&q| self.data.query(q).iter().copied()).collect();
        self.forward_rows(rows, queries.len(), graph)
    }

    /// The panoramas' windows, without a graph: [n, W, d].
    fn infer_panoramas(&self, panoramas: &[usize]) -> anyhow::Result<Tensor> {
        let per = self.data.windows_per_panorama;
        let rows: Vec<f32> = panoramas.iter().flat_map(|&p| self.data.windows_of(p).iter().copied()).collect();
        let descriptors = self.forward_rows(rows, panoramas.len() * per, false)?;
        let out = descriptors.dim(1)?;
        Ok(descriptors.reshape((panoramas.len(), per, out))?)
    }

    /// The descriptors of `panoramas`' windows without a graph, in chunks: [n, W, d].
    fn panorama_descriptors(&self, panoramas: &[usize]) -> anyhow::Result<Tensor> {
        let chunk = (CHUNK_VALUES / (self.data.windows_per_panorama * self.data.dim).max(1)).max(1);
        let windows = panoramas.chunks(chunk).map(|c| self.infer_panoramas(c)).collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Tensor::cat(&windows, 0)?)
    }

    /// The queries' descriptors without a graph, in chunks: [n, d].
    fn query_descriptors(&self, queries: &[usize]) -> anyhow::Result<Tensor> {
        let chunk = (CHUNK_VALUES / self.data.dim.max(1)).max(1);
        let rows = queries.chunks(chunk).map(|c| self.forward_queries(c, false)).collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Tensor::cat(&rows, 0)?)
    }

    /// d(q, y) under the current model for every pair and the window it is to, both row-major
    /// [queries * panoramas], without a graph (mining, window selection and validation do not train).
    fn distances(&self, queries: &[usize], panoramas: &[usize]) -> anyhow::Result<(Vec<f32>, Vec<u32>)> {
        let windows = self.panorama_descriptors(panoramas)?;
        let q = self.query_descriptors(queries)?;
        let every = loss::every_window_distance(&q, &windows)?;
        let nearest = every.argmin_keepdim(D::Minus1)?;
        let distances = every.gather(&nearest, D::Minus1)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        Ok((distances, nearest.flatten_all()?.to_vec1::<u32>()?))
    }

    /// Recall@1 and @5 (percent) of the validation queries, each ranking every panorama it does
    /// not exclude by d(q, y); (0, 0) without validation queries.
    fn validate(&self) -> anyhow::Result<(f64, f64)> {
        if self.roles.val.is_empty() {
            return Ok((0.0, 0.0));
        }
        let all: Vec<usize> = (0..self.data.places.len()).collect();
        let (distances, _) = self.distances(&self.roles.val, &all)?;
        let mut ranks = Vec::with_capacity(self.roles.val.len());
        for (row, (positives, excluded)) in distances.chunks_exact(all.len()).zip(&self.roles.val_truth) {
            let mut order: Vec<usize> = all.iter().copied().filter(|p| !excluded.contains(p)).collect();
            order.sort_by(|&a, &b| row[a].total_cmp(&row[b]).then(a.cmp(&b)));
            ranks.push(order.iter().position(|p| positives.contains(p)).map(|r| r + 1));
        }
        let recall = crate::eval::recall_from_ranks(&ranks, &[1, 5]);
        Ok((100.0 * recall[0], 100.0 * recall[1]))
    }
}

/// Up to `n` of `items`, drawn without replacement, in the drawn order.
fn sample(items: &[usize], n: usize, rng: &mut Rng) -> Vec<usize> {
    let mut items = items.to_vec();
    shuffle(&mut items, rng);
    items.truncate(n);
    items
}

fn shuffle(items: &mut [usize], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        items.swap(i, rng.below(i + 1));
    }
}
