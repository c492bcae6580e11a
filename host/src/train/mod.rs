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

pub mod data;
pub mod loss;
pub mod model;
pub mod select;
pub mod source;
pub mod step;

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

/// The CPU backends training can run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// Burn's pure-Rust CPU backend.
    Flex,
    /// Burn's ndarray backend (deprecated upstream; the `ndarray` feature).
    Ndarray,
}

impl Backend {
    /// Whether this build has the backend (ndarray is a cargo feature).
    pub fn available(self) -> bool {
        self == Backend::Flex || cfg!(feature = "ndarray")
    }

    /// The device, with gradients. Panics for a backend this build lacks
    /// ([`Backend::available`]; [`TrainConfig::check`] refuses it first).
    pub fn device(self) -> Device {
        #[allow(deprecated)]
        let d = match self {
            Backend::Flex => Device::flex(),
            #[cfg(feature = "ndarray")]
            Backend::Ndarray => Device::ndarray(),
            #[cfg(not(feature = "ndarray"))]
            Backend::Ndarray => panic!("this handcount is built without the ndarray feature"),
        };
        d.autodiff()
    }
}

/// What the encoder learns from in stage 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// Supervised contrastive loss on z' (stage 1), then the classifier (stage 2).
    Supcon,
    /// The same network trained end to end with cross-entropy alone (ablation).
    CrossEntropy,
}

/// Everything that fixes a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub objective: Objective,
    pub contrastive_epochs: usize,
    pub classifier_epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub temperature: f32,
    /// How many independently augmented copies of each capture a stage-1
    /// batch holds (SupCon's multi-view batch): every anchor then has at
    /// least one positive of its own capture beside those of its count.
    #[serde(default = "one")]
    pub contrastive_views: usize,
    /// `w1` of `z' = z + w1 * F(z)`; 0 is plain SupCon.
    pub fourier_weight: f32,
    pub seed: u64,
    pub test_share: f64,
    pub augment: bool,
    pub backend: Backend,
    /// Largest count the classifier predicts (classes 0..=max).
    pub max_count: usize,
    /// Side of each view the model reads (the tiled input is twice that).
    pub view_size: u32,
    /// Channels of the stem and the three residual stages
    /// ([`model::NetConfig::widths`]).
    #[serde(default = "default_widths")]
    pub widths: [usize; 4],
    /// Stride-1 residual blocks after each of the three down blocks
    /// ([`model::NetConfig::extra_blocks`]).
    #[serde(default)]
    pub depth: [usize; 3],
    /// Tiled input, or each view alone with the largest count taken.
    pub views: Views,
    /// Train on fresh simulated captures every epoch instead of a dataset folder.
    #[serde(default)]
    pub simulate: Option<source::SimulatedData>,
    /// Shards of each batch, each on its own thread and model copy ([`step`]).
    #[serde(default = "one")]
    pub replicas: usize,
    /// Learning rate over each stage's steps.
    #[serde(default)]
    pub schedule: Schedule,
    /// Steps of linear warm-up at the start of each stage (cosine schedule).
    #[serde(default)]
    pub warmup_steps: usize,
    /// Epochs of end-to-end fine-tuning (encoder, head and classifier, with
    /// cross-entropy) after stage 2 of SupCon.
    #[serde(default)]
    pub finetune_epochs: usize,
    /// Learning rate of that fine-tuning.
    #[serde(default = "finetune_lr")]
    pub finetune_lr: f64,
    /// Start from this trained model (a `model.bpk` with its `train.json`
    /// beside it) instead of fresh weights: a finished run continued on new
    /// captures, or a shipped model fine-tuned on recorded ones. Its run's
    /// curve is carried over ([`EpochLog::inherited`]).
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Rows of `z'` from earlier stage-1 steps of the epoch kept as further
    /// SupCon keys ([`loss::Memory`]; 0: none).
    #[serde(default)]
    pub memory: usize,
    /// Weight of the auxiliary density loss in stage 1 (0: none): a 1x1
    /// head on the encoder's last map predicts where the simulated objects
    /// are ([`data::density_targets`]), training only, never saved.
    #[serde(default)]
    pub density_weight: f32,
    /// What the density target sums to: the objects seen view by view
    /// (the shipped models), or the count, shared among the views or placed
    /// in the scene ([`data::DensityMass`]).
    #[serde(default)]
    pub density_mass: data::DensityMass,
    /// How the encoder's last map is pooled for the projection head.
    #[serde(default)]
    pub pooling: Pooling,
    /// Learning rate of stage 2 (the classifier alone); `lr` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub classifier_lr: Option<f64>,
    /// Model selection on the held-out split ([`select::Selection`]; off by default).
    #[serde(default, skip_serializing_if = "select::Selection::is_off")]
    pub selection: select::Selection,
}

