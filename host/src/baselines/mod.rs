//! The paper's other counting methods, trained and scored beside the
//! contrastive model for the comparison (docs/COMPARISON.md): the
//! transformer on 12 x 12 patches ([`transformer`]) with the paper's
//! error-sensitive loss or plain cross-entropy ([`loss`]), the CSRNet-style
//! density map ([`density`]), the YOLO-style grid detector ([`detector`])
//! and the tactile readings alone ([`tactile`]).
//! Each is a [`BaselineNet`].
//!
//! A baseline trains end to end in one stage on the same captures as the
//! contrastive model ([`crate::train::Captures`]: a folder split 9:1, or
//! fresh simulated captures every epoch and a fixed held-out set), with the
//! same balanced draw, augmentation, learning-rate schedule, replicas on both
//! cores, per-epoch checkpoints and `--resume`, and writes the same run
//! files (`model.bpk`, `train.json`, `curves.png`). Its `model.bpk` names its
//! method and shape in the burnpack's metadata, so `handcount eval` scores it
//! like any float model. Float only: the quantizer and the core run the
//! contrastive network alone.

pub mod density;
pub mod detector;
pub mod loss;
pub mod tactile;
pub mod transformer;

use crate::dataset::Dataset;
use crate::train::data::{self, Augment, Views};
use crate::train::source::SimulatedData;
use crate::train::{Backend, Captures, EpochLog, HeldOutSet, Schedule, TrainReport, run_files};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams};
use burn::prelude::*;
use density::{Combine, DensityNet, DensityNetConfig};
use detector::{Detector, DetectorConfig};
use indicatif::ProgressBar;
use loss::CountLoss;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;
use tactile::{FusedNet, FusedNetConfig, TactileNet, TactileNetConfig};
use transformer::{PatchTransformer, PatchTransformerConfig};

/// Which counting method `handcount train` trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The product: the SupCon + Fourier encoder, then a classifier.
    #[default]
    Contrastive,
    /// The paper's transformer on 12 x 12-pixel patches, end to end.
    Transformer,
    /// A CSRNet-style density map of the objects; needs simulated captures.
    Density,
    /// A YOLO-style grid detector of the objects' boxes; needs simulated captures.
    Detector,
    /// The 96 tactile readings alone, through an MLP (`--objective`: the
    /// contrastive recipe or cross-entropy).
    Tactile,
    /// The tiled views and the tactile readings, fused after their
    /// encoders, cross-entropy end to end.
    TactileImages,
}

/// Everything that fixes a baseline's training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaselineConfig {
    pub method: Method,
    /// The transformer's loss.
    pub loss: CountLoss,
    /// The tactile MLP's recipe: SupCon + Fourier, or cross-entropy.
    pub objective: crate::train::Objective,
    /// SupCon's temperature and the Fourier weight `w1` (the tactile MLP's
    /// contrastive recipe).
    pub temperature: f32,
    pub fourier_weight: f32,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f32,
    pub schedule: Schedule,
    pub warmup_steps: usize,
    pub seed: u64,
    pub test_share: f64,
    pub augment: bool,
    pub max_count: usize,
    pub view_size: u32,
    pub simulate: Option<SimulatedData>,
    pub replicas: usize,
}

/// The weight decay baselines train with (the usual one for vision
/// transformers trained from scratch).
pub const WEIGHT_DECAY: f32 = 0.05;

impl BaselineConfig {
    /// The transformer a `--method transformer` run trains.
    pub fn transformer(&self) -> PatchTransformerConfig {
        PatchTransformerConfig::new(self.max_count + 1).with_view_size(self.view_size as usize)
    }

    /// The density network a `--method density` run trains.
    pub fn density(&self) -> DensityNetConfig {
        DensityNetConfig::new(self.max_count).with_view_size(self.view_size as usize)
    }

    /// The detector a `--method detector` run trains.
    pub fn detector(&self) -> DetectorConfig {
        DetectorConfig::new(self.max_count).with_view_size(self.view_size as usize)
    }

    /// The fused network a `--method tactile-images` run trains.
    pub fn fused(&self) -> FusedNetConfig {
        let net =
            crate::train::TrainConfig { max_count: self.max_count, view_size: self.view_size, ..Default::default() }
                .net()
                .with_fourier_weight(self.fourier_weight);
        FusedNetConfig::new(net).with_taxels(crate::sim::tactile::TAXELS)
    }

    /// The MLP a `--method tactile` run trains.
    pub fn tactile(&self) -> TactileNetConfig {
        TactileNetConfig::new(self.max_count + 1)
            .with_taxels(crate::sim::tactile::TAXELS)
            .with_contrastive(self.objective == crate::train::Objective::Supcon)
            .with_fourier_weight(self.fourier_weight)
            .with_temperature(self.temperature)
    }

