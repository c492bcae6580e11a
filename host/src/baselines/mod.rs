//! The paper's other counting methods, trained and scored beside the
//! contrastive model for the comparison (docs/COMPARISON.md): the
//! transformer on 12 x 12 patches ([`transformer`]) with the paper's
//! error-sensitive loss or plain cross-entropy ([`loss`]), the CSRNet-style
//! density map ([`density`]), the YOLO-style grid detector ([`detector`]),
//! and the tactile readings alone or beside the images ([`tactile`]).
//!
//! ```text
//! Captures (folder or simulator) -> inputs (what a network Needs: views,
//!   readings, targets) -> nets (each network as a BaselineNet: loss, counts)
//!   -> trainer (sharded steps, checkpoints, --resume) -> saved (model.bpk
//!   with its settings; read back and scored by `handcount eval`)
//! ```
//!
//! A baseline trains end to end in one stage on the same captures as the
//! contrastive model (`train::Captures`: a folder split 9:1, or
//! fresh simulated captures every epoch and a fixed held-out set), with the
//! same balanced draw, augmentation, learning-rate schedule, replicas on both
//! cores, per-epoch checkpoints and `--resume`, and writes the same run
//! files (`model.bpk`, `train.json`, `curves.png`). Its `model.bpk` names its
//! method and shape in the burnpack's metadata, so `handcount eval` scores it
//! like any float model. Float only: the quantizer and the core run the
//! contrastive network alone.

pub mod density;
pub mod detector;
pub mod inputs;
pub mod loss;
pub mod nets;
pub mod saved;
pub mod tactile;
pub mod trainer;
pub mod transformer;

pub use inputs::{Inputs, Needs, Targets};
pub use nets::BaselineNet;
pub use saved::SavedBaseline;
pub use trainer::{step, train};

use crate::train::RunOptions;
use density::DensityNetConfig;
use detector::DetectorConfig;
use loss::CountLoss;
use serde::{Deserialize, Serialize};
use tactile::{FusedNetConfig, TactileNetConfig};
use transformer::PatchTransformerConfig;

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
    /// AdamW's decoupled weight decay.
    pub weight_decay: f32,
    pub max_count: usize,
    pub view_size: u32,
    /// Batches, learning rate and schedule, seed, split and captures: the
    /// options every trainer has (stored flat in `train.json`).
    #[serde(flatten)]
    pub run: RunOptions,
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
        let net = crate::train::model::NetConfig::new(self.max_count + 1)
            .with_view_size(self.view_size as usize)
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
            !matches!(self.method, Method::Density | Method::Detector) || self.run.simulate.is_some(),
            "--method {} needs --simulate: only simulated captures say where each object is",
            if self.method == Method::Density { "density" } else { "detector" }
        );
        self.run.check(self.max_count, self.view_size)?;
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