/// How the encoder's last map becomes the vector the projection head reads
/// ([`model::NetConfig::pool_grid`], [`model::NetConfig::spatial_channels`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Pooling {
    /// One average over the whole tiled image (the paper's): the views'
    /// evidence is summed before the head sees it.
    #[default]
    Global,
    /// One average per view, concatenated: the head sees each view apart and
    /// can learn how they overlap (4x the head's first layer).
    PerView,
    /// No pool: a 1x1 convolution narrows the last map and the head reads
    /// every cell of every view, so it can learn where an object seen in
    /// one view must show in another (the cameras are fixed to the hand).
    Spatial,
    /// A transformer block across the last map's cells, then the average:
    /// each cell attends to the other views' cells. Float only.
    Attention,
}

impl Pooling {
    /// Channels the [`Pooling::Spatial`] narrowing keeps (8 x 8 cells x 8 =
    /// 512 values for the head at 64 px views).
    pub const SPATIAL_CHANNELS: usize = 8;

    /// `net` with this pooling.
    pub fn apply(self, net: model::NetConfig) -> model::NetConfig {
        match self {
            // The paper's network writes neither setting, so its model files
            // read the same as those written before the settings existed.
            Pooling::Global => net.with_pool_grid(None).with_spatial_channels(None).with_attention_layers(None),
            Pooling::PerView => net.with_pool_grid(Some(2)).with_spatial_channels(None).with_attention_layers(None),
            Pooling::Spatial => {
                net.with_pool_grid(None).with_spatial_channels(Some(Self::SPATIAL_CHANNELS)).with_attention_layers(None)
            }
            Pooling::Attention => net.with_pool_grid(None).with_spatial_channels(None).with_attention_layers(Some(1)),
        }
    }

    /// The pooling `net` was built with (None: not one of these).
    pub fn of(net: &model::NetConfig) -> Option<Pooling> {
        [Pooling::Global, Pooling::PerView, Pooling::Spatial, Pooling::Attention].into_iter().find(|p| {
            let c = p.apply(net.clone());
            (c.grid(), c.spatial(), c.attention()) == (net.grid(), net.spatial(), net.attention())
        })
    }
}

/// How the learning rate moves over a stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// `--lr` throughout.
    #[default]
    Constant,
    /// Linear warm-up over `warmup_steps`, then cosine decay to zero at the
    /// stage's last step.
    Cosine,
}

impl Schedule {
    /// The learning rate at step `t` of a stage of `total` steps.
    pub fn lr(self, base: f64, t: usize, total: usize, warmup: usize) -> f64 {
        match self {
            Schedule::Constant => base,
            Schedule::Cosine => {
                let warm = if warmup > 0 { ((t + 1) as f64 / warmup as f64).min(1.0) } else { 1.0 };
                let progress = t as f64 / total.max(1) as f64;
                base * warm * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
            }
        }
    }
}

fn finetune_lr() -> f64 {
    1e-4
}

/// The recipe's defaults: `handcount train`'s flags take theirs from here.
impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            objective: Objective::Supcon,
            contrastive_epochs: 20,
            classifier_epochs: 8,
            batch: 32,
            lr: 1e-3,
            temperature: 0.1,
            contrastive_views: 2,
            fourier_weight: model::NetConfig::new(1).fourier_weight,
            seed: 0,
            test_share: 0.1,
            augment: true,
            backend: Backend::Flex,
            max_count: 5,
            view_size: model::NetConfig::new(1).view_size as u32,
            widths: default_widths(),
            depth: [0; 3],
            views: Views::Tiled,
            simulate: None,
            replicas: 2,
            schedule: Schedule::Cosine,
            warmup_steps: 100,
            finetune_epochs: 0,
            finetune_lr: finetune_lr(),
            init: None,
            memory: 0,
            density_weight: 0.0,
            density_mass: data::DensityMass::View,
            pooling: Pooling::Global,
            classifier_lr: None,
            selection: select::Selection::default(),
        }
    }
}

fn one() -> usize {
    1
}

fn default_widths() -> [usize; 4] {
    model::NetConfig::new(1).widths
}

impl TrainConfig {
    /// The recipe's defaults for a model of shape `net`: what a model file
    /// alone tells of its run.
    pub fn for_net(net: &model::NetConfig) -> TrainConfig {
        TrainConfig {
            max_count: net.classes.saturating_sub(1),
            view_size: net.view_size as u32,
            widths: net.widths,
            depth: net.depth(),
            fourier_weight: net.fourier_weight,
            pooling: Pooling::of(net).unwrap_or_default(),
            ..TrainConfig::default()
        }
    }

    /// The network this run trains: what its `model.bpk` says of itself.
    pub fn net(&self) -> model::NetConfig {
        let net = model::NetConfig::new(self.max_count + 1)
            .with_view_size(self.view_size as usize)
            .with_widths(self.widths)
            .with_extra_blocks((self.depth != [0; 3]).then_some(self.depth))
            .with_fourier_weight(self.fourier_weight);
        self.pooling.apply(net)
    }

