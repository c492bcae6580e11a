//! Two-stage training with Burn on the CPU: stage 1 trains the encoder and
//! projection head with the supervised contrastive loss plus the Fourier term
//! ([`loss`]); stage 2 freezes them and trains the dense classifier with
//! cross-entropy. Adam, lr 1e-3, batch 32, rare counts oversampled
//! ([`data::balanced_epoch`]), a seeded 9:1 split by capture.
//!
//! Each epoch ends with a checkpoint written atomically (temporary file, then
//! rename). An epoch's sampling, augmentation and dropout draw from streams
//! fixed by the seed, the stage and the epoch, so a run resumed from its last
//! checkpoint continues as the uninterrupted run would have.

mod config;
pub mod data;
pub mod loss;
pub mod model;
mod prior;
mod probe;
mod run;
pub mod select;
pub mod source;
pub mod step;

pub use config::*;
pub use prior::*;
pub use probe::*;
pub use run::*;

use crate::dataset::Dataset;
use anyhow::Context;
use burn::module::Module;
use burn::nn::loss::CrossEntropyLossConfig;
use burn::optim::AdamConfig;
use burn::prelude::*;
use data::{Augment, Views};
use indicatif::ProgressBar;
use model::CountModel;
use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What a stage trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum StageKind {
    /// SupCon on `z'`: the encoder and projection head.
    Contrastive,
    /// Cross-entropy on the classifier alone, the embedder frozen (its batch
    /// norm in inference mode, statistics re-estimated first).
    Classifier,
    /// Cross-entropy through the whole network.
    EndToEnd,
}

/// One stage of a run: its number (what `train.json`, checkpoints and the
/// epoch seeds record), what it trains, for how many epochs, at what
/// learning rate.
#[derive(Clone, Copy, Debug)]
struct Stage {
    number: u8,
    kind: StageKind,
    epochs: usize,
    lr: f64,
}

impl Stage {
    /// The stages `config` runs, in order. SupCon: 1 contrastive, 2 the
    /// classifier, 3 the optional end-to-end fine-tuning; cross-entropy alone
    /// is one end-to-end stage numbered 2 (the classifier's number: it is the
    /// stage that reports held-out accuracy).
    fn plan(config: &TrainConfig) -> Vec<Stage> {
        let stage = |number, kind, epochs, lr| Stage { number, kind, epochs, lr };
        match config.objective {
            Objective::Supcon => vec![
                stage(1, StageKind::Contrastive, config.contrastive_epochs, config.lr),
                stage(2, StageKind::Classifier, config.classifier_epochs, config.classifier_lr.unwrap_or(config.lr)),
                stage(3, StageKind::EndToEnd, config.finetune_epochs, config.finetune_lr),
            ],
            Objective::CrossEntropy => {
                vec![stage(2, StageKind::EndToEnd, config.contrastive_epochs + config.classifier_epochs, config.lr)]
            }
        }
    }
}

/// One epoch's figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    pub stage: u8,
    pub epoch: usize,
    pub loss: f64,
    /// Accuracy on the training batches (stage 2 only).
    pub train_accuracy: Option<f64>,
    /// Accuracy on the held-out split at the end of the epoch (stages 2 and 3).
    pub test_accuracy: Option<f64>,
    /// Stage 1: nearest-centroid accuracy of `z'` on the held-out split
    /// (centroids from training captures), the encoder's progress before any
    /// classifier exists.
    #[serde(default)]
    pub probe_accuracy: Option<f64>,
    /// Stage 1 with `--density-weight`: the weighted density loss, mean per step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub density_loss: Option<f64>,
    pub seconds: f64,
    /// Training minutes from the run's start to the end of this epoch (over
    /// resumes: the minutes of each process that trained it, added up).
    #[serde(default)]
    pub minutes: f64,
    /// An epoch of the `--init` model's own run, carried over so that the
    /// curve and the minutes cover all the training the model had.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub inherited: bool,
}

fn labels_of(set: &Dataset, max_count: usize) -> anyhow::Result<Vec<u32>> {
    set.rows
        .iter()
        .map(|r| {
            let c = r.count.ok_or_else(|| anyhow::anyhow!("line {}: capture {} has no count", r.line, r.capture))?;
            anyhow::ensure!(
                c as usize <= max_count,
                "line {}: capture {} holds {c} objects, more than --max {max_count}",
                r.line,
                r.capture
            );
            Ok(c)
        })
        .collect()
}

