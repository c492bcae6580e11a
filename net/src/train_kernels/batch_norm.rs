//! Batch norm in training over plain `f32` slices (NCHW): the batch's
//! statistics, the normalised output, and the three gradients, in two passes
//! each instead of the dozen tensor operations (swapped dims, reshapes,
//! means) of Burn's generic `batch_norm_train`; a slow reference beside them.
//!
//! Per channel `c`, over its `m = batch * h * w` values:
//! - `mean = sum x / m`, `var = sum (x - mean)^2 / m` (biased, as Burn's),
//!   `x^ = (x - mean) / sqrt(var + eps)`, `y = gamma x^ + beta`;
//! - `dbeta = sum dy`, `dgamma = sum dy x^`,
//!   `dx = gamma / sqrt(var + eps) * (dy - dbeta / m - x^ dgamma / m)`.
//!
//! Sums run in `f64`, each channel's in one fixed order (eight interleaved
//! partial sums, [`lane_sums`]): channels go in parallel over reads, images
//! in parallel over writes, so the numbers do not depend on the number of
//! threads.

use alloc::vec;
use alloc::vec::Vec;
use rayon::prelude::*;

/// `[batch, channels, pixels]` of a batch-norm input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NormShape {
    pub batch: usize,
    pub channels: usize,
    pub pixels: usize,
}

impl NormShape {
    fn len(&self) -> usize {
        self.batch * self.channels * self.pixels
    }
    fn count(&self) -> f64 {
        (self.batch * self.pixels) as f64
    }
    /// Channel `c`'s values of image after image.
    fn channel<'a>(&self, x: &'a [f32], c: usize) -> impl Iterator<Item = &'a [f32]> + 'a {
        let (p, image) = (self.pixels, self.channels * self.pixels);
        (0..self.batch).map(move |n| &x[n * image + c * p..][..p])
    }
}

/// Partial sums per channel: a sum of one running total waits on every
/// add; eight keep the adder busy and vectorize.
const LANES: usize = 8;

/// The `K` sums of `f(a, b)` over pairs of rows' entries, in `f64`: entry
/// `i` of each row goes to partial sum `i % LANES`, and the partial sums are
/// added in order at the end (one fixed order for a given input).
fn lane_sums<'a, const K: usize>(
    rows: impl Iterator<Item = (&'a [f32], &'a [f32])>,
    f: impl Fn(f32, f32) -> [f64; K],
) -> [f64; K] {
    // acc[k][lane]: each sum's partial sums side by side, so that the adds of
    // a chunk's lanes are one vector operation.
    let mut acc = [[0.0f64; LANES]; K];
    for (a, b) in rows {
        let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (a, b) in ca.zip(cb) {
            let terms: [[f64; K]; LANES] = core::array::from_fn(|j| f(a[j], b[j]));
            for (k, sums) in acc.iter_mut().enumerate() {
                for (j, s) in sums.iter_mut().enumerate() {
                    *s += terms[j][k];
                }
            }
        }
        for (j, (&a, &b)) in ra.iter().zip(rb).enumerate() {
            for (sums, v) in acc.iter_mut().zip(f(a, b)) {
                sums[j] += v;
            }
        }
    }
    acc.map(|sums| sums.iter().sum())
}

/// The output of the forward pass: `y`, and the batch's mean and (biased)
/// variance per channel.
pub struct Normalized {
    pub output: Vec<f32>,
    pub mean: Vec<f32>,
    pub variance: Vec<f32>,
}

fn check(s: &NormShape, x: usize, per_channel: &[usize]) {
    assert!(
        x == s.len() && per_channel.iter().all(|&l| l == s.channels),
        "batch norm {s:?}: lengths {x}, {per_channel:?}"
    );
}