    /// Refuse options a run cannot train with (named as `handcount train`'s
    /// flags), before anything is simulated or written: they would panic deep
    /// inside Burn, allocate without bound, or train to NaN.
    pub fn check(&self) -> anyhow::Result<()> {
        use anyhow::ensure;
        let common = RunChecks {
            view_size: self.view_size,
            batch: self.batch,
            replicas: self.replicas,
            lr: self.lr,
            test_share: self.test_share,
            max_count: self.max_count,
            simulate: self.simulate.as_ref(),
        };
        common.check()?;
        ensure!(
            (1..=self.batch).contains(&self.contrastive_views),
            "--contrastive-views {} is out of range 1..=--batch ({})",
            self.contrastive_views,
            self.batch
        );
        ensure!(
            self.backend.available(),
            "--backend ndarray needs handcount built with it: cargo build --release -p handcount --features ndarray"
        );
        ensure!(self.memory <= 65536, "--memory {} is out of range 0..=65536", self.memory);
        ensure!(
            self.widths.iter().all(|w| (1..=handcount_core::kernels::MAX_CHANNELS).contains(w)),
            "--widths {:?}: each must be in 1..={} (the core's largest layer)",
            self.widths,
            handcount_core::kernels::MAX_CHANNELS
        );
        ensure!(self.depth.iter().all(|&d| d <= 4), "--depth {:?}: at most 4 blocks a stage", self.depth);
        let classes = handcount_core::forward::MAX_CLASSES;
        ensure!((1..classes).contains(&self.max_count), "--max {} is out of range 1..={}", self.max_count, classes - 1);
        let v = self.finetune_lr;
        ensure!(v > 0.0 && v <= 1.0, "--finetune-lr {v} must be a number above 0 and at most 1");
        if let Some(v) = self.classifier_lr {
            ensure!(v > 0.0 && v <= 1.0, "--classifier-lr {v} must be a number above 0 and at most 1");
        }
        ensure!(
            !self.selection.keep_better || self.init.is_some(),
            "keeping the better of the start and the trained model needs a start: --init"
        );
        ensure!(
            self.temperature >= 0.01 && self.temperature <= 10.0,
            "--temperature {} must be a number in 0.01..=10 (SupCon divides by it)",
            self.temperature
        );
        ensure!(
            self.fourier_weight.is_finite() && self.fourier_weight.abs() <= 10.0,
            "--fourier-weight {} must be a number in -10..=10",
            self.fourier_weight
        );
        ensure!(
            self.density_weight.is_finite() && (0.0..=100.0).contains(&self.density_weight),
            "--density-weight {} must be a number in 0..=100",
            self.density_weight
        );
        ensure!(
            self.density_weight > 0.0 || self.density_mass == data::DensityMass::View,
            "--density-mass {:?} changes the density loss's target: it needs --density-weight above 0",
            self.density_mass
        );
        ensure!(
            self.pooling == Pooling::Global || self.views == Views::Tiled,
            "--pooling {:?} reads the tiles of the tiled image: it needs --views tiled",
            self.pooling
        );
        if self.density_weight > 0.0 {
            ensure!(
                self.simulate.is_some() && self.views == Views::Tiled && self.objective == Objective::Supcon,
                "--density-weight needs --simulate (only simulated captures say where each object is), tiled \
                 views and the SupCon objective"
            );
        }
        Ok(())
    }
}

/// The options every trainer has (the contrastive model's and the
/// baselines'), checked in one place and named as `handcount train`'s flags.
pub(crate) struct RunChecks<'a> {
    pub(crate) view_size: u32,
    pub(crate) batch: usize,
    pub(crate) replicas: usize,
    pub(crate) lr: f64,
    pub(crate) test_share: f64,
    pub(crate) max_count: usize,
    pub(crate) simulate: Option<&'a source::SimulatedData>,
}

impl RunChecks<'_> {
    pub(crate) fn check(&self) -> anyhow::Result<()> {
        use anyhow::ensure;
        let sides = crate::dataset::VIEW_SIDES;
        ensure!(sides.contains(&self.view_size), "--size {} is out of range {sides:?}", self.view_size);
        ensure!((2..=4096).contains(&self.batch), "--batch {} is out of range 2..=4096", self.batch);
        ensure!((1..=64).contains(&self.replicas), "--replicas {} is out of range 1..=64", self.replicas);
        ensure!(
            self.batch >= 2 * self.replicas,
            "--batch {} is too small for {} replicas (each needs 2 captures or more)",
            self.batch,
            self.replicas
        );
        ensure!(self.lr > 0.0 && self.lr <= 1.0, "--lr {} must be a number above 0 and at most 1", self.lr);
        ensure!((0.0..0.9).contains(&self.test_share), "the test share {} is out of range 0..0.9", self.test_share);
        if let Some(sim) = self.simulate {
            ensure!(
                sim.captures_per_epoch >= self.batch,
                "--captures-per-epoch {} is less than one batch (--batch {})",
                sim.captures_per_epoch,
                self.batch
            );
            ensure!(sim.held_out_captures >= 1, "--held-out-captures must be at least 1");
            sim.shape.check_max_count(self.max_count)?;
        }
        Ok(())
    }
}