    /// Refuse options the run cannot train with, before anything is simulated.
    pub fn check(&self) -> anyhow::Result<()> {
        use anyhow::ensure;
        ensure!(self.method != Method::Contrastive, "the contrastive model is not a baseline");
        ensure!(
            !matches!(self.method, Method::Density | Method::Detector) || self.simulate.is_some(),
            "--method {} needs --simulate: only simulated captures say where each object is",
            if self.method == Method::Density { "density" } else { "detector" }
        );
        crate::train::RunChecks {
            view_size: self.view_size,
            batch: self.batch,
            replicas: self.replicas,
            lr: self.lr,
            test_share: self.test_share,
            max_count: self.max_count,
            simulate: self.simulate.as_ref(),
        }
        .check()?;
        ensure!(self.epochs >= 1, "--epochs must be at least 1");
        ensure!(
            (0.0..=1.0).contains(&self.weight_decay),
            "the weight decay {} is out of range 0..=1",
            self.weight_decay
        );
        ensure!((1..=15).contains(&self.max_count), "--max {} is out of range 1..=15", self.max_count);
        Ok(())
    }
}

/// What a baseline's network reads of a capture.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Needs {
    /// The tiled views.
    pub images: bool,
    /// The tactile readings.
    pub tactile: bool,
    /// Training targets made from the objects' marks.
    pub targets: Option<Targets>,
}

/// Training targets made from the objects' marks (simulated captures, or a
/// folder's `objects.csv`), moved with each view's augmentation shift.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Targets {
    /// A density map at this stride ([`data::density_targets_at`]).
    Density { stride: usize },
    /// The detector's grid of boxes ([`detector::grid_targets`]).
    Boxes,
}

/// A batch as a baseline reads it (what its [`Needs`] ask for).
#[derive(Clone, Debug)]
pub struct Inputs {
    /// Tiled views `[B, 3, 2S, 2S]`.
    pub images: Option<Tensor<4>>,
    /// Tactile readings `[B, taxels]`.
    pub tactile: Option<Tensor<2>>,
    /// Density targets `[B, 1, G, G]`.
    pub targets: Option<Tensor<4>>,
}

/// [`Inputs`]' values, made on the batch thread.
struct InputsData {
    images: Option<TensorData>,
    tactile: Option<TensorData>,
    targets: Option<TensorData>,
}

impl InputsData {
    /// The `samples` of `set` as `needs` asks, augmented by `aug`.
    fn new<R: rand::Rng>(set: &Dataset, samples: &[usize], needs: Needs, aug: Augment, rng: &mut R) -> Self {
        let (images, targets) = if needs.images {
            let (x, shifts) = data::batch_data_and_shifts(set, Views::Tiled, samples, aug, rng);
            let targets = match needs.targets {
                Some(Targets::Density { stride }) => data::density_targets_at(set, samples, &shifts, stride),
                Some(Targets::Boxes) => detector::grid_targets(set, samples, &shifts),
                None => None,
            };
            (Some(x), targets)
        } else {
            (None, None)
        };
        let tactile = if needs.tactile { tactile::batch_data(set, samples) } else { None };
        InputsData { images, tactile, targets }
    }

    /// Whether every input `needs` asks for is there.
    fn complete(&self, needs: Needs) -> bool {
        (!needs.images || self.images.is_some())
            && (!needs.tactile || self.tactile.is_some())
            && (needs.targets.is_none() || self.targets.is_some())
    }

    fn tensors(self, device: &Device) -> Inputs {
        Inputs {
            images: self.images.map(|d| Tensor::from_data(d, device)),
            tactile: self.tactile.map(|d| Tensor::from_data(d, device)),
            targets: self.targets.map(|d| Tensor::from_data(d, device)),
        }
    }
}

impl Inputs {
    /// Rows `r` of every input.
    fn slice(&self, r: std::ops::Range<usize>) -> Inputs {
        Inputs {
            images: self.images.clone().map(|t| t.slice(r.clone())),
            tactile: self.tactile.clone().map(|t| t.slice(r.clone())),
            targets: self.targets.clone().map(|t| t.slice(r)),
        }
    }

    fn images(&self) -> Tensor<4> {
        self.images.clone().expect("the network's Needs ask for the views")
    }

    fn tactile(&self) -> Tensor<2> {
        self.tactile.clone().expect("the network's Needs ask for the tactile readings")
    }
}

