//! From a trained float model to the int8 blob the core runs: batch norm
//! folded ([`float`]) into the same flat layer list the blob holds, its
//! wiring read once ([`graph`]), calibration and quantization ([`int8`]), the blob
//! writer ([`blob`]) and the slow reference forward pass the core is checked
//! against ([`reference`]); [`budget`] emulates the int8 rounding part by
//! part to show what each part costs.

pub mod blob;
pub mod float;
pub mod graph;
pub mod int8;
pub mod net;
pub mod onnx;
pub mod reference;

use crate::dataset::Dataset;

/// Why quantizing a network or writing its blob failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum QuantizeError {
    #[error("no calibration captures (none given, or the run held them all out)")]
    NoCalibration,
    #[error("multiplier {0} is not a finite non-negative number")]
    BadMultiplier(f64),
    #[error("multiplier {0} is too large (over 2^30)")]
    MultiplierTooLarge(f64),
    /// Two descriptions of one network disagree (a bug, reported).
    #[error("{0}")]
    Mismatch(String),
    #[error("{0} layers: a blob holds 1 to {max}", max = handcount_core::blob::MAX_LAYERS)]
    LayerCount(usize),
    #[error("{field} {value} does not fit the blob's field")]
    DoesNotFit { field: String, value: i64 },
    #[error("sealing the blob: {0}")]
    Seal(handcount_core::blob::BlobError),
}

/// A trained float model as [`export`] reads it: the options it was trained
/// with, its network with batch norm folded, and the captures its run held
/// out by name (to leave out of calibration; none for older runs that kept
/// only indices).
pub struct Trained {
    pub config: crate::train::TrainConfig,
    pub net: float::FloatNet,
    pub held_out: Vec<String>,
}

impl Trained {
    /// From `model.bpk` and the `train.json` beside it.
    pub fn load(model: &std::path::Path) -> anyhow::Result<Trained> {
        Self::load_with_prior(model, None, None)
    }

    /// The same, its classifier corrected for the count prior `prior` of
    /// captures of `data_shape` ([`crate::train::load_with_prior`]).
    pub fn load_with_prior(
        model: &std::path::Path,
        prior: Option<&crate::sim::CountSpec>,
        data_shape: Option<crate::sim::ObjectShape>,
    ) -> anyhow::Result<Trained> {
        use crate::train::{Backend, HeldOut, load_with_prior, trained_run};
        let (config, held_out) = trained_run(model)?;
        let device = Backend::Flex.device();
        let trained = load_with_prior(model, &config, prior, data_shape, &device)?;
        anyhow::ensure!(
            trained.config.grid() == 1,
            "{} was trained with --pooling per-view: the int8 blob and the core have the global pool and \
             the spatial head, not one pool per view; evaluate it in float (`handcount eval --model {}`)",
            model.display(),
            model.display()
        );
        anyhow::ensure!(
            trained.config.attention() == 0,
            "{} was trained with --pooling attention: the core has no attention layers; evaluate it in float \
             (`handcount eval --model {}`)",
            model.display(),
            model.display()
        );
        let net = float::FloatNet::fold(&trained);
        anyhow::ensure!(
            net.is_finite(),
            "{} holds weights that are not finite numbers (its training diverged): retrain it, e.g. with a smaller --lr",
            model.display()
        );
        let held_out = match held_out {
            HeldOut::Names(n) => n,
            HeldOut::Indices(_) => vec![],
        };
        Ok(Trained { config, net, held_out })
    }
}