/// `y = gamma * (x - mean) / sqrt(var + eps) + beta` with the batch's statistics.
pub fn forward(s: &NormShape, x: &[f32], gamma: &[f32], beta: &[f32], epsilon: f64) -> Normalized {
    check(s, x.len(), &[gamma.len(), beta.len()]);
    let stats: Vec<(f64, f64)> = (0..s.channels)
        .into_par_iter()
        .map(|c| {
            let rows = || s.channel(x, c).map(|r| (r, r));
            let [sum] = lane_sums(rows(), |v, _| [v as f64]);
            let mean = sum / s.count();
            let [squares] = lane_sums(rows(), |v, _| [(v as f64 - mean).powi(2)]);
            (mean, squares / s.count())
        })
        .collect();
    // y = a (x - mean) + beta per channel (the mean subtracted first: no
    // cancellation where it is large).
    let affine: Vec<(f32, f32, f32)> = stats
        .iter()
        .zip(gamma.iter().zip(beta))
        .map(|(&(mean, var), (&g, &b))| ((g as f64 / (var + epsilon).sqrt()) as f32, mean as f32, b))
        .collect();
    let mut output = vec![0.0; x.len()];
    output.par_chunks_mut(s.channels * s.pixels).zip(x.par_chunks(s.channels * s.pixels)).for_each(|(out, image)| {
        for ((o, i), &(a, mean, b)) in out.chunks_mut(s.pixels).zip(image.chunks(s.pixels)).zip(&affine) {
            for (o, &i) in o.iter_mut().zip(i) {
                *o = a * (i - mean) + b;
            }
        }
    });
    Normalized {
        output,
        mean: stats.iter().map(|s| s.0 as f32).collect(),
        variance: stats.iter().map(|s| s.1 as f32).collect(),
    }
}

/// The three gradients of [`forward`], given the output's: `(dx, dgamma, dbeta)`.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    s: &NormShape,
    x: &[f32],
    gamma: &[f32],
    mean: &[f32],
    variance: &[f32],
    epsilon: f64,
    dy: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    check(s, x.len(), &[gamma.len(), mean.len(), variance.len()]);
    assert_eq!(dy.len(), x.len(), "batch norm {s:?}: output gradient of {}", dy.len());
    let inv_std: Vec<f64> = variance.iter().map(|&v| 1.0 / (v as f64 + epsilon).sqrt()).collect();
    let sums: Vec<(f64, f64)> = (0..s.channels)
        .into_par_iter()
        .map(|c| {
            let (m, r) = (mean[c] as f64, inv_std[c]);
            let [db, dg] =
                lane_sums(s.channel(x, c).zip(s.channel(dy, c)), |x, dy| [dy as f64, dy as f64 * (x as f64 - m) * r]);
            (db, dg)
        })
        .collect();
    // dx = k (dy - dbeta / m) - k x^ dgamma / m = a dy + b (x - mean) + c per channel.
    let coefficients: Vec<(f32, f32, f32, f32)> = (0..s.channels)
        .map(|c| {
            let (db, dg) = sums[c];
            let k = gamma[c] as f64 * inv_std[c];
            let b = -k * dg / s.count() * inv_std[c];
            (k as f32, b as f32, (-k * db / s.count()) as f32, mean[c])
        })
        .collect();
    let mut dx = vec![0.0; x.len()];
    let image = s.channels * s.pixels;
    dx.par_chunks_mut(image).zip(x.par_chunks(image).zip(dy.par_chunks(image))).for_each(|(out, (x, dy))| {
        for (((o, x), dy), &(a, b, c, mean)) in
            out.chunks_mut(s.pixels).zip(x.chunks(s.pixels)).zip(dy.chunks(s.pixels)).zip(&coefficients)
        {
            for ((o, &x), &dy) in o.iter_mut().zip(x).zip(dy) {
                *o = a * dy + b * (x - mean) + c;
            }
        }
    });
    (dx, sums.iter().map(|s| s.1 as f32).collect(), sums.iter().map(|s| s.0 as f32).collect())
}

/// The slow references, the formulas above written out over indices.
pub mod reference {
    use super::NormShape;
    use alloc::vec;
    use alloc::vec::Vec;