impl TrainConfig {
    /// Distinct training samples one optimiser step of a `kind` stage reads:
    /// stage 1 draws `batch / views` samples and repeats each `views` times.
    fn samples_per_step(&self, kind: StageKind) -> usize {
        if kind == StageKind::Contrastive { (self.batch / self.repeats()).max(1) } else { self.batch }
    }

    /// Augmented copies of each sample in a stage-1 batch.
    fn repeats(&self) -> usize {
        if self.objective == Objective::Supcon { self.contrastive_views.clamp(1, self.batch) } else { 1 }
    }

    /// Epochs of stage 1 (`contrastive`) or stage 2 that give at least
    /// `steps` optimiser steps over `train_samples` training samples (at
    /// least one epoch when `steps > 0`): a schedule in steps, for sets of a
    /// few hundred captures whose epoch is a dozen steps.
    pub fn epochs_for_steps(&self, steps: usize, train_samples: usize, contrastive: bool) -> usize {
        let kind = if contrastive { StageKind::Contrastive } else { StageKind::Classifier };
        let per_epoch = train_samples.div_ceil(self.samples_per_step(kind)).max(1);
        steps.div_ceil(per_epoch)
    }

    /// Training samples of a folder run on `captures` captures (what its
    /// seeded split leaves for training).
    pub fn train_samples(&self, captures: usize) -> usize {
        let (train, _) = data::split(captures, self.test_share, self.seed);
        self.views.samples(&train).len()
    }
}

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

#[derive(Clone, Debug, Serialize, Deserialize)]
struct CheckpointHeader {
    config: TrainConfig,
    /// Stage and epoch the checkpoint follows (both 1-based for epochs done).
    stage: u8,
    epochs_done: usize,
    history: Vec<EpochLog>,
    /// [`Dataset::fingerprint`] of a folder run's captures (a simulated run's
    /// are fixed by its options); absent in checkpoints made before it existed.
    #[serde(default)]
    data: Option<String>,
    /// With model selection: the best epoch of the stage in progress (its
    /// weights in [`select::BEST_WEIGHTS`]) and the epochs earlier stages kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    best: Option<select::Best>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    kept: Vec<select::Best>,
}

/// The files of a training run's folder: the checkpoint after every epoch,
/// then the model, its history and options, and the curves.
pub mod run_files {
    pub const CHECKPOINT: &str = "checkpoint.bin";
    pub const MODEL: &str = "model.bpk";
    pub const REPORT: &str = "train.json";
    pub const CURVES: &str = "curves.png";
    /// Every file a run writes (what `train --force` removes first).
    pub const ALL: [&str; 5] = [CHECKPOINT, MODEL, REPORT, CURVES, super::select::BEST_WEIGHTS];
}
use run_files::CHECKPOINT;

const MAGIC: &[u8; 8] = b"HCCKPT01";

/// A finished run.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub history: Vec<EpochLog>,
    pub test_indices: Vec<usize>,
    /// Names of the held-out captures (`handcount eval --held-out` reads them).
    pub test_captures: Vec<String>,
    pub model_path: PathBuf,
    pub seconds: f64,
    /// Every epoch done and the model written (see [`train_for`]).
    pub finished: bool,
    /// With `--init`: the starting model's and the trained model's accuracy
    /// on this run's held-out captures (training may have made it worse).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_comparison: Option<InitComparison>,
    /// With model selection: the epoch each stage kept, where it was not its last.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub kept_epochs: Vec<select::Best>,
    /// The run ended worse than its `--init` model on the held-out split,
    /// and its model file is that starting model ([`select::Selection::keep_better`]).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub kept_start: bool,
}

impl TrainReport {
    /// A run stopped after the epochs asked for (`--stop-after-epochs`):
    /// its curve so far and its checkpoint in `out`, no model yet.
    pub fn unfinished(history: Vec<EpochLog>, out: &Path, start: Instant) -> TrainReport {
        TrainReport {
            history,
            test_indices: Vec::new(),
            test_captures: Vec::new(),
            model_path: out.join(CHECKPOINT),
            seconds: start.elapsed().as_secs_f64(),
            finished: false,
            init_comparison: None,
            kept_epochs: Vec::new(),
            kept_start: false,
        }
    }
}

/// How a run that started from a trained model compares with that model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct InitComparison {
    pub before: f64,
    pub after: f64,
}

impl InitComparison {
    /// The trained model counts fewer held-out captures right than it started with.
    pub fn worse(&self) -> bool {
        self.after < self.before
    }
}

