//! The baselines' classification losses, each the mean over the batch's rows.
//!
//! # The paper's error-sensitive loss, and how we read it
//! The paper writes `loss = [(1/70) * (T - P) - 1] * log(p + 1e-20)`, with
//! `T` the true count, `P` the predicted count and `p` "the probability of
//! the predicted count".
//!
//! - **Its sign.** With counts 0..=5, `|T - P| <= 5`, so the bracket lies in
//!   `[-1.07, -0.93]`: always negative. `log p <= 0`, so the loss is
//!   positive, and it is `w * (-log p)` with `w = 1 - (T - P) / 70`.
//! - **Read literally** (`p` the probability of `P`, the argmax): its
//!   gradient only ever raises the probability of whatever the model already
//!   predicts, right or wrong; nothing pulls towards `T`. It rewards
//!   confidence, weighted by the error, and a network trained on it alone
//!   keeps its first guesses ([`error_sensitive_literal`]; the test shows the
//!   gradient).
//! - **As we train it** ([`error_sensitive`]): `p` is the probability the
//!   model gives the *true* count, so the loss is cross-entropy weighted per
//!   capture by `w`, with `P` the argmax taken without gradient. An
//!   over-count (`P > T`) weighs `1 + (P - T)/70`, an under-count
//!   `1 - (T - P)/70`, a right answer 1: over-counting, the robot's
//!   irreversible error, costs more. At these counts the weights stay within
//!   7 % of 1, so it is close to plain cross-entropy ([`cross_entropy`]);
//!   the paper's 1/70 suits far larger counts.
//!
//! The `+ 1e-20` is kept as a floor on `log p` (`ln 1e-20`), computed from
//! the log-softmax so that nothing underflows first.

use burn::prelude::*;
use burn::tensor::activation::log_softmax;

/// The paper's `1/70`: how much one object of error changes a capture's weight.
pub const ERROR_SCALE: f32 = 1.0 / 70.0;

/// `ln(1e-20)`: the paper's `log(p + 1e-20)` never goes below it.
const LOG_FLOOR: f32 = -46.051_7;

/// Which loss a baseline trains with (`handcount train --loss`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum CountLoss {
    /// Plain cross-entropy.
    CrossEntropy,
    /// The paper's error-sensitive loss as we read it: cross-entropy weighted
    /// by `1 - (T - P)/70` (over-counts weigh more).
    ErrorSensitive,
    /// The same formula with `p` the probability of the predicted count, as
    /// the paper's text says: it only rewards confidence (for comparison).
    ErrorSensitiveLiteral,
}

impl CountLoss {
    /// The loss of `logits` `[B, classes]` against `labels`, mean over rows.
    pub fn forward(self, logits: Tensor<2>, labels: &[u32]) -> Tensor<1> {
        match self {
            CountLoss::CrossEntropy => cross_entropy(logits, labels),
            CountLoss::ErrorSensitive => error_sensitive(logits, labels),
            CountLoss::ErrorSensitiveLiteral => error_sensitive_literal(logits, labels),
        }
    }
}

fn column(values: Vec<i64>, device: &Device) -> Tensor<2, Int> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n, 1]), device)
}

/// The argmax of each row, as plain numbers (no gradient).
fn predicted(logits: &Tensor<2>) -> Vec<i64> {
    logits.clone().argmax(1).into_data().iter::<i64>().collect()
}

/// `-mean(w_i * log p_i[k_i])` over rows `i`, `log p` floored at `ln 1e-20`.
fn weighted_nll(logits: Tensor<2>, picked: Vec<i64>, weights: Vec<f32>) -> Tensor<1> {
    let device = logits.device();
    let n = weights.len();
    let log_p = log_softmax(logits, 1).clamp_min(LOG_FLOOR).gather(1, column(picked, &device));
    let w = Tensor::<2>::from_data(TensorData::new(weights, [n, 1]), &device);
    -(log_p * w).mean().reshape([1])
}

/// Cross-entropy, mean over rows.
pub fn cross_entropy(logits: Tensor<2>, labels: &[u32]) -> Tensor<1> {
    let truth = labels.iter().map(|&t| t as i64).collect();
    weighted_nll(logits, truth, vec![1.0; labels.len()])
}

