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

/// Everything that fixes a training run, nested the way Burn's examples nest
/// a training config: the network it trains ([`model::NetConfig`], what its
/// `model.bpk` says of itself), the optimiser ([`AdamConfig`]), the options
/// every trainer shares ([`RunOptions`]), then the recipe's own stages.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The network trained. `train.json` stores it under `net`; runs written
    /// before, as the flat options `max_count`, `view_size`, `widths`,
    /// `depth`, `fourier_weight` and `pooling`, which still read ([`stored_net`]).
    #[serde(flatten, with = "stored_net")]
    pub net: model::NetConfig,
    /// Adam's moments and epsilon (its learning rate is the stage's).
    #[serde(default = "AdamConfig::new")]
    pub optimizer: AdamConfig,
    /// Batches, learning rate and schedule, seed and split, augmentation,
    /// captures (stored flat, as the baselines store theirs).
    #[serde(flatten)]
    pub run: RunOptions,
    pub objective: Objective,
    pub contrastive_epochs: usize,
    pub classifier_epochs: usize,
    pub temperature: f32,
    /// How many independently augmented copies of each capture a stage-1
    /// batch holds (SupCon's multi-view batch): every anchor then has at
    /// least one positive of its own capture beside those of its count.
    #[serde(default = "one")]
    pub contrastive_views: usize,
    pub backend: Backend,
    /// Tiled input, or each view alone with the largest count taken.
    pub views: Views,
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

/// Two configs are the same run when they store the same (`AdamConfig`
/// has no `==`; a checkpoint is resumed only by the options it was made with).
impl PartialEq for TrainConfig {
    fn eq(&self, other: &Self) -> bool {
        serde_json::to_value(self).ok() == serde_json::to_value(other).ok()
    }
}

/// The options every trainer has, the contrastive model's and the
/// baselines': what each batch is, how the learning rate moves, the seed and
/// the split, the captures. Checked in one place ([`RunOptions::check`]),
/// named as `handcount train`'s flags.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunOptions {
    pub batch: usize,
    pub lr: f64,
    /// Learning rate over each stage's steps.
    #[serde(default)]
    pub schedule: Schedule,
    /// Steps of linear warm-up at the start of each stage (cosine schedule).
    #[serde(default)]
    pub warmup_steps: usize,
    pub seed: u64,
    pub test_share: f64,
    pub augment: bool,
    /// Train on fresh simulated captures every epoch instead of a dataset folder.
    #[serde(default)]
    pub simulate: Option<source::SimulatedData>,
    /// Shards of each batch, each on its own thread and model copy ([`step`]).
    #[serde(default = "one")]
    pub replicas: usize,
}

/// The recipe's: `handcount train`'s flags take their defaults from here.
impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            batch: 32,
            lr: 1e-3,
            schedule: Schedule::Cosine,
            warmup_steps: 100,
            seed: 0,
            test_share: 0.1,
            augment: true,
            simulate: None,
            replicas: 2,
        }
    }
}

impl RunOptions {
    /// The learning rate at step `t` of a stage of `total` steps whose rate is `base`.
    pub fn lr_at(&self, base: f64, t: usize, total: usize) -> f64 {
        self.schedule.lr(base, t, total, self.warmup_steps)
    }

    /// The augmentation a run's training batches get.
    pub fn augmentation(&self) -> Augment {
        if self.augment { Augment::DEFAULT } else { Augment::NONE }
    }

    /// Refuse options no trainer can run with, for a network of classes
    /// `0..=max_count` reading views of `view_size`.
    pub fn check(&self, max_count: usize, view_size: u32) -> anyhow::Result<()> {
        use anyhow::ensure;
        let sides = crate::dataset::VIEW_SIDES;
        ensure!(sides.contains(&view_size), "--size {view_size} is out of range {sides:?}");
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
        if let Some(sim) = &self.simulate {
            ensure!(
                sim.captures_per_epoch >= self.batch,
                "--captures-per-epoch {} is less than one batch (--batch {})",
                sim.captures_per_epoch,
                self.batch
            );
            ensure!(sim.held_out_captures >= 1, "--held-out-captures must be at least 1");
            sim.shape.check_max_count(max_count)?;
        }
        Ok(())
    }
}