/// The model a `--init` run starts from and its run's epochs, refused when
/// it cannot be the start of `config`'s run (other classes, input or Fourier
/// weight: the weights would not mean what the run assumes).
fn initial_model(path: &Path, config: &TrainConfig, device: &Device) -> anyhow::Result<(CountModel, Vec<EpochLog>)> {
    let (was, _) = trained_run(path).with_context(|| format!("--init {}", path.display()))?;
    // The run's curve, when its train.json is there (a model file alone has none).
    let json = path.with_file_name(run_files::REPORT).exists().then(|| run_report(path)).transpose()?;
    let differs = |what: &str, a: String, b: String| {
        anyhow::anyhow!("--init {}: that model was trained with {what} {a}, this run has {b}", path.display())
    };
    if was.views != config.views {
        return Err(differs("--views", format!("{:?}", was.views), format!("{:?}", config.views)));
    }
    let model = load_model(path, device).with_context(|| format!("--init {}", path.display()))?;
    let (has, wants) = (&model.config, config.net());
    if has.classes != wants.classes {
        return Err(differs("--max", (has.classes - 1).to_string(), config.max_count.to_string()));
    }
    if has.view_size != wants.view_size {
        return Err(differs("--size", has.view_size.to_string(), config.view_size.to_string()));
    }
    if has.widths != wants.widths {
        return Err(differs("--widths", format!("{:?}", has.widths), format!("{:?}", wants.widths)));
    }
    if has.depth() != wants.depth() {
        return Err(differs("--depth", format!("{:?}", has.depth()), format!("{:?}", wants.depth())));
    }
    if Pooling::of(has) != Some(config.pooling) {
        let was = Pooling::of(has).map_or("another head".into(), |p| format!("{p:?}"));
        return Err(differs("--pooling", was, format!("{:?}", config.pooling)));
    }
    if has.fourier_weight != wants.fourier_weight {
        return Err(differs("--fourier-weight", has.fourier_weight.to_string(), config.fourier_weight.to_string()));
    }
    let mut history: Vec<EpochLog> =
        json.and_then(|j| serde_json::from_value(j["report"]["history"].clone()).ok()).unwrap_or_default();
    history.iter_mut().for_each(|e| e.inherited = true);
    Ok((model, history))
}

/// Share of `held`'s captures `model` counts right.
fn held_out_accuracy(model: &CountModel, held: &HeldOutSet, config: &TrainConfig, device: &Device) -> f64 {
    let pred = predict(model, &held.set, &held.captures, config, device);
    let right = pred.iter().zip(&held.captures).filter(|(p, i)| **p == held.labels[**i]).count();
    right as f64 / held.captures.len().max(1) as f64
}

pub(crate) fn write_atomically(path: &Path, parts: &[&[u8]]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        for p in parts {
            f.write_all(p)?;
        }
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

fn save_checkpoint(dir: &Path, header: &CheckpointHeader, model: &CountModel, optim: &[u8]) -> anyhow::Result<()> {
    write_checkpoint(dir, header, &weights_of(model)?, optim)
}

/// `model`'s weights in the checkpoint's form (burnpack).
fn weights_of(model: &CountModel) -> anyhow::Result<Vec<u8>> {
    model.embedder.sync_running_stats();
    Ok(model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?.to_vec())
}

/// `model` with the weights `bytes` ([`weights_of`]) hold.
fn with_weights(model: CountModel, bytes: Vec<u8>) -> anyhow::Result<CountModel> {
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    model.try_load_record(record).map_err(|e| anyhow::anyhow!("{e:?}"))
}

fn write_checkpoint(dir: &Path, header: &CheckpointHeader, weights: &[u8], optim: &[u8]) -> anyhow::Result<()> {
    write_checkpoint_file(dir, header, weights, optim)
}

fn load_checkpoint(dir: &Path) -> anyhow::Result<(CheckpointHeader, Vec<u8>, Vec<u8>)> {
    load_checkpoint_file(dir)
}

/// The checkpoint layout: magic, then header (JSON; each method has its
/// own), weights (burnpack) and optimizer state, each behind its length as
/// a little-endian u64.
pub(crate) fn write_checkpoint_file<H: Serialize>(
    dir: &Path,
    header: &H,
    weights: &[u8],
    optim: &[u8],
) -> anyhow::Result<()> {
    let head = serde_json::to_vec(header)?;
    let len = |b: &[u8]| (b.len() as u64).to_le_bytes();
    write_atomically(&dir.join(CHECKPOINT), &[MAGIC, &len(&head), &head, &len(weights), weights, &len(optim), optim])?;
    Ok(())
}

/// [`write_checkpoint_file`]'s header, weights and optimizer state.
pub(crate) fn load_checkpoint_file<H: serde::de::DeserializeOwned>(
    dir: &Path,
) -> anyhow::Result<(H, Vec<u8>, Vec<u8>)> {
    let path = dir.join(CHECKPOINT);
    let mut bytes = Vec::new();
    std::fs::File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .with_context(|| format!("--resume: cannot read the checkpoint {}", path.display()))?;
    let bad = || anyhow::anyhow!("{}: not a handcount checkpoint (truncated or corrupt)", path.display());
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(bad());
    }
    let mut at = 8;
    let mut take = |bytes: &[u8]| -> anyhow::Result<Vec<u8>> {
        let len = u64::from_le_bytes(bytes.get(at..at + 8).ok_or_else(bad)?.try_into()?) as usize;
        let out = bytes.get(at + 8..at + 8 + len).ok_or_else(bad)?.to_vec();
        at += 8 + len;
        Ok(out)
    };
    let head = take(&bytes)?;
    let weights = take(&bytes)?;
    let optim = take(&bytes)?;
    Ok((serde_json::from_slice(&head)?, weights, optim))
}