    fn index(s: &NormShape, n: usize, c: usize, p: usize) -> usize {
        (n * s.channels + c) * s.pixels + p
    }

    fn stats(s: &NormShape, x: &[f32], c: usize) -> (f64, f64) {
        let m = s.count();
        let mut mean = 0.0;
        for n in 0..s.batch {
            for p in 0..s.pixels {
                mean += x[index(s, n, c, p)] as f64 / m;
            }
        }
        let mut var = 0.0;
        for n in 0..s.batch {
            for p in 0..s.pixels {
                var += (x[index(s, n, c, p)] as f64 - mean).powi(2) / m;
            }
        }
        (mean, var)
    }

    pub fn forward(s: &NormShape, x: &[f32], gamma: &[f32], beta: &[f32], epsilon: f64) -> Vec<f32> {
        let mut y = vec![0.0; x.len()];
        for c in 0..s.channels {
            let (mean, var) = stats(s, x, c);
            for n in 0..s.batch {
                for p in 0..s.pixels {
                    let i = index(s, n, c, p);
                    y[i] = (gamma[c] as f64 * (x[i] as f64 - mean) / (var + epsilon).sqrt() + beta[c] as f64) as f32;
                }
            }
        }
        y
    }

    pub fn backward(
        s: &NormShape,
        x: &[f32],
        gamma: &[f32],
        epsilon: f64,
        dy: &[f32],
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (mut dx, mut dgamma, mut dbeta) = (vec![0.0; x.len()], vec![0.0; s.channels], vec![0.0; s.channels]);
        let m = s.count();
        for c in 0..s.channels {
            let (mean, var) = stats(s, x, c);
            let inv_std = 1.0 / (var + epsilon).sqrt();
            let (mut db, mut dg) = (0.0, 0.0);
            for n in 0..s.batch {
                for p in 0..s.pixels {
                    let i = index(s, n, c, p);
                    db += dy[i] as f64;
                    dg += dy[i] as f64 * (x[i] as f64 - mean) * inv_std;
                }
            }
            for n in 0..s.batch {
                for p in 0..s.pixels {
                    let i = index(s, n, c, p);
                    let xhat = (x[i] as f64 - mean) * inv_std;
                    dx[i] = (gamma[c] as f64 * inv_std * (dy[i] as f64 - db / m - xhat * dg / m)) as f32;
                }
            }
            (dgamma[c], dbeta[c]) = (dg as f32, db as f32);
        }
        (dx, dgamma, dbeta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train_kernels::test_values::{assert_close, uniform};

    #[test]
    fn fast_batch_norm_matches_the_reference() {
        // Values far from zero on average: the centred variance matters.
        for (i, s) in [(4, 3, 25), (1, 5, 7), (7, 2, 1)].into_iter().enumerate() {
            let s = NormShape { batch: s.0, channels: s.1, pixels: s.2 };
            let seed = 4 * i as u32;
            let (x, dy) = (uniform(s.len(), seed, 2.0, 30.0), uniform(s.len(), seed + 1, 2.0, 0.0));
            let (gamma, beta) = (uniform(s.channels, seed + 2, 2.0, 0.5), uniform(s.channels, seed + 3, 2.0, 0.0));
            let fwd = forward(&s, &x, &gamma, &beta, 1e-5);
            assert_close(
                &fwd.output,
                &reference::forward(&s, &x, &gamma, &beta, 1e-5),
                &alloc::format!("{s:?} output"),
            );
            let (dx, dgamma, dbeta) = backward(&s, &x, &gamma, &fwd.mean, &fwd.variance, 1e-5, &dy);
            let (rdx, rdgamma, rdbeta) = reference::backward(&s, &x, &gamma, 1e-5, &dy);
            assert_close(&dx, &rdx, &alloc::format!("{s:?} dx"));
            assert_close(&dgamma, &rdgamma, &alloc::format!("{s:?} dgamma"));
            assert_close(&dbeta, &rdbeta, &alloc::format!("{s:?} dbeta"));
        }
    }
}
