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

use crate::dataset::Dataset;
use anyhow::Context;
use burn::module::Module;
use burn::nn::loss::CrossEntropyLossConfig;
use burn::optim::{AdamConfig, GradientsParams};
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
    /// Burn's ndarray backend (deprecated upstream).
    Ndarray,
}

impl Backend {
    /// The device, with gradients.
    pub fn device(self) -> Device {
        #[allow(deprecated)]
        let d = match self {
            Backend::Flex => Device::flex(),
            Backend::Ndarray => Device::ndarray(),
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
    /// Tiled input, or each view alone with the largest count taken.
    pub views: Views,
}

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
            fourier_weight: 0.5,
            seed: 0,
            test_share: 0.1,
            augment: true,
            backend: Backend::Flex,
            max_count: 5,
            view_size: 64,
            views: Views::Tiled,
        }
    }
}

fn one() -> usize {
    1
}

/// One epoch's figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    pub stage: u8,
    pub epoch: usize,
    pub loss: f64,
    /// Accuracy on the training batches (stage 2 only).
    pub train_accuracy: Option<f64>,
    /// Accuracy on the held-out split at the end of the epoch (stage 2 only).
    pub test_accuracy: Option<f64>,
    pub seconds: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct CheckpointHeader {
    config: TrainConfig,
    /// Stage and epoch the checkpoint follows (both 1-based for epochs done).
    stage: u8,
    epochs_done: usize,
    history: Vec<EpochLog>,
}

const CHECKPOINT: &str = "checkpoint.bin";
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
}

fn write_atomically(path: &Path, parts: &[&[u8]]) -> std::io::Result<()> {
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
    model.embedder.sync_running_stats();
    let weights = model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    write_checkpoint(dir, header, &weights, optim)
}

/// The checkpoint layout: magic, then header (JSON), weights (burnpack) and
/// optimizer state, each behind its length as a little-endian u64.
fn write_checkpoint(dir: &Path, header: &CheckpointHeader, weights: &[u8], optim: &[u8]) -> anyhow::Result<()> {
    let head = serde_json::to_vec(header)?;
    let len = |b: &[u8]| (b.len() as u64).to_le_bytes();
    write_atomically(&dir.join(CHECKPOINT), &[MAGIC, &len(&head), &head, &len(weights), weights, &len(optim), optim])?;
    Ok(())
}

fn load_checkpoint(dir: &Path) -> anyhow::Result<(CheckpointHeader, Vec<u8>, Vec<u8>)> {
    let path = dir.join(CHECKPOINT);
    let mut bytes = Vec::new();
    std::fs::File::open(&path)?.read_to_end(&mut bytes)?;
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
/// from the `train.json` beside it.
pub fn trained_run(model: &Path) -> anyhow::Result<(TrainConfig, HeldOut)> {
    let path = model.with_file_name("train.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: needed beside the model for its options", path.display()))?;
    let json: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    let config = serde_json::from_value(json["config"].clone())
        .with_context(|| format!("{}: no training options", path.display()))?;
    let report = &json["report"];
    let held_out = match serde_json::from_value(report["test_captures"].clone()) {
        Ok(names) => HeldOut::Names(names),
        Err(_) => HeldOut::Indices(serde_json::from_value(report["test_indices"].clone()).unwrap_or_default()),
    };
    Ok((config, held_out))
}

/// Load a model saved by [`train`] (`model.bpk`) for inference.
pub fn load_model(path: &Path, classes: usize, device: &Device) -> anyhow::Result<CountModel> {
    let record = burn::store::ModuleRecord::load(path).map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
    CountModel::new(classes, device).try_load_record(record).map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))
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
        let logits = model.forward(x, config.fourier_weight);
        per_sample.extend(logits.argmax(1).into_data().iter::<i64>().map(|p| p as u32));
    }
    per_sample.chunks(config.views.per_capture()).map(|c| c.iter().copied().max().unwrap_or(0)).collect()
}

/// Batches used to re-estimate batch-norm statistics.
const RECALIBRATION_BATCHES: usize = 30;