/// Each sample's count from its capture's (`per` samples a capture: the
/// tiled input, or each of the four views).
fn per_sample(labels: &[u32], per: usize) -> Vec<u32> {
    labels.iter().flat_map(|&l| std::iter::repeat_n(l, per)).collect()
}

/// Where an epoch stands: its stage, its number in it, and its first step
/// among the stage's steps (for the learning-rate schedule).
struct EpochPlace {
    stage: Stage,
    epoch: usize,
    first_step: usize,
    total_steps: usize,
}

/// An epoch's batches: sample indices into `set`, their counts, and the
/// augmentation and its generator.
struct EpochBatches<'a> {
    set: &'a Dataset,
    chunks: &'a [Vec<usize>],
    labels: &'a [u32],
    aug: Augment,
    rng: rand_chacha::ChaCha8Rng,
}

/// What an epoch's steps add up to.
struct EpochSums {
    loss: f64,
    /// The weighted density loss (stage 1 with `--density-weight`).
    density: f64,
    steps: usize,
    /// Right predictions and predictions made (the cross-entropy stages).
    correct: usize,
    seen: usize,
}

/// One epoch of `place.stage`: a step of its objective ([`step`]) on each
/// batch, in order. Batches are assembled and augmented on a thread of their
/// own, in order and from the epoch's generator (so the run is the same),
/// while the model trains on the batch before. A diverged loss stops the run
/// before its step, so the last checkpoint stays the last good one.
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    model: CountModel,
    optim: &mut burn::optim::ModuleOptimizer,
    place: &EpochPlace,
    batches: EpochBatches,
    frozen: Option<&model::Embedder>,
    config: &TrainConfig,
    device: &Device,
    bar: &ProgressBar,
    out: &Path,
) -> anyhow::Result<(CountModel, EpochSums)> {
    let Stage { number: stage, kind, epochs, lr: base_lr } = place.stage;
    let EpochBatches { set, chunks, labels, aug, rng } = batches;
    let ce = CrossEntropyLossConfig::new().init(device);
    // Stage 1's keys of earlier batches: empty at each epoch's start, so a
    // resumed run repeats this one.
    let mut memory = loss::Memory::new(config.memory);
    let mut sums = EpochSums { loss: 0.0, density: 0.0, steps: 0, correct: 0, seen: 0 };
    let density = kind == StageKind::Contrastive && config.density_weight > 0.0;
    let model = std::thread::scope(|scope| -> anyhow::Result<CountModel> {
        let mut model = model;
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        let mut batch_rng = rng;
        scope.spawn(move || {
            for chunk in chunks {
                let (x, shifts) = data::batch_data_and_shifts(set, config.views, chunk, aug, &mut batch_rng);
                let targets =
                    if density { data::density_targets(set, chunk, &shifts, config.density_mass) } else { None };
                if tx.send((x, targets)).is_err() {
                    break;
                }
            }
        });
        for (k, (chunk, (x, targets))) in chunks.iter().zip(rx).enumerate() {
            let x = Tensor::from_data(x, device);
            let y: Vec<u32> = chunk.iter().map(|&i| labels[i]).collect();
            let (value, right, grads) = match (kind, frozen) {
                (StageKind::Contrastive, _) => {
                    let targets = targets.map(|t| (Tensor::from_data(t, device), config.density_weight));
                    let (value, aux, grads) =
                        step::supcon(&model, x, &y, config.temperature, config.replicas, &mut memory, targets);
                    sums.density += aux;
                    (value, None, grads)
                }
                (StageKind::Classifier, Some(embedder)) => {
                    let (value, right, grads) = step::classifier(&model, embedder, x, &y, &ce, config.replicas);
                    (value, Some(right), grads)
                }
                (StageKind::Classifier | StageKind::EndToEnd, _) => {
                    let (value, right, grads) = step::cross_entropy(&model, x, &y, &ce, config.replicas);
                    (value, Some(right), grads)
                }
            };
            if let Some(right) = right {
                sums.correct += right;
                sums.seen += y.len();
            }
            anyhow::ensure!(
                value.is_finite(),
                "stage {stage} epoch {} step {}: the loss is {value}: training diverged (try a smaller --lr \
                 or a larger --temperature); the last good checkpoint, if any, is kept in {}",
                place.epoch + 1,
                k + 1,
                out.display()
            );
            let lr = config.schedule.lr(base_lr, place.first_step + k, place.total_steps, config.warmup_steps);
            model = optim.step(lr, model, grads);
            sums.loss += value;
            sums.steps += 1;
            bar.set_message(format!(
                "stage {stage} epoch {}/{epochs} loss {:.3}",
                place.epoch + 1,
                sums.loss / sums.steps as f64
            ));
            bar.inc(1);
        }
        Ok(model)
    })?;
    Ok((model, sums))
}