/// Calibrate on up to `options.captures` captures of `set` spread evenly over
/// it (leaving out `exclude`, e.g. a run's held-out split), quantize and write
/// the blob bytes, with the familiarity statistics measured on `familiar`
/// (every capture), or on `set` without `exclude` when `None`. Also returns
/// how many captures calibrated it and the bias correction's remaining
/// offsets ([`net::QuantNet::quantize`]).
pub fn export(
    net: &float::FloatNet,
    set: &Dataset,
    options: &int8::Calibration,
    exclude: &[String],
    familiar: Option<&Dataset>,
) -> Result<Exported, QuantizeError> {
    let picked = calibration_captures(set, options.captures, exclude)?;
    let (mut net, bias_offsets) = net::QuantNet::quantize(net, &picked, set.size as usize, options)?;
    net.shape = crate::sim::ObjectShape::blob_code(set.shape());
    net.familiarity = match familiar {
        Some(other) => {
            let every: Vec<usize> = (0..other.len()).collect();
            familiarity_statistics(&net, other, &every, options.unfamiliar_share, options.familiarity_folds)
        }
        None => {
            let every: Vec<usize> = (0..set.len()).filter(|i| !exclude.contains(&set.rows[*i].capture)).collect();
            familiarity_statistics(&net, set, &every, options.unfamiliar_share, options.familiarity_folds)
        }
    };
    let bytes = blob::to_blob(&net)?;
    Ok(Exported { net, bytes, captures: picked.len(), bias_offsets })
}

/// The views of up to `captures` captures of `set` spread evenly over it,
/// leaving out `exclude`: what [`export`] calibrates on.
pub fn calibration_captures(
    set: &Dataset,
    captures: usize,
    exclude: &[String],
) -> Result<Vec<[Vec<u8>; 4]>, QuantizeError> {
    let excluded: std::collections::HashSet<&str> = exclude.iter().map(String::as_str).collect();
    let pool: Vec<usize> = (0..set.len()).filter(|&i| !excluded.contains(set.rows[i].capture.as_str())).collect();
    if pool.is_empty() {
        return Err(QuantizeError::NoCalibration);
    }
    let step = (pool.len() as f64 / captures.max(1) as f64).max(1.0);
    Ok((0..captures.min(pool.len()))
        .map(|k| set.pixels[pool[((k as f64 * step) as usize).min(pool.len() - 1)]].clone())
        .collect())
}

/// What [`export`] made.
#[derive(Clone, Debug)]
pub struct Exported {
    pub net: net::QuantNet,
    /// The blob.
    pub bytes: Vec<u8>,
    /// Captures calibrated on.
    pub captures: usize,
    /// Largest per-channel mean offset from the float network, in output
    /// steps, before each bias-correction sweep and after the last.
    pub bias_offsets: Vec<f64>,
}

/// A capture whose logits differ: its index, the core's and the reference's.
pub type Mismatch = (usize, Vec<i32>, Vec<i32>);

/// The reference's logits for each capture of `set` listed in `captures`.
pub fn reference_logits(net: &net::QuantNet, set: &Dataset, captures: &[usize]) -> Vec<Vec<i32>> {
    reference_outputs(net, set, captures).into_iter().map(|o| o.logits).collect()
}

/// The reference's whole output ([`reference::Out`]) for each capture of
/// `set` listed in `captures`.
pub fn reference_outputs(net: &net::QuantNet, set: &Dataset, captures: &[usize]) -> Vec<reference::Out> {
    use rayon::prelude::*;
    captures.par_iter().map(|&i| reference::forward_all(net, &set.pixels[i])).collect()
}