/// What the trainer needs of a baseline's network.
pub trait BaselineNet: Module + Clone + std::fmt::Debug + Send + Sync + Sized {
    /// The burnpack metadata key under which its file keeps its settings.
    const KEY: &'static str;
    /// What it reads.
    const NEEDS: Needs = Needs { images: true, tactile: false, targets: None };
    /// What fixes its shape; saved as JSON under [`Self::KEY`].
    type Settings: burn::config::Config;
    /// A fresh network for `config`'s run.
    fn build(config: &BaselineConfig, device: &Device) -> Self;
    fn settings(&self) -> &Self::Settings;
    /// A fresh network of these settings (weights then loaded into it).
    fn from_settings(settings: &Self::Settings, device: &Device) -> Self;
    /// The batch's loss and its predicted counts.
    fn loss(&self, inputs: &Inputs, labels: &[u32], loss: CountLoss) -> (Tensor<1>, Vec<u32>);
    /// Whether the loss couples the batch's rows (SupCon): then a step runs
    /// on one shard, since the shards' losses would not add up to it.
    fn coupled(&self) -> bool {
        false
    }
    /// Predicted counts.
    fn counts(&self, inputs: &Inputs) -> Vec<u32>;
    fn macs(&self) -> u64;
    /// After each epoch's steps, on the epoch's captures and balanced order
    /// (batch-norm statistics re-estimated for the weights as they are).
    fn after_epoch(&self, _set: &Dataset, _order: &[usize], _config: &BaselineConfig, _device: &Device) {}
    /// Settle what the finished run measures on its held-out captures.
    fn finish(&mut self, _held_out: &HeldOutSet) {}
}

fn argmax(logits: &Tensor<2>) -> Vec<u32> {
    logits.clone().argmax(1).into_data().iter::<i64>().map(|p| p as u32).collect()
}

