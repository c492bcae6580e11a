//! Model selection for runs on a few hundred recorded captures (`handcount
//! fine-tune`): each stage keeps its best epoch on the run's held-out split
//! and stops once it has not improved for a while, the classifier stage can
//! start from the class centroids of the features it reads, and a run that
//! ends worse than the model it started from keeps that model.
//!
//! Why: with 300 captures an epoch is a dozen steps, the held-out split a few
//! dozen captures, and a stage's last epoch is often not its best (the
//! README's earlier recipe ended a sphere run at 3 % held out, from 20 %).

use super::model::CountModel;
use super::{RunOptions, TrainConfig, embed};
use crate::dataset::Dataset;
use burn::module::Module;
use burn::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What a run selects on its held-out split; all off by default (every
/// epoch runs, the last is kept, as a long simulated run wants).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    /// Keep each stage's best epoch (stage 1 by the centroid probe, the
    /// later stages by held-out accuracy), and end a stage after this many
    /// epochs without a better one. 0: off.
    pub patience: usize,
    /// Start the classifier stage from the features' class centroids: the
    /// output layer set to the linear discriminant of the hidden layer's
    /// class means (shared isotropic variance), so the stage starts where a
    /// nearest-centroid reading of the new features is, not where the
    /// inherited classifier, fitted to another look, was.
    pub centroid_classifier: bool,
    /// With `--init`: when the trained model counts fewer held-out captures
    /// right than the starting model, write the starting model as the
    /// run's model (and say so).
    pub keep_better: bool,
}

impl Selection {
    pub fn is_off(&self) -> bool {
        *self == Selection::default()
    }
}

/// The best epoch a stage has had so far.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Best {
    pub stage: u8,
    /// 1-based, as the epoch log counts.
    pub epoch: usize,
    pub score: f64,
}

/// Where the best epoch's weights are kept beside the checkpoint.
pub const BEST_WEIGHTS: &str = "best.bin";

/// The selection state of a stage in progress.
pub(super) struct Tracker {
    pub(super) best: Option<Best>,
}

impl Tracker {
    /// After epoch `epoch` (1-based) of `stage` scored `score`: keep its
    /// `weights` (the checkpoint's form) in `out` if it is the stage's best
    /// so far. Returns whether the stage should stop (`patience` epochs
    /// since its best).
    pub(super) fn after_epoch(
        &mut self,
        stage: u8,
        epoch: usize,
        score: f64,
        weights: &[u8],
        patience: usize,
        out: &Path,
    ) -> anyhow::Result<bool> {
        let better = match self.best {
            Some(b) if b.stage == stage => score > b.score,
            _ => true,
        };
        if better {
            super::write_atomically(&out.join(BEST_WEIGHTS), &[weights])?;
            self.best = Some(Best { stage, epoch, score });
        }
        let since = self.best.map_or(0, |b| epoch - b.epoch);
        Ok(since >= patience)
    }

    /// At the end of `stage` after `last` epochs: the stage's best weights
    /// when an earlier epoch was better than the last.
    pub(super) fn restore(
        &self,
        stage: u8,
        last: usize,
        model: CountModel,
        out: &Path,
    ) -> anyhow::Result<(CountModel, Option<Best>)> {
        match self.best {
            Some(b) if b.stage == stage && b.epoch != last => {
                let bytes = std::fs::read(out.join(BEST_WEIGHTS))
                    .map_err(|e| anyhow::anyhow!("{}: {e}", out.join(BEST_WEIGHTS).display()))?;
                Ok((super::with_weights(model, bytes)?, Some(b)))
            }
            _ => Ok((model, None)),
        }
    }
}

