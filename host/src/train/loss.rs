//! The stage-1 loss: supervised contrastive loss (Khosla et al. 2020, the
//! "L_out" form) on the projection with the Fourier term added.
//!
//! # The Fourier term
//! `z' = normalize(z + w1 * F(z))`, `F` the DFT magnitude of the projection
//! over `sqrt(N)`: defined, and its choice explained, with the network
//! (`handcount_net`'s docs), since inference computes it too.
//!
//! # SupCon
//! With similarities `s_ij = z'_i . z'_j / T`, positives `P(i)` = the other
//! captures with the same count, `A(i)` = every other capture:
//! `L = mean over anchors with |P(i)| > 0 of
//!      -1/|P(i)| sum_{p in P(i)} log( exp(s_ip) / sum_{a in A(i)} exp(s_ia) )`.
//! The row maximum is subtracted before `exp` (it cancels in the ratio), and
//! anchors without a positive in the batch are left out of the mean.
//!
//! # Memory of earlier batches
//! A batch of 64 rows holds about ten of each count, few of the hard ones
//! side by side. With a [`Memory`] (`handcount train --memory N`, cross-batch
//! memory as in Wang et al. 2020, "Cross-Batch Memory for Embedding
//! Learning"), `A(i)` and `P(i)` also range over the last `N` rows of `z'`
//! from earlier steps of the epoch, kept without gradient: more positives and
//! negatives per anchor at the cost of one `m x (m + N)` product. Those rows
//! were computed by slightly older weights; at training's learning rates they
//! drift slowly enough (the paper's finding), and the memory starts empty at
//! every epoch so a resumed run repeats the uninterrupted one.

use burn::prelude::*;
use std::collections::VecDeque;

/// The projection's normalisation and the Fourier term live with the network
/// (`handcount-net`), which inference needs too.
pub use handcount_net::{fourier_features, fourier_term, l2_normalize};

/// Supervised contrastive loss of a batch of embeddings `z` (rows L2-normalised)
/// with integer `labels`, at `temperature`.
pub fn supcon_loss(z: Tensor<2>, labels: &[u32], temperature: f32) -> Tensor<1> {
    supcon_loss_with(z, labels, None, temperature)
}

/// [`supcon_loss`] with the rows of a [`Memory`] as further keys (no
/// gradient flows into them): `keys` is `([k, d] rows, k labels)`.
pub fn supcon_loss_with(
    z: Tensor<2>,
    labels: &[u32],
    keys: Option<(Tensor<2>, &[u32])>,
    temperature: f32,
) -> Tensor<1> {
    let [m, _] = z.dims();
    assert_eq!(labels.len(), m, "one label per embedding");
    let device = z.device();
    let (keys, key_labels) = match keys {
        Some((rows, key_labels)) if !key_labels.is_empty() => {
            assert_eq!(rows.dims()[0], key_labels.len(), "one label per memory row");
            let all: Vec<u32> = labels.iter().chain(key_labels).copied().collect();
            (Tensor::cat(vec![z.clone(), rows.detach()], 0), all)
        }
        _ => (z.clone(), labels.to_vec()),
    };
    let n = key_labels.len();
    let sim = z.matmul(keys.transpose()) / temperature; // [m, n]
    // Stability: subtract each row's maximum (a constant per row, no gradient needed).
    let row_max = sim.clone().max_dim(1).detach();
    let sim = sim - row_max;

    let mut others = vec![1.0f32; m * n];
    let mut positives = vec![0.0f32; m * n];
    for i in 0..m {
        others[i * n + i] = 0.0;
        for j in 0..n {
            if i != j && labels[i] == key_labels[j] {
                positives[i * n + j] = 1.0;
            }
        }
    }
    let pos_count: Vec<f32> = positives.chunks(n).map(|r| r.iter().sum()).collect();
    let valid: Vec<f32> = pos_count.iter().map(|&c| if c > 0.0 { 1.0 } else { 0.0 }).collect();
    let n_valid: f32 = valid.iter().sum();
    let others = Tensor::<2>::from_data(TensorData::new(others, [m, n]), &device);
    let positives = Tensor::<2>::from_data(TensorData::new(positives, [m, n]), &device);
    let pos_count =
        Tensor::<1>::from_data(TensorData::new(pos_count.iter().map(|c| c.max(1.0)).collect(), [m]), &device);
    let valid = Tensor::<1>::from_data(TensorData::new(valid, [m]), &device);

    let denom = (sim.clone().exp() * others).sum_dim(1).log(); // [m, 1]
    let log_prob = sim - denom;
    let mean_log_prob_pos = (log_prob * positives).sum_dim(1).squeeze_dim::<1>(1) / pos_count;
    -(mean_log_prob_pos * valid).sum() / n_valid.max(1.0)
}

