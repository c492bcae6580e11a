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

mod captures;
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
mod trainer;

pub use captures::*;
pub use config::*;
pub use prior::*;
pub use probe::*;
pub use run::*;
use trainer::{StageKind, Trainer};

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
    std::fs::create_dir_all(out)?;
    let trainer = Trainer { config, device: config.backend.device(), out, bar };
    trainer.run(set, resume, epochs)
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