/// `model` with the training-only heads `config`'s density loss trains (and
/// the checkpoint holds).
fn with_training_heads(model: CountModel, config: &TrainConfig, device: &Device) -> CountModel {
    match (config.density_weight > 0.0, config.density_mass) {
        (false, _) => model,
        (true, data::DensityMass::Scene) => model.with_density_head(device).with_scene_head(device),
        (true, _) => model.with_density_head(device),
    }
}

/// The options and model of the run `dir`'s checkpoint, its training-only
/// heads included (which `model.bpk` drops): for looking at what those heads
/// learnt (`examples/scene_count.rs`).
pub fn checkpoint_model(dir: &Path, device: &Device) -> anyhow::Result<(TrainConfig, CountModel)> {
    let (head, weights, _) = load_checkpoint(dir)?;
    let config = head.config;
    let model = with_training_heads(config.net().init(device), &config, device);
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(weights))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let model = model.try_load_record(record).map_err(|e| anyhow::anyhow!("{}: {e:?}", dir.display()))?;
    Ok((config, model))
}

/// Rewrite the options stored in `dir`'s checkpoint (tests use it to stand in
/// for a run killed part-way; the checkpoint's state is left as it was).
pub fn retag_checkpoint(dir: &Path, config: &TrainConfig) -> anyhow::Result<()> {
    let (mut head, weights, optim) = load_checkpoint(dir)?;
    head.config = config.clone();
    write_checkpoint(dir, &head, &weights, &optim)
}

/// Which captures a training run held out: by name, or (older runs) by index.
pub enum HeldOut {
    Names(Vec<String>),
    Indices(Vec<usize>),
}

/// The options a model was trained with and the captures its run held out,
/// from the `train.json` beside it; for a model file alone, what the file
/// says of itself (tiled views, the recipe's defaults otherwise, nothing
/// held out).
pub fn trained_run(model: &Path) -> anyhow::Result<(TrainConfig, HeldOut)> {
    if !model.with_file_name(run_files::REPORT).exists()
        && let Some(net) = model::saved_config(model)?
    {
        return Ok((TrainConfig::for_net(&net), HeldOut::Names(Vec::new())));
    }
    trained_run_of(&run_report(model)?, model)
}

/// The `train.json` beside `model`, parsed.
fn run_report(model: &Path) -> anyhow::Result<serde_json::Value> {
    let path = model.with_file_name(run_files::REPORT);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: needed beside the model for its options", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", path.display()))
}

/// [`trained_run`] from `model`'s parsed `train.json`.
fn trained_run_of(json: &serde_json::Value, model: &Path) -> anyhow::Result<(TrainConfig, HeldOut)> {
    let path = model.with_file_name(run_files::REPORT);
    if let Some(method) = json["method"].as_str().filter(|m| *m != "contrastive") {
        anyhow::bail!(
            "{} is a {method} baseline (float only): `handcount eval` scores it; export, verify and the core run \
             the contrastive model",
            model.display()
        );
    }
    let config = serde_json::from_value(json["config"].clone())
        .with_context(|| format!("{}: no training options", path.display()))?;
    Ok((config, held_out_in(json)))
}

/// The held-out captures a run's parsed `train.json` lists.
fn held_out_in(json: &serde_json::Value) -> HeldOut {
    let report = &json["report"];
    match serde_json::from_value(report["test_captures"].clone()) {
        Ok(names) => HeldOut::Names(names),
        Err(_) => HeldOut::Indices(serde_json::from_value(report["test_indices"].clone()).unwrap_or_default()),
    }
}

/// The held-out captures of the run beside `model` (any method's
/// `train.json`), and the shape its simulated captures had, if any.
pub fn run_held_out(model: &Path) -> anyhow::Result<(HeldOut, Option<crate::sim::ObjectShape>)> {
    let json = run_report(model)?;
    let shape = serde_json::from_value(json["config"]["simulate"]["shape"].clone()).ok();
    Ok((held_out_in(&json), shape))
}

/// Load a model saved by [`train`] (`model.bpk`): its settings come from the
/// file itself ([`model::saved_config`]); a file saved before models carried
/// them takes them from the `train.json` beside it.
pub fn load_model(path: &Path, device: &Device) -> anyhow::Result<CountModel> {
    let config = match model::saved_config(path)? {
        Some(config) => config,
        None => trained_run(path)
            .with_context(|| {
                format!("{}: the file names no network settings, so they come from its run", path.display())
            })?
            .0
            .net(),
    };
    model::load_as(path, &config, device)
}