/// The held-out captures of a run: its dataset's test split, or the fixed
/// simulated set of a simulated run.
pub struct HeldOutSet<'a> {
    pub(crate) set: std::borrow::Cow<'a, Dataset>,
    pub(crate) captures: Vec<usize>,
    pub(crate) labels: Vec<u32>,
}

impl HeldOutSet<'_> {
    /// What a run's report lists of its held-out captures: a folder run's
    /// split, by index and by name; nothing for a simulated run's own set.
    pub(crate) fn listing(&self, folder_run: bool) -> (Vec<usize>, Vec<String>) {
        if !folder_run {
            return (Vec::new(), Vec::new());
        }
        (self.captures.clone(), self.captures.iter().map(|&i| self.set.rows[i].capture.clone()).collect())
    }
}

/// Where a run's captures come from: a folder (split once; the same
/// training samples every epoch) or the simulator (a fresh set every epoch
/// and a fixed held-out set of its own seed). Every method trains from it.
pub(crate) struct Captures<'a> {
    pub(crate) held_out: HeldOutSet<'a>,
    /// A folder run's training samples and each sample's count.
    folder: Option<(&'a Dataset, Vec<usize>, Vec<u32>)>,
    /// A simulated run's stream, made a set ahead on a background thread.
    feed: Option<source::EpochFeed>,
    views: Views,
    max_count: usize,
    samples_per_epoch: usize,
}

impl<'a> Captures<'a> {
    /// From a folder (`set`, split by `split = (seed, share)`) or from
    /// `simulate`; exactly one of the two.
    pub(crate) fn new(
        set: Option<&'a Dataset>,
        simulate: Option<&source::SimulatedData>,
        views: Views,
        max_count: usize,
        view_size: u32,
        split: (u64, f64),
        bar: &ProgressBar,
    ) -> anyhow::Result<Self> {
        let per = views.per_capture();
        let (held_out, folder, feed, samples_per_epoch) = match (set, simulate) {
            (Some(set), None) => {
                anyhow::ensure!(
                    set.size == view_size,
                    "the dataset was loaded at {} px, the options say {view_size}",
                    set.size
                );
                let labels = labels_of(set, max_count)?;
                let (train_idx, test_idx) = data::split(set.len(), split.1, split.0);
                anyhow::ensure!(!train_idx.is_empty(), "no captures to train on");
                let samples = views.samples(&train_idx);
                let n = samples.len();
                let held =
                    HeldOutSet { set: std::borrow::Cow::Borrowed(set), captures: test_idx, labels: labels.clone() };
                (held, Some((set, samples, per_sample(&labels, per))), None, n)
            }
            (None, Some(sim)) => {
                anyhow::ensure!(sim.captures_per_epoch > 0, "--captures-per-epoch must be at least 1");
                bar.set_message("simulating the held-out set");
                let held = sim.held_out(view_size, max_count)?;
                let labels = labels_of(&held, max_count)?;
                let feed = source::EpochFeed::new(sim.clone(), view_size, max_count);
                let held =
                    HeldOutSet { captures: (0..held.len()).collect(), set: std::borrow::Cow::Owned(held), labels };
                (held, None, Some(feed), sim.captures_per_epoch * per)
            }
            (Some(_), Some(_)) => anyhow::bail!("train from a dataset folder or from the simulator, not both"),
            (None, None) => anyhow::bail!("no training captures: give a dataset folder or simulator options"),
        };
        Ok(Captures { held_out, folder, feed, views, max_count, samples_per_epoch })
    }

    /// Training samples an epoch holds.
    pub(crate) fn samples_per_epoch(&self) -> usize {
        self.samples_per_epoch
    }

    /// A folder run's [`Dataset::fingerprint`] (a simulated run's captures
    /// are fixed by its options).
    pub(crate) fn identity(&self) -> Option<String> {
        self.folder.as_ref().map(|(set, _, _)| set.fingerprint())
    }

