//! Is it the classifier or the encoder that miscounts crowded hands (the
//! hard-counts issue)? On an int8 blob through the host reference, each
//! test capture's count by
//!
//! - `blob`: the blob's own classifier (the largest logit: uniform prior);
//! - `centroid`: the nearest per-count mean of the bank's vectors;
//! - `knn`: the majority of its `K` (default 15) nearest bank captures,
//!
//! each in z' (the classifier's input) and in the pooled encoder features
//! ([`reference::forward_all`]).
//! If the neighbours count the fours no better than the blob's classifier,
//! the features themselves do not separate them and no other head on this
//! encoder will. Per-count accuracy of each; for choosing levers on decide
//! seeds, not for reporting.
//!
//!     cargo run --release -p handcount --example count_neighbours -- BLOB BANK TEST
use handcount::dataset::{Dataset, LoadOptions, load};
use handcount::eval::inference;
use handcount::quantize::net::QuantNet;
use handcount::quantize::{blob::from_blob, reference};
use rayon::prelude::*;
use std::path::Path;

/// What the host reference gives of a capture: z' (the classifier input)
/// and the pooled features, each in its int8 steps (the neighbours and the
/// nearest mean are the same in real units: one scale and zero point a
/// vector), and the logits.
struct Vectors(Vec<f32>, Vec<f32>, Vec<i32>);

/// One of the two vectors of a [`Vectors`].
type Pick = fn(&Vectors) -> &Vec<f32>;

fn vectors(net: &QuantNet, set: &Dataset) -> Vec<Vectors> {
    let steps = |v: &[i8]| v.iter().map(|&q| q as f32).collect();
    (0..set.len())
        .into_par_iter()
        .map(|i| {
            let out = reference::forward_all(net, &set.pixels[i]);
            Vectors(steps(&out.classifier_input), steps(&out.pooled), out.logits)
        })
        .collect()
}

fn d2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() == 3, "usage: count_neighbours BLOB BANK TEST");
    let k: usize = std::env::var("K").ok().and_then(|s| s.parse().ok()).unwrap_or(15);
    let bytes = std::fs::read(&args[0])?;
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    let net = from_blob(&bytes)?;
    let classes = model.classes;
    let options = LoadOptions { size: model.view_side as u32, require_counts: true, skip_bad: false };
    let (bank_set, test_set) = (load(Path::new(&args[1]), &options)?, load(Path::new(&args[2]), &options)?);
    let count = |set: &Dataset| -> Vec<usize> { set.rows.iter().map(|r| r.count.unwrap_or(0) as usize).collect() };
    let (bank_counts, test_counts) = (count(&bank_set), count(&test_set));
    let (bank, test) = (vectors(&net, &bank_set), vectors(&net, &test_set));
    let argmax = |v: &[f32]| v.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i);
    // Per method, per true count: (right, seen).
    let names = ["blob", "centroid z'", "knn z'", "centroid pooled", "knn pooled"];
    let mut tally = vec![vec![(0usize, 0usize); classes]; names.len()];
    let centroids = |pick: Pick| -> Vec<Vec<f32>> {
        let dim = pick(&bank[0]).len();
        let mut m = vec![vec![0f32; dim]; classes];
        let mut n = vec![0usize; classes];
        for (v, &c) in bank.iter().zip(&bank_counts) {
            n[c] += 1;
            m[c].iter_mut().zip(pick(v)).for_each(|(a, b)| *a += b);
        }
        m.iter_mut().zip(&n).for_each(|(v, &n)| v.iter_mut().for_each(|a| *a /= n.max(1) as f32));
        m
    };
    let picks: [Pick; 2] = [|v| &v.0, |v| &v.1];
    let cents = picks.map(centroids);
    let predictions: Vec<[usize; 5]> = test
        .par_iter()
        .map(|v| {
            let logits: Vec<f32> = v.2.iter().map(|&x| x as f32).collect();
            let mut out = [argmax(&logits), 0, 0, 0, 0];
            for (j, pick) in picks.iter().enumerate() {
                let near: Vec<f32> = cents[j].iter().map(|m| -d2(pick(v), m)).collect();
                out[1 + 2 * j] = argmax(&near);
                let mut d: Vec<(f32, usize)> =
                    bank.iter().zip(&bank_counts).map(|(b, &c)| (d2(pick(v), pick(b)), c)).collect();
                d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
                let mut votes = vec![0f32; classes];
                d[..k].iter().for_each(|&(_, c)| votes[c] += 1.0);
                out[2 + 2 * j] = argmax(&votes);
            }
            out
        })
        .collect();
    for (p, &c) in predictions.iter().zip(&test_counts) {
        for (m, &guess) in p.iter().enumerate() {
            tally[m][c].1 += 1;
            tally[m][c].0 += usize::from(guess == c);
        }
    }
    println!("bank {} ({} captures), test {} ({}), k = {k}", args[1], bank.len(), args[2], test.len());
    println!("{:<16} {:>8} {}", "method", "overall", (0..classes).map(|c| format!("{c:>7}")).collect::<String>());
    for (name, t) in names.iter().zip(&tally) {
        let right: usize = t.iter().map(|x| x.0).sum();
        let seen: usize = t.iter().map(|x| x.1).sum();
        let per: String = t.iter().map(|&(r, n)| format!("{:>6.1}%", 100.0 * r as f64 / n.max(1) as f64)).collect();
        println!("{name:<16} {:>7.2}% {per}", 100.0 * right as f64 / seen.max(1) as f64);
    }
    Ok(())
}