/// Shift the classifier's output biases by `ln(target_c / trained_c)` per
/// count. A model trained on `trained` count frequencies (balanced) then
/// predicts the most probable count for captures met with `target`'s
/// frequencies (Bayes' rule on its softmax; the "logit adjustment" of Menon et
/// al. 2021). Counts with no target weight keep a floor of 1e-6.
pub fn adjust_prior(mut model: CountModel, trained: &[f64], target: &[f64]) -> CountModel {
    model.classifier.fc2 = shift_bias(model.classifier.fc2, &prior_shift(trained, target));
    model
}

/// `ln(target_c / trained_c)` per count ([`adjust_prior`]), a floor of 1e-6 on both.
pub fn prior_shift(trained: &[f64], target: &[f64]) -> Vec<f32> {
    trained.iter().zip(target).map(|(&p, &q)| (q.max(1e-6) / p.max(1e-6)).ln() as f32).collect()
}

/// `layer` with `shift` added to its output biases (a layer without biases is returned as it is).
pub fn shift_bias(mut layer: burn::nn::Linear, shift: &[f32]) -> burn::nn::Linear {
    if let Some(bias) = layer.bias.take() {
        let n = shift.len();
        layer.bias = Some(bias.map(|b| {
            let device = b.device();
            b + Tensor::<1>::from_data(TensorData::new(shift.to_vec(), [n]), &device)
        }));
    }
    layer
}

/// The model of a trained run, its classifier corrected (when `prior` is
/// given) from the balanced counts every run trains on to the count
/// frequencies `prior` names, for captures of `data_shape` (the data's
/// `shape` column; else the shape a simulated run trained on). Only `paper`
/// depends on the shape.
pub fn load_with_prior(
    path: &Path,
    config: &TrainConfig,
    prior: Option<&crate::sim::CountSpec>,
    data_shape: Option<crate::sim::ObjectShape>,
    device: &Device,
) -> anyhow::Result<CountModel> {
    let mut model = load_model(path, device)?;
    let Some(prior) = prior else { return Ok(model) };
    let trained_shape = config.simulate.as_ref().map(|s| s.shape);
    let shift = balanced_to_prior(prior, data_shape.or(trained_shape), config.max_count, path)?;
    model.classifier.fc2 = shift_bias(model.classifier.fc2, &shift);
    Ok(model)
}

/// [`prior_shift`] from the balanced counts every run trains on to `prior`'s,
/// for captures of `shape` (the data's, else the run's); only `paper`
/// depends on the shape and needs one (`model` names the model in the error).
pub fn balanced_to_prior(
    prior: &crate::sim::CountSpec,
    shape: Option<crate::sim::ObjectShape>,
    max_count: usize,
    model: &Path,
) -> anyhow::Result<Vec<f32>> {
    use crate::sim::{CountSpec, ObjectShape};
    let shape = match (shape, prior) {
        (Some(shape), _) => shape,
        (None, CountSpec::Paper) => anyhow::bail!(
            "--prior paper needs the shape: neither the data (its `shape` column) nor {}'s train.json names one",
            model.display()
        ),
        (None, _) => ObjectShape::Sphere,
    };
    let trained = CountSpec::Balanced.probabilities(shape, max_count);
    Ok(prior_shift(&trained, &prior.probabilities(shape, max_count)))
}

/// Predicted counts for the captures `captures` of `set`, in batches; with
/// single views, the largest of each capture's four predictions.
pub fn predict(
    model: &CountModel,
    set: &Dataset,
    captures: &[usize],
    config: &TrainConfig,
    device: &Device,
) -> Vec<u32> {
    let model = model.valid();
    let device = device.clone().inner();
    let mut rng = crate::sim::capture_rng(0, 0);
    let samples = config.views.samples(captures);
    let mut per_sample = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(64) {
        let x = data::batch(set, config.views, chunk, Augment::NONE, &mut rng, &device);
        let logits = model.forward(x);
        per_sample.extend(logits.argmax(1).into_data().iter::<i64>().map(|p| p as u32));
    }
    per_sample.chunks(config.views.per_capture()).map(|c| c.iter().copied().max().unwrap_or(0)).collect()
}

/// `z'` of the `samples` of `set` (no augmentation), one row per sample.
fn embed(model: &CountModel, set: &Dataset, samples: &[usize], config: &TrainConfig, device: &Device) -> Vec<Vec<f32>> {
    let embedder = model.embedder.valid();
    let device = device.clone().inner();
    let mut rng = crate::sim::capture_rng(0, 0);
    let mut rows = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(64) {
        let x = data::batch(set, config.views, chunk, Augment::NONE, &mut rng, &device);
        let z = loss::fourier_features(embedder.project(x), model.fourier_weight());
        let flat: Vec<f32> = z.into_data().iter::<f32>().collect();
        rows.extend(flat.chunks(model::PROJECTION).map(|r| r.to_vec()));
    }
    rows
}