/// The familiarity statistics of `net` on the captures `captures` of `set`
/// (the export's calibration set; the contract's "Familiarity"), or `None`
/// when a capture has no count.
///
/// Measured on the pooled encoder features where the net has a pool (z'
/// otherwise: the spatial head has none): SupCon trains z' to map every
/// look of a count onto one cluster, so another cell's captures land inside
/// the clusters there, while the pooled features keep what the encoder saw
/// (docs/lab/familiarity.md). Each count's centroid is the mean, rounded; its
/// weights are a diagonal Mahalanobis distance's, each value's variance
/// within the count shrunk halfway to the mean variance over every count and
/// value (so no quiet value dominates): `w = 2^14 * mean / (var + mean) * 2`,
/// at most `2^15`. A count with no capture gets the statistics of all. The
/// threshold leaves `share` of the captures beyond it (the distance at that
/// quantile).
pub fn familiarity_statistics(
    net: &net::QuantNet,
    set: &Dataset,
    captures: &[usize],
    share: f64,
    folds: usize,
) -> Option<net::Statistics> {
    use handcount_core::blob::Measured;
    if captures.is_empty() || captures.iter().any(|&i| set.rows[i].count.is_none()) {
        return None;
    }
    let out = reference_outputs(net, set, captures);
    let pooled = out.iter().all(|o| !o.pooled.is_empty());
    let measured = if pooled { Measured::PooledFeatures } else { Measured::ClassifierInput };
    let vectors: Vec<&Vec<i8>> = out.iter().map(|o| if pooled { &o.pooled } else { &o.classifier_input }).collect();
    let dim = vectors[0].len();
    // Per count (all captures where a count has none): the mean and each value's variance.
    let moments = |rows: &[&Vec<i8>]| -> (Vec<f64>, Vec<f64>) {
        let n = rows.len().max(1) as f64;
        let mean: Vec<f64> = (0..dim).map(|k| rows.iter().map(|v| v[k] as f64).sum::<f64>() / n).collect();
        let var = (0..dim).map(|k| rows.iter().map(|v| (v[k] as f64 - mean[k]).powi(2)).sum::<f64>() / n).collect();
        (mean, var)
    };
    // The statistics of the captures `keep` picks (by position in `captures`).
    let fit = |keep: &dyn Fn(usize) -> bool| -> net::Statistics {
        let kept: Vec<&Vec<i8>> = vectors.iter().enumerate().filter(|(k, _)| keep(*k)).map(|(_, v)| *v).collect();
        let per_count: Vec<(Vec<f64>, Vec<f64>)> = (0..net.classes)
            .map(|c| {
                let rows: Vec<&Vec<i8>> = captures
                    .iter()
                    .zip(&vectors)
                    .enumerate()
                    .filter(|(k, (i, _))| keep(*k) && set.rows[**i].count == Some(c as u32))
                    .map(|(_, (_, v))| *v)
                    .collect();
                if rows.is_empty() { moments(&kept) } else { moments(&rows) }
            })
            .collect();
        let centroids =
            per_count.iter().map(|(m, _)| m.iter().map(|v| v.round().clamp(-128.0, 127.0) as i8).collect()).collect();
        let weights = match measured {
            Measured::ClassifierInput => vec![],
            Measured::PooledFeatures => {
                let all: Vec<f64> = per_count.iter().flat_map(|(_, v)| v.iter().copied()).collect();
                let mean_var = all.iter().sum::<f64>() / all.len().max(1) as f64;
                let unit = handcount_core::blob::Statistics::UNIT_WEIGHT as f64;
                let weight = |var: f64| {
                    if mean_var > 0.0 {
                        (unit * 2.0 * mean_var / (var + mean_var)).round().min(2.0 * unit)
                    } else {
                        unit
                    }
                };
                per_count.iter().map(|(_, v)| v.iter().map(|&var| weight(var) as u16).collect()).collect()
            }
        };
        net::Statistics { threshold: 0, measured, centroids, weights }
    };
    let mut stats = fit(&|_| true);
    // The threshold's distances: each capture's from the statistics of all
    // (folds 1), or of the folds it is not in (position k is in fold k % folds).
    let folds = folds.clamp(1, vectors.len());
    let mut d: Vec<i32> = if folds == 1 {
        vectors.iter().map(|v| reference::distance(v, &stats)).collect()
    } else {
        (0..folds)
            .flat_map(|f| {
                let other = fit(&|k| k % folds != f);
                vectors
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| k % folds == f)
                    .map(|(_, v)| reference::distance(v, &other))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    d.sort_unstable();
    let at = (((1.0 - share) * d.len() as f64).ceil() as usize).clamp(1, d.len()) - 1;
    stats.threshold = d[at];
    Some(stats)
}

/// The captures (from `captures`) whose `core` and `reference` logits (one row
/// per capture each) differ, with both; empty when the core is bit-exact.
pub fn mismatches(captures: &[usize], core: &[Vec<i32>], reference: &[Vec<i32>]) -> Vec<Mismatch> {
    captures
        .iter()
        .zip(core.iter().zip(reference))
        .filter(|(_, (c, r))| c != r)
        .map(|(&i, (c, r))| (i, c.clone(), r.clone()))
        .collect()
}
