//! What the trainer needs of a baseline's network ([`BaselineNet`]), and
//! each network's answer: what it reads, its loss, its counts.

use super::BaselineConfig;
use super::density::{self, Combine, DensityNet, DensityNetConfig};
use super::detector::{self, Detector, DetectorConfig};
use super::inputs::{Inputs, Needs, Targets};
use super::loss::CountLoss;
use super::tactile::{FusedNet, FusedNetConfig, TactileNet, TactileNetConfig};
use super::transformer::{PatchTransformer, PatchTransformerConfig};
use crate::dataset::Dataset;
use crate::train::HeldOutSet;
use crate::train::data::{self, Views};
use burn::module::Module;
use burn::prelude::*;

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
    /// Predicted counts; `combine` is how the density map and the detector
    /// make one count of four views' (the others read the tiled input whole
    /// and ignore it).
    fn counts(&self, inputs: &Inputs, combine: Combine) -> Vec<u32>;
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
    fn counts(&self, inputs: &Inputs, _: Combine) -> Vec<u32> {
        argmax(&self.forward(inputs.images()))
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
}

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
        let predicted = self.counts_of(map.clone().detach(), Combine::default());
        let target = inputs.targets.clone().expect("density batches carry their targets (NEEDS)");
        (density::map_loss(map, target), predicted)
    }
    fn counts(&self, inputs: &Inputs, combine: Combine) -> Vec<u32> {
        self.counts_of(self.forward(inputs.images()), combine)
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
    /// The mean target mass per held object over the held-out captures:
    /// how many views an object shows in ([`Combine::MassOverViews`]).
    fn finish(&mut self, held: &HeldOutSet) {
        let shifts = vec![[(0, 0); 4]; held.captures.len()];
        let Some(targets) =
            data::density_targets_at(&held.set, &held.captures, &shifts, density::STRIDE, data::DensityMass::View)
        else {
            return;
        };
        let mass: f32 = targets.iter::<f32>().sum();
        let objects: u32 = held.captures.iter().map(|&i| held.labels[i]).sum();
        if objects > 0 && mass > 0.0 {
            self.config.views_per_object = mass / objects as f32;
        }
    }
}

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
        let predicted = self.counts_of(&self.detect(grid.clone().detach()), Combine::default());
        let target = inputs.targets.clone().expect("detector batches carry their boxes (NEEDS)");
        (detector::detection_loss(grid, target), predicted)
    }
    fn counts(&self, inputs: &Inputs, combine: Combine) -> Vec<u32> {
        self.counts_of(&self.detect(self.forward(inputs.images())), combine)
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
    fn counts(&self, inputs: &Inputs, _: Combine) -> Vec<u32> {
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
    fn counts(&self, inputs: &Inputs, _: Combine) -> Vec<u32> {
        argmax(&self.forward(inputs.images(), inputs.tactile()))
    }
    fn macs(&self) -> u64 {
        self.config.macs()
    }
    /// The image encoder's batch-norm statistics, re-estimated on the
    /// epoch's balanced draw: the running averages trail weights that are
    /// still moving (as the contrastive model's do, `train`).
    fn after_epoch(&self, set: &Dataset, order: &[usize], config: &BaselineConfig, device: &Device) {
        let run = &config.run;
        let how = (run.batch, run.augmentation(), run.seed);
        crate::train::recalibrate_embedder(&self.embedder, set, order, Views::Tiled, how, device);
    }
}