/// `model` with its output layer set from the class means of the hidden
/// layer's activations over `samples` of `set` ([`Selection::centroid_classifier`]):
/// for class `c` with mean `m_c` and a variance `s2` shared by every class
/// and dimension, weights `m_c / s2` and bias `-|m_c|^2 / (2 s2)`, the
/// linear discriminant with equal priors (the classifier trains on
/// balanced counts). A class with no sample gets zero weights and a bias
/// below every other, so it is not predicted until training says so.
impl super::Trainer<'_> {
    pub(super) fn centroid_classifier(
        &self,
        mut model: CountModel,
        set: &Dataset,
        samples: &[usize],
        labels: &[u32],
    ) -> CountModel {
        let (config, device) = (self.config, &self.device);
        let rows = embed(&model, set, samples, config, device);
        let classes = config.net.classes;
        let inner = device.clone().inner();
        let fc1 = model.classifier.valid().fc1;
        let p = super::model::PROJECTION;
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let z = Tensor::<2>::from_data(TensorData::new(flat, [rows.len(), p]), &inner);
        let h: Vec<f32> = burn::tensor::activation::relu(fc1.forward(z)).into_data().iter::<f32>().collect();
        let hidden = h.len() / rows.len().max(1);
        let mut means = vec![vec![0.0f64; hidden]; classes];
        let mut n = vec![0usize; classes];
        for (row, &i) in h.chunks(hidden).zip(samples) {
            let c = labels[i] as usize;
            n[c] += 1;
            means[c].iter_mut().zip(row).for_each(|(m, &v)| *m += v as f64);
        }
        for (m, &k) in means.iter_mut().zip(&n) {
            m.iter_mut().for_each(|v| *v /= k.max(1) as f64);
        }
        let spread: f64 = h
            .chunks(hidden)
            .zip(samples)
            .map(|(row, &i)| {
                row.iter().zip(&means[labels[i] as usize]).map(|(&v, m)| (v as f64 - m).powi(2)).sum::<f64>()
            })
            .sum::<f64>();
        let s2 = (spread / (rows.len() * hidden).max(1) as f64).max(1e-6);
        let mut weight = vec![0.0f32; hidden * classes];
        let mut bias = vec![0.0f32; classes];
        for c in (0..classes).filter(|&c| n[c] > 0) {
            for (j, &m) in means[c].iter().enumerate() {
                weight[j * classes + c] = (m / s2) as f32;
            }
            bias[c] = (-means[c].iter().map(|m| m * m).sum::<f64>() / (2.0 * s2)) as f32;
        }
        // The discriminant's scale is that of a Gaussian with the pooled
        // variance, far too sure where the classes overlap (the stage would
        // start from a loss of ~10): scale it to the least cross-entropy on the
        // samples it was fitted to, so the stage starts calibrated.
        let scale = best_scale(&h, hidden, samples, labels, &weight, &bias, classes);
        weight.iter_mut().for_each(|w| *w *= scale);
        bias.iter_mut().for_each(|b| *b *= scale);
        let floor = bias.iter().zip(&n).filter(|(_, k)| **k > 0).map(|(b, _)| *b).fold(f32::MAX, f32::min);
        for c in (0..classes).filter(|&c| n[c] == 0) {
            bias[c] = floor - 10.0;
        }
        let fc2 = &mut model.classifier.fc2;
        fc2.weight = fc2.weight.clone().map(|w| {
            let d = w.device();
            Tensor::from_data(TensorData::new(weight, [hidden, classes]), &d)
        });
        fc2.bias = fc2.bias.take().map(|b| {
            b.map(|b| {
                let d = b.device();
                Tensor::from_data(TensorData::new(bias, [classes]), &d)
            })
        });
        model
    }
}

/// Of the scales 2^0, 2^-1, ..., 2^-12 of the logits `h W + b`, the one with
/// the least mean cross-entropy over `samples` (rows of `h`).
fn best_scale(
    h: &[f32],
    hidden: usize,
    samples: &[usize],
    labels: &[u32],
    weight: &[f32],
    bias: &[f32],
    classes: usize,
) -> f32 {
    let logits: Vec<Vec<f64>> = h
        .chunks(hidden)
        .map(|row| {
            (0..classes)
                .map(|c| {
                    bias[c] as f64
                        + row.iter().enumerate().map(|(j, &v)| v as f64 * weight[j * classes + c] as f64).sum::<f64>()
                })
                .collect()
        })
        .collect();
    let loss = |scale: f64| {
        logits
            .iter()
            .zip(samples)
            .map(|(l, &i)| {
                let top = l.iter().fold(f64::MIN, |a, &b| a.max(b)) * scale;
                let sum: f64 = l.iter().map(|&v| (v * scale - top).exp()).sum();
                top + sum.ln() - l[labels[i] as usize] * scale
            })
            .sum::<f64>()
    };
    (0..=12).map(|k| 0.5f64.powi(k)).min_by(|a, b| loss(*a).total_cmp(&loss(*b))).unwrap_or(1.0) as f32
}

/// The fine-tune recipe (`handcount fine-tune`): a shipped model adapted to a
/// few hundred captures of a user's cell. Its defaults are the recipe; the
/// runs that chose them are in docs/lab/fine-tune.md.
#[derive(Clone, Debug, PartialEq)]
pub struct FineTune {
    /// Optimiser steps of stage 1 (the encoder, contrastive loss).
    pub contrastive_steps: usize,
    /// Optimiser steps of stage 2 (the classifier on the frozen encoder).
    pub classifier_steps: usize,
    /// Stage 1's learning rate (the shipped models trained at 1e-3; a new
    /// look needs the encoder to move: 3e-4 moved it too little).
    pub lr: f64,
    pub classifier_lr: f64,
    /// Optimiser steps of stage 3 (everything, cross-entropy; 0: none).
    pub end_to_end_steps: usize,
    pub end_to_end_lr: f64,
    /// Warm-up steps at the start of each stage, then cosine decay.
    pub warmup_steps: usize,
    /// A stage ends after this many epochs without a better held-out score.
    pub patience: usize,
    /// Share of the captures held out for model selection.
    pub held_out_share: f64,
    pub seed: u64,
    /// Folds of the exported blob's familiarity threshold
    /// ([`crate::quantize::int8::Calibration::familiarity_folds`]): a
    /// recorded set of a few hundred captures reads its own distances
    /// small, so the threshold is taken out of fold. 5: on the decide seeds
    /// 71 / 72 the fine-tuned blobs flag 0.0 / 2.0 / 0.7 % of new captures of
    /// the same cell, against 3.0 / 13.0 / 2.0 % in-sample
    /// (docs/lab/familiarity.md).
    pub familiarity_folds: usize,
    /// Stage 1's and stage 2's least epochs (passes over the training
    /// captures): the steps above are a floor for a few hundred captures; a
    /// larger set gets at least this many passes, so its steps grow with it.
    /// On the decide seeds (3,000 captures of seed 76, scored on 72, the
    /// sphere) 300 / 600 steps gave 89.67 %, 20 / 40 epochs (3,000 / 3,000
    /// steps) 95.67 % (docs/lab/transfer.md). At 300 captures the steps
    /// already give more: the recipe there is unchanged.
    pub min_epochs: [usize; 2],
}