/// Re-estimate the encoder's batch-norm running statistics for the current
/// weights: forward passes in training mode over `samples`, no weight update.
/// During training the running averages trail weights that are still moving,
/// and inference with them scored far below the same model on batch statistics
/// (42 against 58 of 64 captures in one run); the frozen encoder of stage 2 and
/// the saved model both read them.
fn recalibrate_batch_norm(model: &CountModel, set: &Dataset, samples: &[usize], config: &TrainConfig, device: &Device) {
    let mut rng = crate::sim::capture_rng(config.seed ^ 0xba7c, 0);
    let aug = if config.augment { Augment::DEFAULT } else { Augment::NONE };
    let mut order = samples.to_vec();
    order.shuffle(&mut rng);
    for chunk in order.chunks(config.batch).take(RECALIBRATION_BATCHES) {
        let x = data::batch(set, config.views, chunk, aug, &mut rng, device);
        let _ = model.embedder.project(x);
    }
    model.embedder.sync_running_stats();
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

/// Train on `set`, writing checkpoints, `model.bpk` and `train.json` into `out`.
/// With `resume`, continue from `out/checkpoint.bin`.
pub fn train(
    set: &Dataset,
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    bar: &ProgressBar,
) -> anyhow::Result<TrainReport> {
    let start = Instant::now();
    std::fs::create_dir_all(out)?;
    anyhow::ensure!(
        set.size == config.view_size,
        "the dataset was loaded at {} px, the options say {}",
        set.size,
        config.view_size
    );
    let labels = labels_of(set, config.max_count)?;
    let classes = config.max_count + 1;
    let device = config.backend.device();
    device.seed(config.seed);
    let (train_idx, test_idx) = data::split(set.len(), config.test_share, config.seed);
    anyhow::ensure!(!train_idx.is_empty(), "no captures to train on");
    // Training samples: captures, or each capture's four views with its count.
    let per = config.views.per_capture();
    let train_samples = config.views.samples(&train_idx);
    let sample_labels: Vec<u32> = (0..set.len() * per).map(|s| labels[s / per]).collect();

    let mut model = CountModel::new(classes, &device);
    let mut history = Vec::new();
    let mut done = (1u8, 0usize);
    let mut optim_bytes = None;
    if resume {
        let (head, weights, optim) = load_checkpoint(out)?;
        anyhow::ensure!(head.config == *config, "{}: the checkpoint was made with other options", out.display());
        let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(weights))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        model = model.try_load_record(record).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        history = head.history;
        done = (head.stage, head.epochs_done);
        optim_bytes = Some(optim);
    }

    let aug = if config.augment { Augment::DEFAULT } else { Augment::NONE };
    let stages: Vec<(u8, usize)> = match config.objective {
        Objective::Supcon => vec![(1, config.contrastive_epochs), (2, config.classifier_epochs)],
        Objective::CrossEntropy => vec![(2, config.contrastive_epochs + config.classifier_epochs)],
    };
    // Stage 1 draws `batch / views` samples per step and repeats each `views` times.
    let views = if config.objective == Objective::Supcon { config.contrastive_views.clamp(1, config.batch) } else { 1 };
    let per_step = |stage: u8| if stage == 1 { (config.batch / views).max(1) } else { config.batch };
    let steps_per_epoch = |stage: u8| train_samples.len().div_ceil(per_step(stage));
    bar.set_length(stages.iter().map(|&(s, e)| (e * steps_per_epoch(s)) as u64).sum());

    for &(stage, epochs) in &stages {
        if stage < done.0 || (stage == done.0 && done.1 >= epochs && epochs > 0) {
            bar.inc((epochs * steps_per_epoch(stage)) as u64);
            continue;
        }
        let first = if stage == done.0 { done.1 } else { 0 };
        bar.inc((first * steps_per_epoch(stage)) as u64);
        let mut optim = AdamConfig::new().init();
        if let (Some(bytes), true) = (optim_bytes.take(), stage == done.0 && first > 0) {
            optim = optim
                .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
                .map_err(|e| anyhow::anyhow!("optimizer state: {e:?}"))?;
        }
        let ce = CrossEntropyLossConfig::new().init(&device);
        // Stage 2 of SupCon reads a frozen encoder and head: take their
        // inference copy once, not per batch.
        let frozen = if stage == 2 && config.objective == Objective::Supcon {
            recalibrate_batch_norm(&model, set, &train_samples, config, &device);
            Some(model.embedder.valid())
        } else {
            None
        };
        for epoch in first..epochs {
            let t0 = Instant::now();
            let mut rng = crate::sim::capture_rng(config.seed ^ (stage as u64) << 32, epoch);
            // Dropout draws from the device's generator: reseed it per epoch too.
            device.seed(rng.random());
            let order = data::balanced_epoch(&train_samples, &sample_labels, &mut rng);
            let (mut loss_sum, mut steps, mut correct, mut seen) = (0.0f64, 0usize, 0usize, 0usize);
            for chunk in data::batches(&order, config.batch, if stage == 1 { views } else { 1 }) {
                let chunk = &chunk[..];
                let x = data::batch(set, config.views, chunk, aug, &mut rng, &device);
                let y: Vec<u32> = chunk.iter().map(|&i| sample_labels[i]).collect();
                let loss = if stage == 1 {
                    let z = loss::fourier_features(model.embedder.project(x), config.fourier_weight);
                    loss::supcon_loss(z, &y, config.temperature)
                } else {
                    let logits = if let Some(embedder) = &frozen {
                        let z = embedder.project(x.inner()).detach();
                        let z = loss::fourier_features(z, config.fourier_weight).autodiff();
                        model.classifier.forward(z)
                    } else {
                        model.forward(x, config.fourier_weight)
                    };
                    let pred = logits.clone().argmax(1).into_data().iter::<i64>().collect::<Vec<_>>();
                    correct += pred.iter().zip(&y).filter(|(p, t)| **p as u32 == **t).count();
                    seen += y.len();
                    let targets = Tensor::<1, Int>::from_data(
                        TensorData::new(y.iter().map(|&v| v as i64).collect::<Vec<_>>(), [y.len()]),
                        &device,
                    );
                    ce.forward(logits, targets)
                };
                let value = loss.clone().into_scalar::<f32>() as f64;
                let grads = GradientsParams::from_grads(loss.backward(), &model);
                model = optim.step(config.lr, model, grads);
                loss_sum += value;
                steps += 1;
                bar.set_message(format!(
                    "stage {stage} epoch {}/{epochs} loss {:.3}",
                    epoch + 1,
                    loss_sum / steps as f64
                ));
                bar.inc(1);
            }
            if stage == 2 && config.objective == Objective::CrossEntropy {
                recalibrate_batch_norm(&model, set, &train_samples, config, &device);
            }
            let test_accuracy = (stage == 2 && !test_idx.is_empty()).then(|| {
                let pred = predict(&model, set, &test_idx, config, &device);
                pred.iter().zip(&test_idx).filter(|(p, i)| **p == labels[**i]).count() as f64 / test_idx.len() as f64
            });
            history.push(EpochLog {
                stage,
                epoch: epoch + 1,
                loss: loss_sum / steps.max(1) as f64,
                train_accuracy: (seen > 0).then(|| correct as f64 / seen as f64),
                test_accuracy,
                seconds: t0.elapsed().as_secs_f64(),
            });
            let optim_state = optim.into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let header =
                CheckpointHeader { config: config.clone(), stage, epochs_done: epoch + 1, history: history.clone() };
            save_checkpoint(out, &header, &model, &optim_state)?;
        }
        done = (stage + 1, 0);
    }

    model.embedder.sync_running_stats();
    let model_path = out.join("model.bpk");
    let tmp = out.join("model.bpk.tmp");
    model.clone().save_file(&tmp).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    std::fs::rename(&tmp, &model_path)?;
    let test_captures = test_idx.iter().map(|&i| set.rows[i].capture.clone()).collect();
    let report = TrainReport {
        history,
        test_indices: test_idx,
        test_captures,
        model_path,
        seconds: start.elapsed().as_secs_f64(),
    };
    let side = config.views.input_side(set.size as usize);
    let json = serde_json::json!({ "config": config, "report": report, "macs_per_input": model::macs(side, classes) });
    write_atomically(&out.join("train.json"), &[serde_json::to_string_pretty(&json)?.as_bytes()])?;
    curves(&report.history).save(out.join("curves.png"))?;
    Ok(report)
}

