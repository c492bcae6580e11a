//! Which familiarity score tells a capture unlike the training look from
//! one like it (the unfamiliar-capture issue): on an int8 blob through the
//! host reference, each capture's classifier input z' (a unit vector) and
//! logits give
//!
//! - `centroid`: the least squared distance from z' to a class centroid
//!   (the per-count means of z' on the calibration set, in real units);
//! - `cosine`: 1 - the largest cosine between z' and a centroid;
//! - `msp`: 1 - the largest softmax probability (uniform prior);
//! - `energy`: -logsumexp of the scaled logits;
//! - `maha`: the least per-class Mahalanobis distance with a diagonal
//!   covariance (each dimension's variance within the count, on the
//!   calibration set);
//! - `maha-s`: the same with each variance shrunk halfway to the mean
//!   variance over every count and dimension (between `centroid`, which
//!   treats every dimension alike, and `maha`);
//! - `c|m`, `c|m-s`: either of `centroid` and `maha` (or `maha-s`) past its
//!   own threshold: the larger of the two, each divided by its calibration
//!   quantile at `SHARE`, thresholded again at `SHARE`;
//! - `knn`: the squared distance to the 5th nearest calibration capture's z'
//!   (leave-one-out on the calibration set itself; `BANK=N`: among every
//!   (2,000 / N)-th calibration capture only).
//!
//! For each score: the AUROC of the familiar set against each unfamiliar
//! one, and at the threshold that flags `SHARE` (default 1 %) of the
//! calibration captures, the share flagged of each set and the share of
//! each set's wrong answers that are flagged, or flagged or looked at again
//! (the decision helper's defaults). For choosing the score on validation
//! seeds, not for reporting.
//!
//!     cargo run --release -p handcount --example familiarity -- BLOB CALIBRATION FAMILIAR UNFAMILIAR...
use handcount::dataset::{Dataset, LoadOptions, load};
use handcount::eval::inference;
use handcount::quantize::{blob::from_blob, reference};
use handcount_core::decide::{CostModel, Prior, decide};
use handcount_core::forward::Logits;
use rayon::prelude::*;
use std::path::Path;

/// z' (real units), or with `FEATURE=pool` the pooled encoder features the
/// projection head reads (which SupCon does not train to forget a look), or
/// with `FEATURE=stats` the look of the views (per view and channel, the
/// mean and spread of one convolution's output), and the logits of every
/// capture of `set`.
fn traces(net: &handcount::quantize::net::QuantNet, set: &Dataset) -> Vec<(Vec<f32>, Vec<i32>)> {
    use handcount::quantize::net::Kind;
    let pool = std::env::var("FEATURE").is_ok_and(|f| f == "pool");
    // `FEATURE=stats`: the look of the views, not what the network makes of
    // them: per view (tile quadrant) and channel, the mean and standard
    // deviation of trace entry `LAYER` (default 0, the first convolution).
    let stats_of: Option<usize> = std::env::var("FEATURE").is_ok_and(|f| f == "stats").then(|| env_or("LAYER", 0));
    let conv_channels: Vec<usize> =
        net.layers.iter().filter(|l| !matches!(l.kind, Kind::Shortcut)).map(|l| l.c_out).collect();
    // The trace holds one entry per conv, pool, flatten and dense layer, and z' after the projection.
    let pool_entry = net
        .layers
        .iter()
        .take_while(|l| l.kind != Kind::GlobalAveragePool)
        .map(|l| match l.kind {
            Kind::Shortcut => 0,
            Kind::Dense if l.projection => 2,
            _ => 1,
        })
        .sum::<usize>();
    (0..set.len())
        .into_par_iter()
        .map(|i| {
            let (logits, t) = reference::trace(net, &set.pixels[i]);
            if pool {
                return (t[pool_entry].clone(), logits);
            }
            if let Some(k) = stats_of {
                return (quadrant_stats(&t[k], conv_channels[k]), logits);
            }
            // The trace's second-to-last entry is z' when the classifier is fc1 + logits:
            // find it as the first 128-long vector after the projection (unit length).
            let z =
                t.iter().rev().find(|v| v.len() == 128 && (v.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 0.05);
            (z.expect("a unit z' in the trace").clone(), logits)
        })
        .collect()
}

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|s| s.parse().ok()).unwrap_or(default)
}

/// Per quadrant of a square channel-last map of `c` channels, each
/// channel's mean and standard deviation.
fn quadrant_stats(map: &[f32], c: usize) -> Vec<f32> {
    let side = ((map.len() / c) as f64).sqrt() as usize;
    let half = side / 2;
    let mut out = vec![];
    for (qy, qx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
        let (mut sum, mut sq) = (vec![0f64; c], vec![0f64; c]);
        for y in qy * half..(qy + 1) * half {
            for x in qx * half..(qx + 1) * half {
                for ch in 0..c {
                    let v = map[(y * side + x) * c + ch] as f64;
                    sum[ch] += v;
                    sq[ch] += v * v;
                }
            }
        }
        let n = (half * half) as f64;
        for ch in 0..c {
            let m = sum[ch] / n;
            out.push(m as f32);
            out.push((sq[ch] / n - m * m).max(0.0).sqrt() as f32);
        }
    }
    out
}