impl BaselineNet for PatchTransformer {
    type Settings = PatchTransformerConfig;
    const KEY: &'static str = "handcount.transformer";
    fn build(config: &BaselineConfig, device: &Device) -> Self {
        config.transformer().init(device)
    }
    fn settings(&self) -> &PatchTransformerConfig {
        &self.config
    }
    fn from_settings(settings: &PatchTransformerConfig, device: &Device) -> Self {
        settings.init(device)
    }
    fn loss(&self, inputs: &Inputs, labels: &[u32], loss: CountLoss) -> (Tensor<1>, Vec<u32>) {
        let logits = self.forward(inputs.images());
        let predicted = argmax(&logits);
        (loss.forward(logits, labels), predicted)
    }
    fn counts(&self, inputs: &Inputs) -> Vec<u32> {
        argmax(&self.forward(inputs.images()))
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
}

/// How a density network's counts are combined when it trains and when
/// the trainer scores its held-out captures.
const TRAINING_COMBINE: Combine = Combine::MaxOverViews;

impl BaselineNet for DensityNet {
    type Settings = DensityNetConfig;
    const KEY: &'static str = "handcount.density";
    const NEEDS: Needs =
        Needs { images: true, tactile: false, targets: Some(Targets::Density { stride: density::STRIDE }) };
    fn build(config: &BaselineConfig, device: &Device) -> Self {
        config.density().init(device)
    }
    fn settings(&self) -> &DensityNetConfig {
        &self.config
    }
    fn from_settings(settings: &DensityNetConfig, device: &Device) -> Self {
        settings.init(device)
    }
    fn loss(&self, inputs: &Inputs, _: &[u32], _: CountLoss) -> (Tensor<1>, Vec<u32>) {
        let map = self.forward(inputs.images());
        let predicted = self.counts_of(map.clone().detach(), TRAINING_COMBINE);
        let target = inputs.targets.clone().expect("density batches carry their targets (NEEDS)");
        (density::map_loss(map, target), predicted)
    }
    fn counts(&self, inputs: &Inputs) -> Vec<u32> {
        self.counts_of(self.forward(inputs.images()), TRAINING_COMBINE)
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
    /// The mean target mass per held object over the held-out captures:
    /// how many views an object shows in ([`Combine::MassOverViews`]).
    fn finish(&mut self, held: &HeldOutSet) {
        let shifts = vec![[(0, 0); 4]; held.captures.len()];
        let Some(targets) = data::density_targets_at(&held.set, &held.captures, &shifts, density::STRIDE) else {
            return;
        };
        let mass: f32 = targets.iter::<f32>().sum();
        let objects: u32 = held.captures.iter().map(|&i| held.labels[i]).sum();
        if objects > 0 && mass > 0.0 {
            self.config.views_per_object = mass / objects as f32;
        }
    }
}

/// How a detector's views are combined while it trains.
const DETECTOR_COMBINE: Combine = Combine::MaxOverViews;

impl BaselineNet for Detector {
    type Settings = DetectorConfig;
    const KEY: &'static str = "handcount.detector";
    const NEEDS: Needs = Needs { images: true, tactile: false, targets: Some(Targets::Boxes) };
    fn build(config: &BaselineConfig, device: &Device) -> Self {
        config.detector().init(device)
    }
    fn settings(&self) -> &DetectorConfig {
        &self.config
    }
    fn from_settings(settings: &DetectorConfig, device: &Device) -> Self {
        settings.init(device)
    }
    fn loss(&self, inputs: &Inputs, _: &[u32], _: CountLoss) -> (Tensor<1>, Vec<u32>) {
        let grid = self.forward(inputs.images());
        let predicted = self.counts_of(&self.detect(grid.clone().detach()), DETECTOR_COMBINE);
        let target = inputs.targets.clone().expect("detector batches carry their boxes (NEEDS)");
        (detector::detection_loss(grid, target), predicted)
    }
    fn counts(&self, inputs: &Inputs) -> Vec<u32> {
        self.counts_of(&self.detect(self.forward(inputs.images())), DETECTOR_COMBINE)
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
    /// The mean number of views in which a held object is seen (a box of
    /// an object at least a quarter visible), over the held-out captures.
    fn finish(&mut self, held: &HeldOutSet) {
        let Some(truth) = detector::ground_truth(&held.set, &held.captures) else { return };
        let boxes: usize = truth.iter().map(|views| views.iter().map(Vec::len).sum::<usize>()).sum();
        let objects: u32 = held.captures.iter().map(|&i| held.labels[i]).sum();
        if objects > 0 && boxes > 0 {
            self.config.views_per_object = boxes as f32 / objects as f32;
        }
    }
}

impl BaselineNet for TactileNet {
    type Settings = TactileNetConfig;
    const KEY: &'static str = "handcount.tactile";
    const NEEDS: Needs = Needs { images: false, tactile: true, targets: None };
    fn build(config: &BaselineConfig, device: &Device) -> Self {
        config.tactile().init(device)
    }
    fn settings(&self) -> &TactileNetConfig {
        &self.config
    }
    fn from_settings(settings: &TactileNetConfig, device: &Device) -> Self {
        settings.init(device)
    }
    fn loss(&self, inputs: &Inputs, labels: &[u32], _: CountLoss) -> (Tensor<1>, Vec<u32>) {
        let (loss, logits) = TactileNet::loss(self, inputs.tactile(), labels);
        (loss, argmax(&logits))
    }
    fn coupled(&self) -> bool {
        self.config.contrastive
    }
    fn counts(&self, inputs: &Inputs) -> Vec<u32> {
        argmax(&self.forward(inputs.tactile()))
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
}

impl BaselineNet for FusedNet {
    type Settings = FusedNetConfig;
    const KEY: &'static str = "handcount.tactile-images";
    const NEEDS: Needs = Needs { images: true, tactile: true, targets: None };
    fn build(config: &BaselineConfig, device: &Device) -> Self {
        config.fused().init(device)
    }
    fn settings(&self) -> &FusedNetConfig {
        &self.config
    }
    fn from_settings(settings: &FusedNetConfig, device: &Device) -> Self {
        settings.init(device)
    }
    fn loss(&self, inputs: &Inputs, labels: &[u32], loss: CountLoss) -> (Tensor<1>, Vec<u32>) {
        let logits = self.forward(inputs.images(), inputs.tactile());
        let predicted = argmax(&logits);
        (loss.forward(logits, labels), predicted)
    }
    fn counts(&self, inputs: &Inputs) -> Vec<u32> {
        argmax(&self.forward(inputs.images(), inputs.tactile()))
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
    /// The image encoder's batch-norm statistics, re-estimated on the
    /// epoch's balanced draw: the running averages trail weights that are
    /// still moving (as the contrastive model's do, `train`).
    fn after_epoch(&self, set: &Dataset, order: &[usize], config: &BaselineConfig, device: &Device) {
        let aug = if config.augment { Augment::DEFAULT } else { Augment::NONE };
        crate::train::recalibrate_embedder(
            &self.embedder,
            set,
            order,
            Views::Tiled,
            (config.batch, aug, config.seed),
            device,
        );
    }
}

/// A baseline's model file, read back: which network, with its weights.
#[derive(Debug)]
pub enum SavedBaseline {
    Transformer(Box<PatchTransformer>),
    Density(Box<DensityNet>),
    Detector(Box<Detector>),
    Tactile(Box<TactileNet>),
    TactileImages(Box<FusedNet>),
}

impl SavedBaseline {
    /// The baseline in `path`, or `None` for a file that is not one (the
    /// contrastive model's).
    pub fn load(path: &Path, device: &Device) -> anyhow::Result<Option<SavedBaseline>> {
        let reader = burn_pack::Reader::from_file(path).map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
        let meta = reader.metadata();
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::Transformer(Box::new(m))));
        }
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::Density(Box::new(m))));
        }
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::Detector(Box::new(m))));
        }
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::TactileImages(Box::new(m))));
        }
        Ok(read(meta, path, device)?.map(|m| SavedBaseline::Tactile(Box::new(m))))
    }

    /// Side of each view it reads.
    pub fn view_size(&self) -> usize {
        match self {
            SavedBaseline::Transformer(m) => m.config.view_size,
            SavedBaseline::Density(m) => m.config.view_size,
            SavedBaseline::Detector(m) => m.config.view_size,
            SavedBaseline::TactileImages(m) => m.config.net.view_size,
            // It reads no views; captures load at the training size.
            SavedBaseline::Tactile(_) => crate::train::TrainConfig::default().view_size as usize,
        }
    }

    /// Counts it can say: 0..classes.
    pub fn classes(&self) -> usize {
        match self {
            SavedBaseline::Transformer(m) => m.config.classes,
            SavedBaseline::Density(m) => m.config.max_count + 1,
            SavedBaseline::Detector(m) => m.config.max_count + 1,
            SavedBaseline::Tactile(m) => m.config.classes,
            SavedBaseline::TactileImages(m) => m.config.net.classes,
        }
    }

    /// The transformer's head biases shifted by `shift`
    /// ([`crate::train::prior_shift`]): the contrastive classifier's prior
    /// correction. A density map has no class prior to correct.
    pub fn adjust_prior(self, shift: &[f32]) -> anyhow::Result<SavedBaseline> {
        match self {
            SavedBaseline::Transformer(mut m) => {
                m.head = crate::train::shift_bias(m.head, shift);
                Ok(SavedBaseline::Transformer(m))
            }
            SavedBaseline::Tactile(mut m) => {
                m.head = crate::train::shift_bias(m.head, shift);
                Ok(SavedBaseline::Tactile(m))
            }
            SavedBaseline::TactileImages(mut m) => {
                m.fc2 = crate::train::shift_bias(m.fc2, shift);
                Ok(SavedBaseline::TactileImages(m))
            }
            SavedBaseline::Density(_) | SavedBaseline::Detector(_) => {
                anyhow::bail!("--prior: a density map or a detector has no class prior to correct")
            }
        }
    }

    /// Predicted counts for the captures `captures` of `set`; a density map's
    /// views combined by `combine` (default: the views' maximum).
    pub fn predict(
        &self,
        set: &Dataset,
        captures: &[usize],
        combine: Option<Combine>,
        device: &Device,
    ) -> anyhow::Result<Vec<u32>> {
        match self {
            SavedBaseline::Transformer(m) => predict(&**m, set, captures, device),
            SavedBaseline::Tactile(m) => predict(&**m, set, captures, device),
            SavedBaseline::TactileImages(m) => predict(&**m, set, captures, device),
            SavedBaseline::Density(m) => {
                let rule = combine.unwrap_or(TRAINING_COMBINE);
                let model = m.valid();
                let mut out = Vec::with_capacity(captures.len());
                for_batches(set, captures, DensityNet::NEEDS, device, |inputs| {
                    out.extend(model.counts_of(model.forward(inputs.images()), rule))
                })?;
                Ok(out)
            }
            SavedBaseline::Detector(m) => {
                let rule = combine.unwrap_or(DETECTOR_COMBINE);
                let model = m.valid();
                let mut out = Vec::with_capacity(captures.len());
                for_batches(set, captures, Detector::NEEDS, device, |inputs| {
                    out.extend(model.counts_of(&model.detect(model.forward(inputs.images())), rule))
                })?;
                Ok(out)
            }
        }
    }

    /// A detector's average precision at IoU 0.5 on `captures` of `set`
    /// against the boxes of the objects seen in each view; `None` for the
    /// other baselines, or when the set has no object marks (`objects.csv`).
    pub fn box_ap(&self, set: &Dataset, captures: &[usize], device: &Device) -> anyhow::Result<Option<f64>> {
        let SavedBaseline::Detector(m) = self else { return Ok(None) };
        let Some(truth) = detector::ground_truth(set, captures) else { return Ok(None) };
        let model = m.valid();
        let mut found = Vec::with_capacity(captures.len());
        for_batches(set, captures, Detector::NEEDS, device, |inputs| {
            found.extend(model.detect(model.forward(inputs.images())))
        })?;
        let mut scored = Vec::new();
        let mut truths = 0;
        for (detections, views) in found.iter().zip(&truth) {
            for v in handcount_core::View::ALL {
                let here: Vec<_> = detections.iter().filter(|d| d.view == v).copied().collect();
                scored.extend(detector::match_detections(&here, &views[v.index()]));
                truths += views[v.index()].len();
            }
        }
        Ok(Some(detector::average_precision(&mut scored, truths)))
    }
}