/// Training curves: loss per stage, and accuracy on training batches and the
/// held-out split, against the epoch counted over both stages.
pub fn curves(history: &[EpochLog]) -> image::RgbImage {
    use crate::plot::{Series, panel, side_by_side};
    use image::Rgb;
    let x = |i: usize| (i + 1) as f64;
    let of = |stage: u8, f: fn(&EpochLog) -> f64| {
        history.iter().enumerate().filter(|(_, e)| e.stage == stage).map(|(i, e)| (x(i), f(e))).collect::<Vec<_>>()
    };
    let loss = panel(
        "loss",
        "epoch",
        &[
            Series { label: "SupCon (stage 1)", colour: Rgb([30, 90, 200]), points: of(1, |e| e.loss) },
            Series { label: "cross-entropy (stage 2)", colour: Rgb([200, 40, 40]), points: of(2, |e| e.loss) },
        ],
        420,
        280,
    );
    let acc = panel(
        "accuracy",
        "epoch",
        &[
            Series {
                label: "train batches",
                colour: Rgb([40, 150, 60]),
                points: of(2, |e| e.train_accuracy.unwrap_or(f64::NAN)),
            },
            Series {
                label: "held-out split",
                colour: Rgb([0, 0, 0]),
                points: of(2, |e| e.test_accuracy.unwrap_or(f64::NAN)),
            },
        ],
        420,
        280,
    );
    side_by_side(&[loss, acc])
}