    /// The captures of the run's `epoch`-th epoch (numbered over all its
    /// stages): the dataset, the samples to draw from and each sample's count.
    pub(crate) fn epoch(
        &mut self,
        epoch: usize,
    ) -> anyhow::Result<(std::borrow::Cow<'a, Dataset>, Vec<usize>, Vec<u32>)> {
        match (&self.folder, self.feed.as_mut()) {
            (Some((set, samples, labels)), _) => {
                Ok((std::borrow::Cow::Borrowed(*set), samples.clone(), labels.clone()))
            }
            (None, Some(feed)) => {
                let fresh = feed.take(epoch)?;
                let labels = per_sample(&labels_of(&fresh, self.max_count)?, self.views.per_capture());
                let samples = self.views.samples(&(0..fresh.len()).collect::<Vec<_>>());
                Ok((std::borrow::Cow::Owned(fresh), samples, labels))
            }
            (None, None) => unreachable!("Captures::new makes one of the two"),
        }
    }
}

/// Train on `set` (a dataset folder, split 9:1), or with `set = None` on
/// fresh simulated captures every epoch (`config.simulate`), writing
/// checkpoints, `model.bpk` and `train.json` into `out`. With `resume`,
/// continue from `out/checkpoint.bin`.
pub fn train(
    set: Option<&Dataset>,
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    bar: &ProgressBar,
) -> anyhow::Result<TrainReport> {
    train_for(set, config, out, resume, bar, None)
}