/// `f` on the inputs of `captures` of `set` in batches of 64, unaugmented,
/// on the inference device. Refused when the set lacks what `needs` asks.
fn for_batches(
    set: &Dataset,
    captures: &[usize],
    needs: Needs,
    device: &Device,
    mut f: impl FnMut(Inputs),
) -> anyhow::Result<()> {
    let device = device.clone().inner();
    let mut rng = crate::sim::capture_rng(0, 0);
    // Targets are for training only.
    let needs = Needs { targets: None, ..needs };
    for chunk in captures.chunks(64) {
        let data = InputsData::new(set, chunk, needs, Augment::NONE, &mut rng);
        anyhow::ensure!(
            data.complete(needs),
            "{} has no tactile readings (a tactile.csv in every capture) for this model",
            set.root.display()
        );
        f(data.tensors(&device));
    }
    Ok(())
}

/// The `M` saved in `path` (whose burnpack metadata is `meta`), or `None`
/// when the file is not an `M`.
fn read<M: BaselineNet>(
    meta: &std::collections::BTreeMap<String, String>,
    path: &Path,
    device: &Device,
) -> anyhow::Result<Option<M>> {
    let Some(text) = meta.get(M::KEY) else { return Ok(None) };
    let settings: M::Settings = serde_json::from_str(text)
        .map_err(|e| anyhow::anyhow!("{}: its {} settings do not read: {e}", path.display(), M::KEY))?;
    let record = burn::store::ModuleRecord::load(path).map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
    let model = M::from_settings(&settings, device).try_load_record(record);
    Ok(Some(model.map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?))
}