/// How `train.json` and checkpoints store a run's network: `{"net": ..}`,
/// read also from the flat options of runs written before it was nested.
pub mod stored_net {
    use super::{Pooling, model::NetConfig};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize)]
    struct Nested<'a> {
        net: &'a NetConfig,
    }

    /// Either form: `net`, or the flat options (required then, as they were).
    #[derive(Deserialize)]
    struct Stored {
        net: Option<NetConfig>,
        max_count: Option<usize>,
        view_size: Option<u32>,
        widths: Option<[usize; 4]>,
        #[serde(default)]
        depth: [usize; 3],
        fourier_weight: Option<f32>,
        #[serde(default)]
        pooling: Pooling,
    }

    pub fn serialize<S: Serializer>(net: &NetConfig, s: S) -> Result<S::Ok, S::Error> {
        Nested { net }.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<NetConfig, D::Error> {
        use serde::de::Error;
        let stored = Stored::deserialize(d)?;
        if let Some(net) = stored.net {
            return Ok(net);
        }
        let (Some(max_count), Some(view_size), Some(fourier_weight)) =
            (stored.max_count, stored.view_size, stored.fourier_weight)
        else {
            return Err(D::Error::custom(
                "no network: neither `net` nor `max_count`, `view_size` and `fourier_weight`",
            ));
        };
        // What the flat options meant (the conversion they had).
        let net = NetConfig::new(max_count + 1)
            .with_view_size(view_size as usize)
            .with_widths(stored.widths.unwrap_or(NetConfig::new(1).widths))
            .with_extra_blocks((stored.depth != [0; 3]).then_some(stored.depth))
            .with_fourier_weight(fourier_weight);
        Ok(stored.pooling.apply(net))
    }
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
            net: model::NetConfig::new(6),
            optimizer: AdamConfig::new(),
            run: RunOptions::default(),
            objective: Objective::Supcon,
            contrastive_epochs: 20,
            classifier_epochs: 8,
            temperature: 0.1,
            contrastive_views: 2,
            backend: Backend::Flex,
            views: Views::Tiled,
            finetune_epochs: 0,
            finetune_lr: finetune_lr(),
            init: None,
            memory: 0,
            density_weight: 0.0,
            density_mass: data::DensityMass::View,
            classifier_lr: None,
            selection: select::Selection::default(),
            count_weights: None,
        }
    }
}

pub(super) fn one() -> usize {
    1
}

impl TrainConfig {
    /// The recipe's defaults for a model of shape `net`: what a model file
    /// alone tells of its run.
    pub fn for_net(net: &model::NetConfig) -> TrainConfig {
        TrainConfig { net: net.clone(), ..TrainConfig::default() }
    }

    /// The largest count the network predicts (its classes are 0..=this).
    pub fn max_count(&self) -> usize {
        self.net.classes.saturating_sub(1)
    }

    /// The side of each view the network reads (a side past `u32` reads as
    /// `u32::MAX`, which [`RunOptions::check`] refuses).
    pub fn view_size(&self) -> u32 {
        u32::try_from(self.net.view_size).unwrap_or(u32::MAX)
    }

    /// Refuse options a run cannot train with (named as `handcount train`'s
    /// flags), before anything is simulated or written: they would panic deep
    /// inside Burn, allocate without bound, or train to NaN.
    pub fn check(&self) -> anyhow::Result<()> {
        use anyhow::ensure;
        let classes = handcount_core::forward::MAX_CLASSES;
        let net = &self.net;
        ensure!((2..=classes).contains(&net.classes), "--max {} is out of range 1..={}", self.max_count(), classes - 1);
        self.run.check(self.max_count(), self.view_size())?;
        ensure!(
            (1..=self.run.batch).contains(&self.contrastive_views),
            "--contrastive-views {} is out of range 1..=--batch ({})",
            self.contrastive_views,
            self.run.batch
        );
        ensure!(
            self.backend.available(),
            "--backend ndarray needs handcount built with it: cargo build --release -p handcount --features ndarray"
        );
        ensure!(self.memory <= 65536, "--memory {} is out of range 0..=65536", self.memory);
        ensure!(
            net.widths.iter().all(|w| (1..=handcount_core::kernels::MAX_CHANNELS).contains(w)),
            "--widths {:?}: each must be in 1..={} (the core's largest layer)",
            net.widths,
            handcount_core::kernels::MAX_CHANNELS
        );
        ensure!(net.depth().iter().all(|&d| d <= 4), "--depth {:?}: at most 4 blocks a stage", net.depth());
        if let Some(w) = &self.count_weights {
            ensure!(
                w.len() <= net.classes
                    && w.iter().all(|v| v.is_finite() && (0.0..=100.0).contains(v))
                    && w.iter().any(|&v| v > 0.0),
                "--count-weights {w:?}: at most one weight per count 0..={}, each in 0..=100, one above 0",
                self.max_count()
            );
        }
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
            net.fourier_weight.is_finite() && net.fourier_weight.abs() <= 10.0,
            "--fourier-weight {} must be a number in -10..=10",
            net.fourier_weight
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
            Pooling::of(net) == Some(Pooling::Global) || self.views == Views::Tiled,
            "--pooling {} reads the tiles of the tiled image: it needs --views tiled",
            Pooling::of(net)
                .and_then(|p| clap::ValueEnum::to_possible_value(&p))
                .map_or("(another head)".into(), |v| v.get_name().to_owned())
        );
        if self.density_weight > 0.0 {
            ensure!(
                self.run.simulate.is_some() && self.views == Views::Tiled && self.objective == Objective::Supcon,
                "--density-weight needs --simulate (only simulated captures say where each object is), tiled \
                 views and the SupCon objective"
            );
        }
        Ok(())
    }
}