/// Captures of the training set whose `z'` the stage-1 probe averages per count.
const PROBE_CAPTURES: usize = 600;

/// How far stage 1 has come without a classifier: each held-out capture
/// gets the count whose mean training `z'` is nearest (by dot product) to its own.
fn centroid_probe(
    model: &CountModel,
    set: &Dataset,
    order: &[usize],
    labels: &[u32],
    held: &HeldOutSet,
    config: &TrainConfig,
    device: &Device,
) -> Option<f64> {
    if config.views != Views::Tiled || held.captures.is_empty() {
        return None;
    }
    let classes = config.max_count + 1;
    let probe: Vec<usize> = order.iter().copied().take(PROBE_CAPTURES).collect();
    let mut centroids = vec![vec![0.0f32; model::PROJECTION]; classes];
    for (z, &i) in embed(model, set, &probe, config, device).iter().zip(&probe) {
        centroids[labels[i] as usize].iter_mut().zip(z).for_each(|(c, v)| *c += v);
    }
    let right = embed(model, &held.set, &held.captures, config, device)
        .iter()
        .zip(&held.captures)
        .filter(|(z, i)| {
            let score = |c: &Vec<f32>| {
                c.iter().zip(z.iter()).map(|(a, b)| a * b).sum::<f32>()
                    / c.iter().map(|a| a * a).sum::<f32>().sqrt().max(1e-12)
            };
            let best = (0..classes).max_by(|&a, &b| score(&centroids[a]).total_cmp(&score(&centroids[b]))).unwrap_or(0);
            best as u32 == held.labels[**i]
        })
        .count();
    Some(right as f64 / held.captures.len() as f64)
}

/// Batches used to re-estimate batch-norm statistics.
const RECALIBRATION_BATCHES: usize = 30;

/// Re-estimate the encoder's batch-norm running statistics for the current
/// weights: forward passes in training mode over `samples`, no weight update.
/// During training the running averages trail weights that are still moving,
/// and inference with them scored far below the same model on batch statistics
/// (42 against 58 of 64 captures in one run); the frozen encoder of stage 2,
/// the stage-1 probe and the saved model read them.
fn recalibrate_batch_norm(model: &CountModel, set: &Dataset, samples: &[usize], config: &TrainConfig, device: &Device) {
    let aug = if config.augment { Augment::DEFAULT } else { Augment::NONE };
    recalibrate_embedder(&model.embedder, set, samples, config.views, (config.batch, aug, config.seed), device);
}

/// [`recalibrate_batch_norm`] for any embedder: [`RECALIBRATION_BATCHES`]
/// batches of `samples` (`how`: batch size, augmentation, seed), drawn in
/// a shuffled order of their own.
pub(crate) fn recalibrate_embedder(
    embedder: &model::Embedder,
    set: &Dataset,
    samples: &[usize],
    views: Views,
    how: (usize, Augment, u64),
    device: &Device,
) {
    let (batch, aug, seed) = how;
    let mut rng = crate::sim::capture_rng(seed ^ 0xba7c, 0);
    let mut order = samples.to_vec();
    order.shuffle(&mut rng);
    // Fold in updates still pending on other threads (the replicas' shards
    // run on rayon's workers), so that none of them lands afterwards.
    let _ = embedder.valid();
    for (k, chunk) in order.chunks(batch).take(RECALIBRATION_BATCHES).enumerate() {
        let x = data::batch(set, views, chunk, aug, &mut rng, device);
        // Momentum 1/(k+1): the statistics become the plain mean over these
        // batches, with nothing left of the values before (which depend on
        // how the replicas' updates interleaved), so a resumed run matches.
        let _ = embedder.with_bn_momentum(1.0 / (k + 1) as f64).project(x);
    }
    embedder.sync_running_stats();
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
            let order = data::balanced_epoch(&pool, &sample_labels, &mut rng);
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
    let model_path = out.join(run_files::MODEL);
    let tmp = out.join("model.bpk.tmp");
    model::save(&model, &tmp)?;
    std::fs::rename(&tmp, &model_path)?;
    let report = TrainReport {
        history,
        test_indices,
        test_captures,
        model_path,
        seconds: start.elapsed().as_secs_f64(),
        finished: true,
        init_comparison,
        kept_epochs,
        kept_start,
    };
    let side = config.views.input_side(config.view_size as usize);
    let json = serde_json::json!({
        "config": config,
        "report": report,
        "macs_per_input": config.net().macs(side),
        "parameters": model.num_params(),
    });
    write_atomically(&out.join(run_files::REPORT), &[serde_json::to_string_pretty(&json)?.as_bytes()])?;
    curves(&report.history).save(out.join(run_files::CURVES))?;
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