fn save<M: BaselineNet>(model: &M, path: &Path) -> anyhow::Result<()> {
    let bytes = model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let tensors =
        burn_pack::Reader::from_bytes(bytes).and_then(|r| r.into_tensors()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    burn_pack::Writer::new(tensors)
        .with_metadata(M::KEY, &serde_json::to_string(model.settings())?)
        .auto_extension(false)
        .write_to_file(path)
        .map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))
}

/// Predicted counts (inference mode) for the captures `captures` of `set`.
fn predict<M: BaselineNet>(model: &M, set: &Dataset, captures: &[usize], device: &Device) -> anyhow::Result<Vec<u32>> {
    let model = model.valid();
    let mut out = Vec::with_capacity(captures.len());
    for_batches(set, captures, M::NEEDS, device, |inputs| out.extend(model.counts(&inputs)))?;
    Ok(out)
}

fn held_out_accuracy<M: BaselineNet>(model: &M, held: &HeldOutSet, device: &Device) -> anyhow::Result<f64> {
    let pred = predict(model, &held.set, &held.captures, device)?;
    let right = pred.iter().zip(&held.captures).filter(|(p, i)| **p == held.labels[**i]).count();
    Ok(right as f64 / held.captures.len().max(1) as f64)
}

/// One step's loss, right predictions and gradients over `shards` parts of
/// the batch, each on its own thread and model copy. Every loss here is a
/// mean of per-capture terms, so each shard's loss weighted by its share of
/// the rows sums to the whole batch's, and so do the gradients.
pub fn step<M: BaselineNet>(
    model: &M,
    inputs: &Inputs,
    labels: &[u32],
    loss: CountLoss,
    shards: usize,
) -> (f64, usize, GradientsParams) {
    let rows = labels.len();
    let ranges = crate::train::step::shard_ranges(rows, if model.coupled() { 1 } else { shards });
    let models = crate::train::step::replicas(model, ranges.len());
    let parts: Vec<_> = ranges.iter().map(|r| (inputs.slice(r.clone()), r.clone())).collect();
    let results: Vec<(f64, usize, _)> = models
        .par_iter()
        .zip(parts)
        .map(|(m, (inputs, r))| {
            let y = &labels[r.clone()];
            let (l, predicted) = m.loss(&inputs, y, loss);
            let right = predicted.iter().zip(y).filter(|(p, t)| p == t).count();
            let l = l * (r.len() as f32 / rows as f32);
            (l.clone().into_scalar::<f32>() as f64, right, l.backward())
        })
        .collect();
    let mut acc = GradientsAccumulator::<M>::new();
    let (mut value, mut right) = (0.0, 0);
    for (m, (v, r, g)) in models.iter().zip(results) {
        value += v;
        right += r;
        acc.accumulate(model, GradientsParams::from_grads(g, m));
    }
    (value, right, acc.grads())
}

/// What a baseline's checkpoint says of its run.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct CheckpointHeader {
    config: BaselineConfig,
    epochs_done: usize,
    history: Vec<EpochLog>,
    /// A folder run's captures ([`Dataset::fingerprint`]).
    data: Option<String>,
}