/// [`train`], stopping after `epochs` more epochs (over all stages) when
/// given: a session of fixed length trains what fits and a later one resumes
/// the checkpoint (`report.finished` is false, no model is written yet).
pub fn train_for(
    set: Option<&Dataset>,
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    bar: &ProgressBar,
    epochs: Option<usize>,
) -> anyhow::Result<TrainReport> {
    config.check()?;
    let start = Instant::now();
    let mut budget = epochs.unwrap_or(usize::MAX);
    std::fs::create_dir_all(out)?;
    let device = config.backend.device();
    device.seed(config.seed);
    let mut captures = Captures::new(
        set,
        config.simulate.as_ref(),
        config.views,
        config.max_count,
        config.view_size,
        (config.seed, config.test_share),
        bar,
    )?;
    let train_len = captures.samples_per_epoch();
    let data_identity = captures.identity();
    let Start { mut model, mut history, mut done, optim: mut optim_bytes, best, mut kept } =
        starting_point(config, out, resume, data_identity.as_deref(), &device)?;
    let mut tracker = select::Tracker { best };
    // Training minutes before this process started (a resumed run's curve goes on).
    let minutes_before = history.last().map_or(0.0, |e: &EpochLog| e.minutes);

    let aug = if config.augment { Augment::DEFAULT } else { Augment::NONE };
    let stages = Stage::plan(config);
    // A simulated run's epochs are numbered over all stages: each draws its own captures.
    let epoch_offset = |stage: u8| stages.iter().take_while(|s| s.number != stage).map(|s| s.epochs).sum::<usize>();
    let steps_per_epoch = |kind: StageKind| train_len.div_ceil(config.samples_per_step(kind));
    bar.set_length(stages.iter().map(|s| (s.epochs * steps_per_epoch(s.kind)) as u64).sum());

    for &current in &stages {
        let Stage { number: stage, kind, epochs, .. } = current;
        if stage < done.0 || (stage == done.0 && done.1 >= epochs && epochs > 0) || epochs == 0 {
            bar.inc((epochs * steps_per_epoch(kind)) as u64);
            continue;
        }
        let first = if stage == done.0 { done.1 } else { 0 };
        bar.inc((first * steps_per_epoch(kind)) as u64);
        let mut optim = AdamConfig::new().init();
        if let (Some(bytes), true) = (optim_bytes.take(), stage == done.0 && first > 0) {
            optim = optim
                .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
                .map_err(|e| anyhow::anyhow!("optimizer state: {e:?}"))?;
        }
        let total_steps = epochs * steps_per_epoch(kind);
        let mut frozen = None;
        let (mut last, mut stopped) = (first, false);
        // The checkpoint's header after `epochs_done` epochs of this stage.
        let header_after = |epochs_done: usize, history: &[EpochLog], best, kept: &[select::Best]| CheckpointHeader {
            config: config.clone(),
            stage,
            epochs_done,
            history: history.to_vec(),
            data: data_identity.clone(),
            best,
            kept: kept.to_vec(),
        };
        for epoch in first..epochs {
            if budget == 0 {
                return Ok(TrainReport::unfinished(history, out, start));
            }
            budget -= 1;
            let t0 = Instant::now();
            if config.simulate.is_some() {
                bar.set_message(format!("stage {stage} epoch {}/{epochs}: simulating", epoch + 1));
            }
            let (set, pool, sample_labels) = captures.epoch(epoch_offset(stage) + epoch)?;
            let set: &Dataset = &set;
            let mut rng = crate::sim::capture_rng(config.seed ^ (stage as u64) << 32, epoch);
            // Dropout draws from the device's generator: reseed it per epoch too.
            device.seed(rng.random());
            // Hard-count mining weighs stage 1 only: a classifier trained on
            // weighted counts would learn the weights as a prior.
            let weights = config.count_weights.as_deref().filter(|_| kind == StageKind::Contrastive);
            let order = data::weighted_epoch(&pool, &sample_labels, weights, &mut rng);
            // Batch-norm statistics are re-estimated on `order`, the balanced
            // draw the network trains on, never on the pool as it is: the
            // projection head's batch norm centres the pooled features over
            // the batch, so statistics of a set of mostly empty hands (a
            // recorded set at the paper's counts) move every capture's
            // features and its count (a fine-tuning test: 86.7 -> 50 %
            // held out at a learning rate of 1e-7).
            // Stage 2 of SupCon reads a frozen encoder and head: re-estimate
            // their statistics and take their inference copy once. (A run
            // resumed inside stage 2 has them in its checkpoint already.)
            if kind == StageKind::Classifier && frozen.is_none() {
                if epoch == 0 {
                    recalibrate_batch_norm(&model, set, &order, config, &device);
                    if config.selection.centroid_classifier {
                        model = select::centroid_classifier(model, set, &pool, &sample_labels, config, &device);
                    }
                }
                frozen = Some(model.embedder.valid());
            }
            let chunks: Vec<Vec<usize>> =
                data::batches(&order, config.batch, if kind == StageKind::Contrastive { config.repeats() } else { 1 })
                    .collect();
            let place = EpochPlace { stage: current, epoch, first_step: epoch * steps_per_epoch(kind), total_steps };
            let batches = EpochBatches { set, chunks: &chunks, labels: &sample_labels, aug, rng };
            let sums;
            (model, sums) =
                train_epoch(model, &mut optim, &place, batches, frozen.as_ref(), config, &device, bar, out)?;
            let (probe_accuracy, test_accuracy) =
                evaluate_epoch(&model, kind, set, &order, &sample_labels, &captures.held_out, config, &device);
            let minutes = minutes_before + start.elapsed().as_secs_f64() / 60.0;
            history.push(EpochLog::of(&current, epoch, &sums, (probe_accuracy, test_accuracy), config, t0, minutes));
            print_line(bar, &epoch_line(history.last().expect("pushed above")));
            // Model selection: the stage's best epoch so far, and whether it is time to stop.
            let weights = weights_of(&model)?;
            let score = if kind == StageKind::Contrastive { probe_accuracy } else { test_accuracy };
            if let (p @ 1.., Some(score)) = (config.selection.patience, score) {
                stopped = tracker.after_epoch(stage, epoch + 1, score, &weights, p, out)?;
            }
            last = epoch + 1;
            let optim_state = optim.into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let header = header_after(epoch + 1, &history, tracker.best, &kept);
            write_checkpoint(out, &header, &weights, &optim_state)?;
            if stopped {
                bar.inc(((epochs - last) * steps_per_epoch(kind)) as u64);
                print_line(
                    bar,
                    &format!(
                        "stage {stage}: no better held-out epoch in {} epochs, stage ended",
                        config.selection.patience
                    ),
                );
                break;
            }
        }
        if config.selection.patience > 0 {
            let restored;
            (model, restored) = tracker.restore(stage, last, model, out)?;
            if let Some(b) = restored {
                print_line(
                    bar,
                    &format!("stage {stage}: kept epoch {}, its best ({:.2} % held out)", b.epoch, 100.0 * b.score),
                );
                kept.push(b);
            }
            // The stage is done, with the weights it keeps: a resumed run goes on from here.
            if restored.is_some() || stopped {
                save_checkpoint(out, &header_after(epochs, &history, None, &kept), &model, &[])?;
            }
        }
        done = (stage + 1, 0);
    }

    finish(model, history, kept, config, out, &captures.held_out, start, &device)
}

