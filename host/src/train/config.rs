//! Everything that fixes a training run ([`TrainConfig`]), its defaults
//! (the recipe `handcount train` runs) and the checks of its options.

use super::*;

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
    /// Hard-count mining: each stage-1 epoch draws count `c` in proportion
    /// to `count_weights[c]` instead of equally often
    /// ([`data::weighted_epoch`]); the classifier stages stay balanced, so
    /// the scores learn no prior from it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count_weights: Option<Vec<f64>>,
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

pub(super) fn finetune_lr() -> f64 {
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
            count_weights: None,
        }
    }
}

pub(super) fn one() -> usize {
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
        if let Some(w) = &self.count_weights {
            ensure!(
                w.len() <= self.max_count + 1
                    && w.iter().all(|v| v.is_finite() && (0.0..=100.0).contains(v))
                    && w.iter().any(|&v| v > 0.0),
                "--count-weights {w:?}: at most one weight per count 0..={}, each in 0..=100, one above 0",
                self.max_count
            );
        }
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
    pub(super) fn samples_per_step(&self, kind: StageKind) -> usize {
        if kind == StageKind::Contrastive { (self.batch / self.repeats()).max(1) } else { self.batch }
    }

    /// Augmented copies of each sample in a stage-1 batch.
    pub(super) fn repeats(&self) -> usize {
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
