//! The baselines' one training loop: epochs of balanced batches from the
//! run's `Captures`, each step sharded over replicas, a checkpoint after
//! every epoch, `--resume`, and the run files at the end.

use super::density::DensityNet;
use super::detector::Detector;
use super::inputs::{Inputs, InputsData};
use super::loss::CountLoss;
use super::nets::BaselineNet;
use super::saved::{predict, save};
use super::tactile::{FusedNet, TactileNet};
use super::transformer::PatchTransformer;
use super::{BaselineConfig, Method};
use crate::dataset::Dataset;
use crate::train::data::{self, Views};
use crate::train::{Backend, Captures, EpochLog, HeldOutSet, TrainReport};
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams};
use burn::prelude::*;
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

fn held_out_accuracy<M: BaselineNet>(model: &M, held: &HeldOutSet, device: &Device) -> anyhow::Result<f64> {
    let pred = predict(model, &held.set, &held.captures, Default::default(), device)?;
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
    let run = &config.run;
    device.seed(run.seed);
    let mut captures = Captures::new(set, run, Views::Tiled, (config.max_count, config.view_size), bar)?;
    let identity = captures.identity();
    let steps_per_epoch = captures.samples_per_epoch().div_ceil(run.batch);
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
    let aug = run.augmentation();
    let mut budget = stop_after.unwrap_or(usize::MAX);
    for epoch in done..config.epochs {
        if budget == 0 {
            return Ok(TrainReport::unfinished(history, out, start));
        }
        budget -= 1;
        let t0 = Instant::now();
        if run.simulate.is_some() {
            bar.set_message(format!("epoch {}/{}: simulating", epoch + 1, config.epochs));
        }
        let (set, pool, labels) = captures.epoch(epoch)?;
        let set: &Dataset = &set;
        let mut rng = crate::sim::capture_rng(run.seed ^ 0xba5e_1111, epoch);
        device.seed(rand::Rng::random(&mut rng));
        let order = data::balanced_epoch(&pool, &labels, &mut rng);
        let chunks: Vec<Vec<usize>> = data::batches(&order, run.batch, 1).collect();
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
                let (value, r, grads) = step(&model, &inputs.tensors(&device), &y, config.loss, run.replicas);
                anyhow::ensure!(
                    value.is_finite(),
                    "epoch {} step {}: the loss is {value}: training diverged (try a smaller --lr); the last good \
                     checkpoint, if any, is kept in {}",
                    epoch + 1,
                    k + 1,
                    out.display()
                );
                let lr = run.lr_at(run.lr, epoch * steps_per_epoch + k, total_steps);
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
    let report = TrainReport::finished(history, held_out.listing(config.run.simulate.is_none()), out, start);
    let fields = crate::train::run_fields([
        ("method", serde_json::to_value(config.method)?),
        ("config", serde_json::to_value(config)?),
        ("net", serde_json::to_value(model.settings())?),
        ("macs_per_input", model.macs().into()),
        ("parameters", model.num_params().into()),
    ]);
    crate::train::write_finished_run(out, &report, |tmp| save(model, tmp), fields)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::density::DensityNetConfig;
    use crate::baselines::transformer::PatchTransformerConfig;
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