fn auroc(familiar: &[f64], unfamiliar: &[f64]) -> f64 {
    let mut wins = 0.0;
    for &u in unfamiliar {
        for &f in familiar {
            wins += if u > f {
                1.0
            } else if u == f {
                0.5
            } else {
                0.0
            };
        }
    }
    wins / (familiar.len() * unfamiliar.len()) as f64
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 4, "usage: familiarity BLOB CALIBRATION FAMILIAR UNFAMILIAR...");
    let share: f64 = std::env::var("SHARE").ok().and_then(|s| s.parse().ok()).unwrap_or(0.01);
    let bytes = std::fs::read(&args[0])?;
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    let net = from_blob(&bytes)?;
    let options = LoadOptions { size: model.view_side as u32, require_counts: true, skip_bad: false };
    let scale = {
        let set = load(Path::new(&args[2]), &options)?;
        let idx = [0usize];
        inference::core_run(&model, &set, &idx, handcount_core::forward::Kernels::best())?[0].scale
    };
    let calibration = load(Path::new(&args[1]), &options)?;
    let cal = traces(&net, &calibration);
    let classes = model.classes;
    let dim = cal[0].0.len();
    let mut centroids = vec![vec![0f64; dim]; classes];
    let mut n = vec![0usize; classes];
    for ((z, _), row) in cal.iter().zip(&calibration.rows) {
        let c = row.count.unwrap_or(0) as usize;
        n[c] += 1;
        for (m, &v) in centroids[c].iter_mut().zip(z) {
            *m += v as f64;
        }
    }
    for (m, &k) in centroids.iter_mut().zip(&n) {
        m.iter_mut().for_each(|v| *v /= k.max(1) as f64);
    }
    // Per count, each dimension's variance of z' (a floor keeps a dimension
    // that never moves from dividing by zero).
    let mut var = vec![vec![0f64; dim]; classes];
    for ((z, _), row) in cal.iter().zip(&calibration.rows) {
        let c = row.count.unwrap_or(0) as usize;
        for ((v, &a), &m) in var[c].iter_mut().zip(z).zip(&centroids[c]) {
            *v += (a as f64 - m).powi(2);
        }
    }
    for (v, &k) in var.iter_mut().zip(&n) {
        v.iter_mut().for_each(|x| *x = (*x / k.max(1) as f64).max(1e-6));
    }
    let live_var: Vec<f64> = var.iter().zip(&n).filter(|(_, k)| **k > 0).flat_map(|(v, _)| v.clone()).collect();
    let mean_var = live_var.iter().sum::<f64>() / live_var.len().max(1) as f64;
    // `maha-s`: halfway to the mean variance, or (`PSEUDO=m`) by the count's
    // size, `a = n / (2 (n + m))` of its own variance: a count of few captures leans on the mean.
    let pseudo: Option<f64> = std::env::var("PSEUDO").ok().and_then(|s| s.parse().ok());
    let shrunk: Vec<Vec<f64>> = var
        .iter()
        .zip(&n)
        .map(|(v, &k)| {
            let a = pseudo.map_or(0.5, |m| 0.5 * k as f64 / (k as f64 + m));
            v.iter().map(|x| a * x + (1.0 - a) * mean_var).collect()
        })
        .collect();
    // The neighbours: every calibration capture, or (`BANK=N`) every
    // (len / N)-th, as a blob could carry.
    let bank_size: usize = std::env::var("BANK").ok().and_then(|s| s.parse().ok()).unwrap_or(cal.len());
    let step = (cal.len() / bank_size.clamp(1, cal.len())).max(1);
    let bank: Vec<&Vec<f32>> = cal.iter().step_by(step).map(|(z, _)| z).collect();
    const K: usize = 5;
    // The squared distance to the K-th nearest bank entry, skipping `skip`
    // exact matches (the capture itself when it is in the bank).
    let knn = |z: &[f32], skip: usize| {
        let mut d: Vec<f64> =
            bank.iter().map(|b| b.iter().zip(z).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>()).collect();
        let at = (K - 1 + skip).min(d.len() - 1);
        *d.select_nth_unstable_by(at, f64::total_cmp).1
    };
    let names = ["centroid", "cosine", "msp", "energy", "maha", "knn", "maha-s", "c|m", "c|m-s"];
    const N: usize = 9;
    let score = |z: &[f32], logits: &[i32], skip: usize| -> [f64; N] {
        let d2 = |m: &[f64]| z.iter().zip(m).map(|(&a, &b)| (a as f64 - b).powi(2)).sum::<f64>();
        let cos = |m: &[f64]| {
            let norm = m.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            z.iter().zip(m).map(|(&a, &b)| a as f64 * b).sum::<f64>() / norm
        };
        let live: Vec<&Vec<f64>> = centroids.iter().zip(&n).filter(|(_, k)| **k > 0).map(|(m, _)| m).collect();
        let nearest = live.iter().map(|m| d2(m)).fold(f64::INFINITY, f64::min);
        let best_cos = live.iter().map(|m| cos(m)).fold(f64::NEG_INFINITY, f64::max);
        let l: Vec<f64> = logits.iter().map(|&v| v as f64 * scale as f64).collect();
        let max = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = l.iter().map(|v| (v - max).exp()).sum();
        let maha_of = |var: &[Vec<f64>]| {
            centroids
                .iter()
                .zip(var)
                .zip(&n)
                .filter(|(_, k)| **k > 0)
                .map(|((m, v), _)| z.iter().zip(m).zip(v).map(|((&a, &b), &s)| (a as f64 - b).powi(2) / s).sum::<f64>())
                .fold(f64::INFINITY, f64::min)
        };
        let (maha, maha_s) = (maha_of(&var), maha_of(&shrunk));
        // The two either-or scores are filled in once the single scores' thresholds are known.
        [nearest, 1.0 - best_cos, 1.0 - 1.0 / sum, -(max + sum.ln()), maha, knn(z, skip), maha_s, 0.0, 0.0]
    };
    // The calibration scores' quantile at `1 - SHARE`; with `BALANCED=1`
    // each capture weighs 1 / (its count's captures), so every count has an
    // equal say (a paper-count set holds a few dozen fours and fives).
    let balanced = std::env::var("BALANCED").is_ok_and(|b| b == "1");
    let cal_counts: Vec<usize> = calibration.rows.iter().map(|r| r.count.unwrap_or(0) as usize).collect();
    let quantile = |scores: &[[f64; N]], k: usize| {
        let mut v: Vec<(f64, f64)> = scores
            .iter()
            .zip(&cal_counts)
            .map(|(s, &c)| (s[k], if balanced { 1.0 / n[c].max(1) as f64 } else { 1.0 }))
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        let total: f64 = v.iter().map(|x| x.1).sum();
        let mut seen = 0.0;
        for &(score, w) in &v {
            seen += w;
            if seen >= (1.0 - share) * total {
                return score;
            }
        }
        v.last().map_or(0.0, |x| x.0)
    };
    let mut cal_scores: Vec<[f64; N]> =
        cal.iter().enumerate().map(|(i, (z, l))| score(z, l, usize::from(i % step == 0))).collect();
    let (t_centroid, t_maha, t_maha_s) = (quantile(&cal_scores, 0), quantile(&cal_scores, 4), quantile(&cal_scores, 6));
    let either = |s: &mut [f64; N]| {
        s[7] = (s[0] / t_centroid).max(s[4] / t_maha);
        s[8] = (s[0] / t_centroid).max(s[6] / t_maha_s);
    };
    cal_scores.iter_mut().for_each(either);
    let thresholds: Vec<f64> = (0..names.len()).map(|k| quantile(&cal_scores, k)).collect();
    let costs = CostModel::default();
    let mut familiar: Option<Vec<[f64; N]>> = None;
    println!("flag threshold: the calibration set's top {:.1} %", 100.0 * share);
    for path in &args[2..] {
        let set = load(Path::new(path), &options)?;
        let t = traces(&net, &set);
        let mut scores: Vec<[f64; N]> = t.iter().map(|(z, l)| score(z, l, 0)).collect();
        scores.iter_mut().for_each(either);
        let decided: Vec<(bool, bool)> = t
            .iter()
            .zip(&set.rows)
            .map(|((_, l), row)| {
                let logits = Logits { values: l.iter().copied().collect(), scale, familiarity: None };
                let d = decide(&logits, &costs, &Prior::UNIFORM);
                (d.count as u32 != row.count.unwrap_or(0), d.uncertain)
            })
            .collect();
        let wrong = decided.iter().filter(|d| d.0).count().max(1);
        println!("{path}: {} captures, {} wrong at the helper's count", set.len(), wrong);
        for k in 0..names.len() {
            let flagged: Vec<bool> = scores.iter().map(|s| s[k] > thresholds[k]).collect();
            let share_flagged = flagged.iter().filter(|&&f| f).count() as f64 / set.len() as f64;
            let caught = decided.iter().zip(&flagged).filter(|(d, f)| d.0 && **f).count() as f64 / wrong as f64;
            let caught_or_look =
                decided.iter().zip(&flagged).filter(|(d, f)| d.0 && (**f || d.1)).count() as f64 / wrong as f64;
            let au = familiar.as_ref().map(|fam| {
                auroc(&fam.iter().map(|s| s[k]).collect::<Vec<_>>(), &scores.iter().map(|s| s[k]).collect::<Vec<_>>())
            });
            println!(
                "  {:<8} flagged {:5.1} %  wrong ones flagged {:5.1} %, flagged or looked again {:5.1} %{}",
                names[k],
                100.0 * share_flagged,
                100.0 * caught,
                100.0 * caught_or_look,
                au.map_or(String::new(), |a| format!("  AUROC vs the familiar set {a:.3}"))
            );
        }
        familiar.get_or_insert(scores);
    }
    Ok(())
}