/// The last `capacity` rows of `z'` (and their labels) from earlier steps,
/// oldest first out: the extra keys of [`supcon_loss_with`].
#[derive(Debug)]
pub struct Memory {
    capacity: usize,
    rows: VecDeque<(Vec<f32>, u32)>,
}

impl Memory {
    /// An empty memory of `capacity` rows (0: no memory, [`Memory::keys`] is `None`).
    pub fn new(capacity: usize) -> Self {
        Memory { capacity, rows: VecDeque::with_capacity(capacity) }
    }

    /// Rows held now.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Remember a batch's rows of `z'` (`[m, d]`, taken without gradient) with
    /// their labels, dropping the oldest beyond capacity.
    pub fn push(&mut self, z: &Tensor<2>, labels: &[u32]) {
        if self.capacity == 0 {
            return;
        }
        let [m, d] = z.dims();
        assert_eq!(labels.len(), m, "one label per row");
        let data: Vec<f32> = z.clone().detach().into_data().try_to_vec().expect("f32 rows");
        for (row, &label) in data.chunks(d).zip(labels) {
            if self.rows.len() == self.capacity {
                self.rows.pop_front();
            }
            self.rows.push_back((row.to_vec(), label));
        }
    }

    /// The rows as a `[k, d]` tensor on `device` and their labels, or `None`
    /// while empty.
    pub fn keys(&self, device: &Device) -> Option<(Tensor<2>, Vec<u32>)> {
        let d = self.rows.front()?.0.len();
        let data: Vec<f32> = self.rows.iter().flat_map(|(r, _)| r.iter().copied()).collect();
        let labels = self.rows.iter().map(|&(_, l)| l).collect();
        Some((Tensor::from_data(TensorData::new(data, [self.rows.len(), d]), device), labels))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn device() -> Device {
        Device::flex()
    }

    fn tensor(rows: &[&[f32]]) -> Tensor<2> {
        let n = rows[0].len();
        let data: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_data(TensorData::new(data, [rows.len(), n]), &device())
    }

    fn value(t: Tensor<1>) -> f64 {
        t.into_scalar::<f32>() as f64
    }

    /// The loss as the text above defines it, in f64, loop by loop.
    fn reference(z: &[Vec<f64>], labels: &[u32], t: f64) -> f64 {
        reference_with(z, labels, &[], &[], t)
    }

    /// The same with memory rows `mem` (labels `mem_labels`) as further keys:
    /// key `j` is `z[j]` for `j < m`, then `mem[j - m]`.
    fn reference_with(z: &[Vec<f64>], labels: &[u32], mem: &[Vec<f64>], mem_labels: &[u32], t: f64) -> f64 {
        let m = z.len();
        let keys: Vec<&Vec<f64>> = z.iter().chain(mem).collect();
        let key_labels: Vec<u32> = labels.iter().chain(mem_labels).copied().collect();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>() / t;
        let (mut total, mut anchors) = (0.0, 0);
        for i in 0..m {
            let pos: Vec<usize> = (0..keys.len()).filter(|&p| p != i && key_labels[p] == labels[i]).collect();
            if pos.is_empty() {
                continue;
            }
            let denom: f64 = (0..keys.len()).filter(|&a| a != i).map(|a| dot(&z[i], keys[a]).exp()).sum();
            total += -pos.iter().map(|&p| (dot(&z[i], keys[p]).exp() / denom).ln()).sum::<f64>() / pos.len() as f64;
            anchors += 1;
        }
        total / anchors.max(1) as f64
    }

    fn unit_rows(n: usize, d: usize, seed: u64) -> Vec<Vec<f64>> {
        use rand::Rng;
        let mut rng = crate::sim::capture_rng(seed, 0);
        (0..n)
            .map(|_| {
                let v: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
                let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                v.into_iter().map(|x| x / n).collect()
            })
            .collect()
    }

    fn f32_tensor(rows: &[Vec<f64>], device: &Device) -> Tensor<2> {
        let data: Vec<f32> = rows.iter().flatten().map(|&x| x as f32).collect();
        Tensor::from_data(TensorData::new(data, [rows.len(), rows[0].len()]), device)
    }

    #[test]
    fn supcon_with_memory_matches_the_loop_reference_and_takes_no_gradient_into_it() {
        let (z, mem) = (unit_rows(6, 5, 3), unit_rows(9, 5, 4));
        let labels = [0, 1, 2, 0, 1, 3];
        // Count 4 only in the memory (no positive there for any anchor); count 3
        // once in the batch: its anchor has positives only in the memory.
        let mem_labels = [3, 0, 4, 1, 3, 2, 2, 0, 4];
        let device = Device::flex().autodiff();
        let zt = f32_tensor(&z, &device).require_grad();
        let mt = f32_tensor(&mem, &device).require_grad();
        for t in [0.5f32, 0.1] {
            let l = supcon_loss_with(zt.clone(), &labels, Some((mt.clone(), &mem_labels)), t);
            let r = reference_with(&z, &labels, &mem, &mem_labels, t as f64);
            let got = l.clone().into_scalar::<f32>() as f64;
            assert!((got - r).abs() < 1e-4 * r.max(1.0), "T={t}: {got} vs {r}");
            assert!((r - reference(&z, &labels, t as f64)).abs() > 1e-3, "the memory changes the loss");
            let grads = l.backward();
            assert!(zt.grad(&grads).is_some(), "the batch rows get a gradient");
            assert!(mt.grad(&grads).is_none(), "the memory rows do not");
        }
        // Without memory rows it is the plain loss.
        let flex = Device::flex();
        let none = supcon_loss_with(f32_tensor(&z, &flex), &labels, None, 0.1);
        assert_eq!(value(none), value(supcon_loss(f32_tensor(&z, &flex), &labels, 0.1)));
    }

    #[test]
    fn the_memory_keeps_the_newest_rows_up_to_its_capacity() {
        let device = Device::flex();
        let batch =
            |first: f32| Tensor::<2>::from_data(TensorData::new(vec![first, 0.0, first + 1.0, 0.0], [2, 2]), &device);
        let mut memory = Memory::new(3);
        assert!(memory.keys(&device).is_none());
        memory.push(&batch(1.0), &[0, 1]);
        memory.push(&batch(3.0), &[2, 3]);
        assert_eq!(memory.len(), 3);
        let (rows, labels) = memory.keys(&device).unwrap();
        assert_eq!(labels, [1, 2, 3], "oldest dropped first");
        assert_eq!(rows.into_data().try_to_vec::<f32>().unwrap(), [2.0, 0.0, 3.0, 0.0, 4.0, 0.0]);
        let mut off = Memory::new(0);
        off.push(&batch(1.0), &[0, 1]);
        assert!(off.is_empty() && off.keys(&device).is_none());
    }

    #[test]
    fn supcon_on_a_batch_worked_by_hand() {
        // z1 = z2 = e1, z3 = e2, labels 0, 0, 1, T = 1. Anchors 1 and 2 each have
        // one positive at similarity 1 and one negative at 0: -ln(e / (e + 1)) =
        // ln(1 + 1/e). Anchor 3 has no positive and is left out.
        let z = tensor(&[&[1.0, 0.0], &[1.0, 0.0], &[0.0, 1.0]]);
        let l = value(supcon_loss(z, &[0, 0, 1], 1.0));
        let expect = (1.0 + (-1.0f64).exp()).ln();
        assert!((l - expect).abs() < 1e-6, "{l} vs {expect}");
    }

    #[test]
    fn supcon_of_a_collapsed_batch_is_ln_m_minus_1() {
        for (m, t) in [(4usize, 0.1f32), (8, 0.5), (32, 0.1)] {
            let row = [0.6f32, 0.8];
            let rows: Vec<&[f32]> = (0..m).map(|_| &row[..]).collect();
            let labels: Vec<u32> = (0..m as u32).map(|i| i % 3).collect();
            let l = value(supcon_loss(tensor(&rows), &labels, t));
            assert!((l - ((m - 1) as f64).ln()).abs() < 1e-4, "m={m}: {l}");
        }
    }

    #[test]
    fn supcon_matches_the_loop_reference_and_is_stable_at_low_temperature() {
        let mut rng = crate::sim::capture_rng(9, 9);
        use rand::Rng;
        let z: Vec<Vec<f64>> = (0..10)
            .map(|_| {
                let v: Vec<f64> = (0..6).map(|_| rng.random_range(-1.0..1.0)).collect();
                let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                v.into_iter().map(|x| x / n).collect()
            })
            .collect();
        let labels = [0, 1, 2, 0, 1, 2, 0, 1, 3, 0];
        let rows32: Vec<Vec<f32>> = z.iter().map(|r| r.iter().map(|&x| x as f32).collect()).collect();
        let rows: Vec<&[f32]> = rows32.iter().map(|r| &r[..]).collect();
        for t in [0.5f32, 0.1, 0.01] {
            let l = value(supcon_loss(tensor(&rows), &labels, t));
            let r = reference(&z, &labels, t as f64);
            assert!(l.is_finite() && (l - r).abs() < 1e-3 * r.max(1.0), "T={t}: {l} vs {r}");
        }
        // A batch where no anchor has a positive gives 0, not NaN.
        let l = value(supcon_loss(tensor(&rows[..3]), &[0, 1, 2], 0.1));
        assert_eq!(l, 0.0);
    }

    #[test]
    fn supcon_gradient_matches_finite_differences_of_the_reference() {
        let rows = [[0.6f64, 0.8, 0.0], [0.0, 0.6, 0.8], [0.8, 0.0, 0.6], [0.36, 0.48, 0.8], [0.8, 0.6, 0.0]];
        let labels = [0, 1, 0, 1, 2];
        let t = 0.2;
        let device = Device::flex().autodiff();
        let data: Vec<f32> = rows.iter().flatten().map(|&x| x as f32).collect();
        let z = Tensor::<2>::from_data(TensorData::new(data, [5, 3]), &device).require_grad();
        let grads = supcon_loss(z.clone(), &labels, t as f32).backward();
        let g: Vec<f32> = z.grad(&grads).expect("gradient").into_data().iter::<f32>().collect();
        let h = 1e-6;
        for i in 0..5 {
            for k in 0..3 {
                let mut plus: Vec<Vec<f64>> = rows.iter().map(|r| r.to_vec()).collect();
                let mut minus = plus.clone();
                plus[i][k] += h;
                minus[i][k] -= h;
                let fd = (reference(&plus, &labels, t) - reference(&minus, &labels, t)) / (2.0 * h);
                let got = g[i * 3 + k] as f64;
                assert!(
                    (got - fd).abs() < 1e-3 * fd.abs().max(1.0),
                    "d/dz[{i}][{k}]: autodiff {got} vs finite difference {fd}"
                );
            }
        }
    }

    #[test]
    fn fourier_term_is_the_dft_magnitude_over_sqrt_n() {
        // An impulse has a flat spectrum; a constant has all its energy at bin 0.
        let f = fourier_term(tensor(&[&[1.0, 0.0, 0.0, 0.0], &[0.5, 0.5, 0.5, 0.5]]));
        let v = f.into_data().try_into_vec::<f32>().unwrap();
        let expect = [0.5, 0.5, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0];
        for (a, b) in v.iter().zip(expect) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
        // Parseval: |F(z)| = |z|; mirror symmetry |X[k]| = |X[N-k]|; shift invariance.
        let z = [0.3f32, -1.2, 0.7, 0.1, 2.0, -0.4, 0.0, 0.9];
        let shifted = [0.9f32, 0.3, -1.2, 0.7, 0.1, 2.0, -0.4, 0.0];
        let f = fourier_term(tensor(&[&z, &shifted])).into_data().try_into_vec::<f32>().unwrap();
        let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm(&f[..8]) - norm(&z)).abs() < 1e-4);
        for k in 1..8 {
            assert!((f[k] - f[8 - k]).abs() < 1e-5);
            assert!((f[k] - f[8 + k]).abs() < 1e-5, "circular shift leaves |F| alone");
        }
        // With weight 0 the features are just the normalised projection.
        let z0 = fourier_features(tensor(&[&[3.0, 4.0]]), 0.0).into_data().try_into_vec::<f32>().unwrap();
        assert!((z0[0] - 0.6).abs() < 1e-6 && (z0[1] - 0.8).abs() < 1e-6);
    }
}