/// Train `config`'s baseline on `set` (a folder) or on fresh simulated
/// captures (`config.simulate`, `set = None`) into `out`; with `resume`,
/// from `out`'s checkpoint; with `stop_after`, at most that many epochs in
/// this call (the report is then unfinished).
pub fn train(
    set: Option<&Dataset>,
    config: &BaselineConfig,
    out: &Path,
    resume: bool,
    bar: &ProgressBar,
    stop_after: Option<usize>,
) -> anyhow::Result<TrainReport> {
    config.check()?;
    match config.method {
        Method::Transformer => train_net::<PatchTransformer>(set, config, out, resume, bar, stop_after),
        Method::Density => train_net::<DensityNet>(set, config, out, resume, bar, stop_after),
        Method::Detector => train_net::<Detector>(set, config, out, resume, bar, stop_after),
        Method::Tactile => train_net::<TactileNet>(set, config, out, resume, bar, stop_after),
        Method::TactileImages => train_net::<FusedNet>(set, config, out, resume, bar, stop_after),
        Method::Contrastive => anyhow::bail!("the contrastive model trains with handcount::train"),
    }
}

fn train_net<M: BaselineNet>(
    set: Option<&Dataset>,
    config: &BaselineConfig,
    out: &Path,
    resume: bool,
    bar: &ProgressBar,
    stop_after: Option<usize>,
) -> anyhow::Result<TrainReport> {
    let start = Instant::now();
    std::fs::create_dir_all(out)?;
    let device = Backend::Flex.device();
    device.seed(config.seed);
    let split = (config.seed, config.test_share);
    let mut captures =
        Captures::new(set, config.simulate.as_ref(), Views::Tiled, config.max_count, config.view_size, split, bar)?;
    let identity = captures.identity();
    let steps_per_epoch = captures.samples_per_epoch().div_ceil(config.batch);
    let total_steps = config.epochs * steps_per_epoch;
    let mut optim = AdamWConfig::new().with_weight_decay(config.weight_decay).init();
    let mut model = M::build(config, &device);
    let (mut history, done) = if resume {
        let (head, weights, optim_bytes) = crate::train::load_checkpoint_file::<CheckpointHeader>(out)?;
        anyhow::ensure!(head.config == *config, "{}: the checkpoint was made with other options", out.display());
        anyhow::ensure!(
            head.data == identity,
            "{}: the checkpoint was trained on other captures than --data holds now",
            out.display()
        );
        let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(weights))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        model = model.try_load_record(record).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        optim = optim
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(optim_bytes))
            .map_err(|e| anyhow::anyhow!("optimizer state: {e:?}"))?;
        (head.history, head.epochs_done)
    } else {
        (Vec::new(), 0)
    };
    let minutes_before = history.last().map_or(0.0, |e: &EpochLog| e.minutes);
    bar.set_length(total_steps as u64);
    bar.inc((done * steps_per_epoch) as u64);
    let aug = if config.augment { Augment::DEFAULT } else { Augment::NONE };
    let mut budget = stop_after.unwrap_or(usize::MAX);
    for epoch in done..config.epochs {
        if budget == 0 {
            return Ok(TrainReport {
                history,
                test_indices: Vec::new(),
                test_captures: Vec::new(),
                model_path: out.join(run_files::CHECKPOINT),
                seconds: start.elapsed().as_secs_f64(),
                finished: false,
                init_comparison: None,
            });
        }
        budget -= 1;
        let t0 = Instant::now();
        if config.simulate.is_some() {
            bar.set_message(format!("epoch {}/{}: simulating", epoch + 1, config.epochs));
        }
        let (set, pool, labels) = captures.epoch(epoch)?;
        let set: &Dataset = &set;
        let mut rng = crate::sim::capture_rng(config.seed ^ 0xba5e_1111, epoch);
        device.seed(rand::Rng::random(&mut rng));
        let order = data::balanced_epoch(&pool, &labels, &mut rng);
        let chunks: Vec<Vec<usize>> = data::batches(&order, config.batch, 1).collect();
        let (mut loss_sum, mut right, mut seen) = (0.0, 0, 0);
        model = std::thread::scope(|scope| -> anyhow::Result<M> {
            let mut model = model;
            // Batches are assembled on a thread of their own, in order and
            // from the epoch's generator, while the model trains on the last.
            let (tx, rx) = std::sync::mpsc::sync_channel(2);
            let mut batch_rng = rng;
            let chunks = &chunks;
            scope.spawn(move || {
                for chunk in chunks {
                    if tx.send(InputsData::new(set, chunk, M::NEEDS, aug, &mut batch_rng)).is_err() {
                        break;
                    }
                }
            });
            for (k, (chunk, inputs)) in chunks.iter().zip(rx).enumerate() {
                let y: Vec<u32> = chunk.iter().map(|&i| labels[i]).collect();
                anyhow::ensure!(
                    inputs.complete(M::NEEDS),
                    "these captures lack what {:?} reads (object places come from the simulator only; tactile \
                     readings from it or from a tactile.csv in every capture)",
                    config.method
                );
                let (value, r, grads) = step(&model, &inputs.tensors(&device), &y, config.loss, config.replicas);
                anyhow::ensure!(
                    value.is_finite(),
                    "epoch {} step {}: the loss is {value}: training diverged (try a smaller --lr); the last good \
                     checkpoint, if any, is kept in {}",
                    epoch + 1,
                    k + 1,
                    out.display()
                );
                let lr = config.schedule.lr(config.lr, epoch * steps_per_epoch + k, total_steps, config.warmup_steps);
                model = optim.step(lr, model, grads);
                loss_sum += value;
                right += r;
                seen += y.len();
                bar.set_message(format!("epoch {}/{} loss {:.3}", epoch + 1, config.epochs, loss_sum / (k + 1) as f64));
                bar.inc(1);
            }
            Ok(model)
        })?;
        model.after_epoch(set, &order, config, &device);
        let held_out = &captures.held_out;
        history.push(EpochLog {
            stage: 2,
            epoch: epoch + 1,
            loss: loss_sum / chunks.len().max(1) as f64,
            train_accuracy: (seen > 0).then(|| right as f64 / seen as f64),
            test_accuracy: if held_out.captures.is_empty() {
                None
            } else {
                Some(held_out_accuracy(&model, held_out, &device)?)
            },
            probe_accuracy: None,
            density_loss: None,
            seconds: t0.elapsed().as_secs_f64(),
            minutes: minutes_before + start.elapsed().as_secs_f64() / 60.0,
            inherited: false,
        });
        let line = crate::train::epoch_line(history.last().expect("pushed above"));
        if bar.is_hidden() {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
        let weights = model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let optim_state = optim.into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let header = CheckpointHeader {
            config: config.clone(),
            epochs_done: epoch + 1,
            history: history.clone(),
            data: identity.clone(),
        };
        crate::train::write_checkpoint_file(out, &header, &weights, &optim_state)?;
    }
    model.finish(&captures.held_out);
    finish(&model, history, config, out, &captures.held_out, start)
}