/// After an epoch of stage kind `kind` on `order` of `set`: the batch-norm
/// statistics the next use reads, and the epoch's figures: the centroid
/// probe (the contrastive stage, on the pool) and the held-out accuracy
/// (the stages that train a classifier).
#[allow(clippy::too_many_arguments)]
fn evaluate_epoch(
    model: &CountModel,
    kind: StageKind,
    set: &Dataset,
    order: &[usize],
    labels: &[u32],
    held_out: &HeldOutSet,
    config: &TrainConfig,
    device: &Device,
) -> (Option<f64>, Option<f64>) {
    if kind == StageKind::EndToEnd {
        recalibrate_batch_norm(model, set, order, config, device);
    }
    let probe = if kind == StageKind::Contrastive {
        // Inference reads the running statistics, which trail the weights.
        recalibrate_batch_norm(model, set, order, config, device);
        centroid_probe(model, set, order, labels, held_out, config, device)
    } else {
        None
    };
    let test = (kind != StageKind::Contrastive && !held_out.captures.is_empty())
        .then(|| held_out_accuracy(model, held_out, config, device));
    (probe, test)
}

impl EpochLog {
    /// The log line of epoch `epoch` (0-based) of `stage`.
    fn of(
        stage: &Stage,
        epoch: usize,
        sums: &EpochSums,
        (probe_accuracy, test_accuracy): (Option<f64>, Option<f64>),
        config: &TrainConfig,
        started: Instant,
        minutes: f64,
    ) -> EpochLog {
        let steps = sums.steps.max(1) as f64;
        EpochLog {
            stage: stage.number,
            epoch: epoch + 1,
            loss: sums.loss / steps,
            train_accuracy: (sums.seen > 0).then(|| sums.correct as f64 / sums.seen as f64),
            test_accuracy,
            probe_accuracy,
            density_loss: (stage.kind == StageKind::Contrastive && config.density_weight > 0.0)
                .then(|| sums.density / steps),
            seconds: started.elapsed().as_secs_f64(),
            minutes,
            inherited: false,
        }
    }
}

/// A line above the progress bar (or on stderr where the bar is hidden).
fn print_line(bar: &ProgressBar, line: &str) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// Where a run starts: fresh weights, its checkpoint (`resume`), or the
/// trained model of `--init`; with the epochs already done (stage, epochs of
/// it) and, from a checkpoint, the optimizer's state.
struct Start {
    model: CountModel,
    history: Vec<EpochLog>,
    done: (u8, usize),
    optim: Option<Vec<u8>>,
    best: Option<select::Best>,
    kept: Vec<select::Best>,
}

/// The [`Start`] of `config`'s run in `out`. A checkpoint made with other
/// options, or on other captures than `data_identity` names, is refused.
fn starting_point(
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    data_identity: Option<&str>,
    device: &Device,
) -> anyhow::Result<Start> {
    // The density (and scene) heads train beside the encoder and live in the
    // checkpoint, not in the finished model ([`finish`] drops them).
    let with_head = |m: CountModel| with_training_heads(m, config, device);
    let model = with_head(config.net().init(device));
    if resume {
        let (head, weights, optim) = load_checkpoint(out)?;
        anyhow::ensure!(head.config == *config, "{}: the checkpoint was made with other options", out.display());
        if let (Some(was), Some(now)) = (&head.data, data_identity) {
            anyhow::ensure!(
                was == now,
                "{}: the checkpoint was trained on other captures ({was}); --data now holds {now}",
                out.display()
            );
        }
        let model = with_weights(model, weights)?;
        return Ok(Start {
            model,
            history: head.history,
            done: (head.stage, head.epochs_done),
            optim: Some(optim),
            best: head.best,
            kept: head.kept,
        });
    }
    let (model, history) = match &config.init {
        Some(init) => {
            let (m, history) = initial_model(init, config, device)?;
            (with_head(m), history)
        }
        None => (model, Vec::new()),
    };
    Ok(Start { model, history, done: (1, 0), optim: None, best: None, kept: Vec::new() })
}