impl TrainConfig {
    /// Distinct training samples one optimiser step of a `kind` stage reads:
    /// stage 1 draws `batch / views` samples and repeats each `views` times.
    pub(super) fn samples_per_step(&self, kind: StageKind) -> usize {
        if kind == StageKind::Contrastive { (self.run.batch / self.repeats()).max(1) } else { self.run.batch }
    }

    /// Augmented copies of each sample in a stage-1 batch.
    pub(super) fn repeats(&self) -> usize {
        if self.objective == Objective::Supcon { self.contrastive_views.clamp(1, self.run.batch) } else { 1 }
    }

    /// Epochs of stage 1 (`contrastive`) or stage 2 that give at least
    /// `steps` optimiser steps over `train_samples` training samples (at
    /// least one epoch when `steps > 0`): a schedule in steps, for sets of a
    /// few hundred captures whose epoch is a dozen steps.
    pub fn epochs_for_steps(&self, steps: usize, train_samples: usize, contrastive: bool) -> usize {
        steps.div_ceil(self.steps_per_epoch(StageKind::of(contrastive), train_samples))
    }

    /// Optimiser steps of `epochs` epochs of stage 1 (`contrastive`) or stage
    /// 2 over `train_samples` training samples.
    pub fn steps_of_epochs(&self, epochs: usize, train_samples: usize, contrastive: bool) -> usize {
        epochs * self.steps_per_epoch(StageKind::of(contrastive), train_samples)
    }

    /// Optimiser steps an epoch of a `kind` stage over `train_samples`
    /// training samples takes (at least one).
    pub(super) fn steps_per_epoch(&self, kind: StageKind, train_samples: usize) -> usize {
        train_samples.div_ceil(self.samples_per_step(kind)).max(1)
    }

    /// Training samples of a folder run on `captures` captures (what its
    /// seeded split leaves for training).
    pub fn train_samples(&self, captures: usize) -> usize {
        let (train, _) = data::split(captures, self.run.test_share, self.run.seed);
        self.views.samples(&train).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_stores_its_network_nested_and_reads_the_flat_options_of_older_runs() {
        let config = TrainConfig {
            net: Pooling::Spatial.apply(model::NetConfig::new(4).with_view_size(32).with_extra_blocks(Some([1, 0, 1]))),
            run: RunOptions { batch: 16, seed: 9, ..RunOptions::default() },
            ..TrainConfig::default()
        };
        let json = serde_json::to_value(&config).unwrap();
        assert_eq!(json["net"]["classes"], 4);
        assert_eq!(json["batch"], 16, "the run options stay flat, as the baselines' do");
        assert!(json.get("max_count").is_none());
        let read: TrainConfig = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(read, config);
        assert_eq!(read.net.to_string(), config.net.to_string());

        // A run written before the network was nested: its flat options
        // mean the same network.
        let mut flat = json.as_object().unwrap().clone();
        flat.remove("net");
        flat.remove("optimizer");
        for (k, v) in [
            ("max_count", serde_json::json!(3)),
            ("view_size", serde_json::json!(32)),
            ("widths", serde_json::json!([16, 24, 48, 64])),
            ("depth", serde_json::json!([1, 0, 1])),
            ("fourier_weight", serde_json::json!(0.5)),
            ("pooling", serde_json::json!("spatial")),
        ] {
            flat.insert(k.into(), v);
        }
        let old: TrainConfig = serde_json::from_value(serde_json::Value::Object(flat.clone())).unwrap();
        assert_eq!(old, config);
        // Depth 0,0,0 and the global pool read as the network that never set them.
        flat.insert("depth".into(), serde_json::json!([0, 0, 0]));
        flat.insert("pooling".into(), serde_json::json!("global"));
        let plain: TrainConfig = serde_json::from_value(serde_json::Value::Object(flat.clone())).unwrap();
        assert_eq!(plain.net.to_string(), model::NetConfig::new(4).with_view_size(32).to_string());
        // Neither form: refused, saying so.
        flat.remove("max_count");
        let e = serde_json::from_value::<TrainConfig>(serde_json::Value::Object(flat)).unwrap_err();
        assert!(e.to_string().contains("no network"), "{e}");
    }
}