/// Each row's weight `1 - (T - P)/70`, `P` the argmax.
pub fn error_weights(predicted: &[i64], labels: &[u32]) -> Vec<f32> {
    predicted.iter().zip(labels).map(|(&p, &t)| 1.0 - ERROR_SCALE * (t as f32 - p as f32)).collect()
}

/// The error-sensitive loss as we train it: `-(1 - (T - P)/70) * log p_T`.
pub fn error_sensitive(logits: Tensor<2>, labels: &[u32]) -> Tensor<1> {
    let weights = error_weights(&predicted(&logits), labels);
    let truth = labels.iter().map(|&t| t as i64).collect();
    weighted_nll(logits, truth, weights)
}

/// The formula read literally: `-(1 - (T - P)/70) * log p_P`, `p_P` the
/// probability of the predicted count.
pub fn error_sensitive_literal(logits: Tensor<2>, labels: &[u32]) -> Tensor<1> {
    let p = predicted(&logits);
    let weights = error_weights(&p, labels);
    weighted_nll(logits, p, weights)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits(rows: &[[f32; 3]], device: &Device) -> Tensor<2> {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_data(TensorData::new(flat, [rows.len(), 3]), device).require_grad()
    }

    fn value(t: Tensor<1>) -> f32 {
        t.into_scalar::<f32>()
    }

    #[test]
    fn cross_entropy_matches_burns() {
        let device = Device::flex().autodiff();
        let x = logits(&[[2.0, 0.5, -1.0], [0.1, 0.2, 3.0]], &device);
        let ours = value(cross_entropy(x.clone(), &[1, 2]));
        let targets = Tensor::<1, Int>::from_data(TensorData::new(vec![1i64, 2], [2]), &device);
        let burns = value(burn::nn::loss::CrossEntropyLossConfig::new().init(&device).forward(x, targets));
        assert!((ours - burns).abs() < 1e-5, "{ours} against {burns}");
    }

    #[test]
    fn an_over_count_costs_more_than_an_under_count_and_a_right_count_is_cross_entropy() {
        let device = Device::flex().autodiff();
        // The same probability (of the true count) in each row, predicted 2.
        let row = [[0.0, 1.0, 2.0]];
        let ce = value(cross_entropy(logits(&row, &device), &[1]));
        let over = value(error_sensitive(logits(&row, &device), &[1])); // T 1, P 2
        let under = value(error_sensitive(logits(&[[2.0, 1.0, 0.0]], &device), &[1])); // T 1, P 0
        assert!((over - ce * (1.0 + 1.0 / 70.0)).abs() < 1e-5, "{over} {ce}");
        assert!((under - ce * (1.0 - 1.0 / 70.0)).abs() < 1e-5, "{under} {ce}");
        assert!(over > under);
        let right = value(error_sensitive(logits(&row, &device), &[2]));
        assert!((right - value(cross_entropy(logits(&row, &device), &[2]))).abs() < 1e-6);
        assert!(over > 0.0 && under > 0.0, "the loss is positive: the bracket is negative, so is log p");
    }

    #[test]
    fn read_literally_the_loss_raises_a_wrong_prediction() {
        let device = Device::flex().autodiff();
        // Predicts 2, the truth is 0.
        let x = logits(&[[0.0, 0.5, 2.0]], &device);
        let literal = error_sensitive_literal(x.clone(), &[0]);
        let grad = x.grad(&literal.backward()).expect("logits take part").into_data();
        let g: Vec<f32> = grad.iter::<f32>().collect();
        // Gradient descent moves the logits by -g: the wrong count goes up, the true one down.
        assert!(g[2] < 0.0 && g[0] > 0.0, "{g:?}");
        // As we train it, the true count goes up and the predicted one down.
        let ours = error_sensitive(x.clone(), &[0]);
        let g: Vec<f32> = x.grad(&ours.backward()).expect("logits take part").into_data().iter::<f32>().collect();
        assert!(g[0] < 0.0 && g[2] > 0.0, "{g:?}");
    }

    #[test]
    fn log_p_is_floored_at_ln_1e_20() {
        let device = Device::flex().autodiff();
        let x = logits(&[[200.0, 0.0, 0.0]], &device);
        let v = value(cross_entropy(x, &[1]));
        assert!((v - 46.0517).abs() < 1e-3, "{v}");
    }
}