/// The end of a finished run: `model.bpk`, the comparison with the `--init`
/// model on the held-out captures, `train.json` and `curves.png`.
#[allow(clippy::too_many_arguments)]
fn finish(
    mut model: CountModel,
    history: Vec<EpochLog>,
    kept_epochs: Vec<select::Best>,
    config: &TrainConfig,
    out: &Path,
    held_out: &HeldOutSet,
    start: Instant,
    device: &Device,
) -> anyhow::Result<TrainReport> {
    model.embedder.sync_running_stats();
    (model.density, model.scene) = (None, None);
    // A folder run names its held-out split; a simulated run's is its own set.
    let (test_indices, test_captures) = held_out.listing(config.simulate.is_none());
    // Both models on the same held-out captures: what the run bought, or lost.
    let mut kept_start = false;
    let init_comparison = match &config.init {
        Some(init) if !held_out.captures.is_empty() => {
            let before = load_model(init, device)?;
            let c = InitComparison {
                before: held_out_accuracy(&before, held_out, config, device),
                after: held_out_accuracy(&model, held_out, config, device),
            };
            if config.selection.keep_better && c.worse() {
                (model, kept_start) = (before, true);
            }
            Some(c)
        }
        _ => None,
    };
    let report = TrainReport {
        init_comparison,
        kept_epochs,
        kept_start,
        ..TrainReport::finished(history, (test_indices, test_captures), out, start)
    };
    let side = config.views.input_side(config.view_size as usize);
    let fields = run_fields([
        ("config", serde_json::to_value(config)?),
        ("macs_per_input", config.net().macs(side).into()),
        ("parameters", model.num_params().into()),
    ]);
    write_finished_run(out, &report, |tmp| model::save(&model, tmp), fields)?;
    Ok(report)
}

/// One epoch's figures as a line of text.
pub fn epoch_line(e: &EpochLog) -> String {
    let pct = |a: Option<f64>| a.map(|a| format!("{:6.2} %", 100.0 * a)).unwrap_or_else(|| "     -  ".into());
    format!(
        "stage {} epoch {:>3}  loss {:.4}  train acc {}  held-out acc {}  probe {}  {:.1} s  ({:.1} min)",
        e.stage,
        e.epoch,
        e.loss,
        pct(e.train_accuracy),
        pct(e.test_accuracy),
        pct(e.probe_accuracy),
        e.seconds,
        e.minutes
    ) + &e.density_loss.map(|d| format!("  density loss {d:.4}")).unwrap_or_default()
        + if e.inherited { "  (--init model's run)" } else { "" }
}

/// Training curves against training minutes: loss per stage, and accuracy
/// (stage 1: the nearest-centroid probe on the held-out set; stages 2 and 3:
/// the classifier on the held-out set and on the training batches).
pub fn curves(history: &[EpochLog]) -> image::RgbImage {
    use crate::plot::{Series, panel, side_by_side};
    use image::Rgb;
    // Older runs recorded no minutes: fall back to the epoch number.
    let timed = history.iter().any(|e| e.minutes > 0.0);
    let x = |i: usize, e: &EpochLog| if timed { e.minutes } else { (i + 1) as f64 };
    let of = |stages: &[u8], f: fn(&EpochLog) -> Option<f64>| {
        history
            .iter()
            .enumerate()
            .filter(|(_, e)| stages.contains(&e.stage))
            .filter_map(|(i, e)| f(e).map(|v| (x(i, e), v)))
            .collect::<Vec<_>>()
    };
    let axis = if timed { "training minutes" } else { "epoch" };
    let loss = panel(
        "loss",
        axis,
        &[
            Series { label: "SupCon (stage 1)", colour: Rgb([30, 90, 200]), points: of(&[1], |e| Some(e.loss)) },
            Series {
                label: "cross-entropy (stages 2, 3)",
                colour: Rgb([200, 40, 40]),
                points: of(&[2, 3], |e| Some(e.loss)),
            },
        ],
        420,
        280,
    );
    let acc = panel(
        "accuracy",
        axis,
        &[
            Series {
                label: "held-out, centroid probe",
                colour: Rgb([30, 90, 200]),
                points: of(&[1], |e| e.probe_accuracy),
            },
            Series { label: "train batches", colour: Rgb([40, 150, 60]), points: of(&[2, 3], |e| e.train_accuracy) },
            Series { label: "held-out", colour: Rgb([0, 0, 0]), points: of(&[2, 3], |e| e.test_accuracy) },
        ],
        420,
        280,
    );
    side_by_side(&[loss, acc])
}