impl Default for FineTune {
    fn default() -> Self {
        FineTune {
            contrastive_steps: 300,
            classifier_steps: 600,
            lr: 3e-3,
            classifier_lr: 3e-3,
            end_to_end_steps: 0,
            end_to_end_lr: 1e-4,
            warmup_steps: 20,
            patience: 10,
            held_out_share: 0.2,
            seed: 0,
            familiarity_folds: 5,
            min_epochs: [20, 40],
        }
    }
}

impl FineTune {
    /// The training run of this recipe from the model `init` on a folder of
    /// `captures` captures: [`Self::start`], then [`Self::budget`].
    pub fn config(&self, init: &Path, captures: usize) -> anyhow::Result<TrainConfig> {
        self.budget(self.start(init)?, captures)
    }

    /// The run from `init` before its epochs are known: the network's shape
    /// is `init`'s (its view side says how to load the captures), selection
    /// is on.
    pub fn start(&self, init: &Path) -> anyhow::Result<TrainConfig> {
        use anyhow::Context;
        let net = super::model::saved_config(init)
            .with_context(|| format!("--init {}", init.display()))?
            .with_context(|| format!("--init {}: it does not say its network's shape (no settings)", init.display()))?;
        anyhow::ensure!(
            (0.05..0.5).contains(&self.held_out_share),
            "the held-out share {} is out of range 0.05..0.5 (selection needs a held-out split, training the rest)",
            self.held_out_share
        );
        Ok(TrainConfig {
            net,
            run: RunOptions {
                lr: self.lr,
                warmup_steps: self.warmup_steps,
                seed: self.seed,
                test_share: self.held_out_share,
                ..RunOptions::default()
            },
            classifier_lr: Some(self.classifier_lr),
            finetune_lr: self.end_to_end_lr,
            init: Some(init.to_owned()),
            selection: Selection { patience: self.patience, centroid_classifier: true, keep_better: true },
            ..TrainConfig::default()
        })
    }

    /// `config` ([`Self::start`]) with each stage's epochs those that give
    /// its step budget over a folder of `captures` captures, checked.
    pub fn budget(&self, mut config: TrainConfig, captures: usize) -> anyhow::Result<TrainConfig> {
        let samples = config.train_samples(captures);
        let at_least = |steps: usize, min: usize| if steps > 0 { min } else { 0 };
        config.contrastive_epochs = config
            .epochs_for_steps(self.contrastive_steps, samples, true)
            .max(at_least(self.contrastive_steps, self.min_epochs[0]));
        config.classifier_epochs = config
            .epochs_for_steps(self.classifier_steps, samples, false)
            .max(at_least(self.classifier_steps, self.min_epochs[1]));
        config.finetune_epochs = config.epochs_for_steps(self.end_to_end_steps, samples, false);
        config.check()?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fine-tune's budget: steps for a few hundred captures, passes for more.
    #[test]
    fn a_fine_tune_budgets_steps_for_a_few_hundred_captures_and_passes_for_more() {
        let recipe = FineTune::default();
        let start = TrainConfig {
            run: RunOptions { test_share: recipe.held_out_share, ..RunOptions::default() },
            ..TrainConfig::default()
        };
        let budget = |captures: usize| {
            let c = recipe.budget(start.clone(), captures).unwrap();
            let samples = c.train_samples(captures);
            (
                [c.contrastive_epochs, c.classifier_epochs],
                [
                    c.steps_of_epochs(c.contrastive_epochs, samples, true),
                    c.steps_of_epochs(c.classifier_epochs, samples, false),
                ],
            )
        };
        // 300 captures: the steps decide (240 train, 15 and 8 steps an epoch).
        assert_eq!(budget(300), ([20, 75], [300, 600]));
        // 3,000: the passes do, ten times the steps.
        assert_eq!(budget(3000), ([20, 40], [3000, 3000]));
        // A stage of no steps stays empty.
        let none = FineTune { classifier_steps: 0, ..FineTune::default() };
        assert_eq!(none.budget(start.clone(), 3000).unwrap().classifier_epochs, 0);
    }
}