/// `model.bpk`, `train.json` (with `method`, the options, the report, MACs
/// and parameters) and `curves.png` of a finished run.
fn finish<M: BaselineNet>(
    model: &M,
    history: Vec<EpochLog>,
    config: &BaselineConfig,
    out: &Path,
    held_out: &HeldOutSet,
    start: Instant,
) -> anyhow::Result<TrainReport> {
    let model_path = out.join(run_files::MODEL);
    let tmp = out.join("model.bpk.tmp");
    save(model, &tmp)?;
    std::fs::rename(&tmp, &model_path)?;
    let (test_indices, test_captures) = match &config.simulate {
        None => (
            held_out.captures.clone(),
            held_out.captures.iter().map(|&i| held_out.set.rows[i].capture.clone()).collect(),
        ),
        Some(_) => (Vec::new(), Vec::new()),
    };
    let report = TrainReport {
        history,
        test_indices,
        test_captures,
        model_path,
        seconds: start.elapsed().as_secs_f64(),
        finished: true,
        init_comparison: None,
    };
    let json = serde_json::json!({
        "method": config.method,
        "config": config,
        "net": model.settings(),
        "report": report,
        "macs_per_input": model.macs(),
        "parameters": model.num_params(),
    });
    crate::train::write_atomically(&out.join(run_files::REPORT), &[serde_json::to_string_pretty(&json)?.as_bytes()])?;
    crate::train::curves(&report.history).save(out.join(run_files::CURVES))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn the_shards_add_up_to_the_whole_batchs_loss() {
        let device = Backend::Flex.device();
        let model = PatchTransformerConfig::new(4).with_view_size(32).with_layers(1).init(&device);
        let x = Tensor::<4>::random([6, 3, 64, 64], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let labels = [0, 1, 2, 3, 1, 2];
        let inputs = |x: &Tensor<4>, targets| Inputs { images: Some(x.clone()), tactile: None, targets };
        let (one, r1, _) = step(&model, &inputs(&x, None), &labels, CountLoss::ErrorSensitive, 1);
        let (two, r2, _) = step(&model, &inputs(&x, None), &labels, CountLoss::ErrorSensitive, 2);
        assert!((one - two).abs() < 1e-5, "{one} against {two}");
        assert_eq!(r1, r2);
        let density = DensityNetConfig::new(3).with_view_size(32).init(&device);
        let targets = Tensor::<4>::random([6, 1, 8, 8], burn::tensor::Distribution::Uniform(0.0, 0.2), &device);
        let (one, _, _) = step(&density, &inputs(&x, Some(targets.clone())), &labels, CountLoss::CrossEntropy, 1);
        let (two, _, _) = step(&density, &inputs(&x, Some(targets)), &labels, CountLoss::CrossEntropy, 3);
        assert!((one - two).abs() < 1e-5 * one.abs().max(1.0), "{one} against {two}");
    }
}
