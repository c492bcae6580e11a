//! From logits to what the robot does: probabilities, the count that
//! minimises an expected cost in which over-counting costs more than
//! under-counting, and an `uncertain` flag so the arm can look again.

use crate::forward::{Logits, MAX_CLASSES};

/// How to weigh mistakes.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CostModel {
    /// Cost of saying one object too many, relative to one too few (three
    /// sugar cubes asked, four in the coffee: over-counting is worse).
    pub over_cost: f32,
    /// Below this probability of the chosen count the decision is `uncertain`.
    pub min_confidence: f32,
}

impl Default for CostModel {
    fn default() -> Self {
        CostModel { over_cost: 3.0, min_confidence: 0.8 }
    }
}

/// The count to act on.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Decision {
    /// The most probable count.
    pub most_probable: usize,
    /// The count with the lowest expected cost.
    pub count: usize,
    /// Probability that `count` is right.
    pub confidence: f32,
    /// `confidence` is below the threshold: look again before acting.
    pub uncertain: bool,
    pub probabilities: [f32; MAX_CLASSES],
    pub classes: usize,
}

/// Softmax of `scale * (l - max l)` with `libm::expf`, summed upwards.
pub fn probabilities(logits: &Logits) -> [f32; MAX_CLASSES] {
    let n = logits.classes.min(MAX_CLASSES);
    let mut p = [0.0f32; MAX_CLASSES];
    let max = logits.values[..n].iter().copied().max().unwrap_or(0);
    let mut sum = 0.0f32;
    for (p, &l) in p[..n].iter_mut().zip(&logits.values[..n]) {
        *p = libm::expf(logits.scale * (l as i64 - max as i64) as f32);
        sum += *p;
    }
    if sum > 0.0 {
        for v in &mut p[..n] {
            *v /= sum;
        }
    }
    p
}

/// Decide from `logits` under `costs`.
pub fn decide(logits: &Logits, costs: &CostModel) -> Decision {
    let n = logits.classes.clamp(1, MAX_CLASSES);
    let p = probabilities(logits);
    let mut most_probable = 0;
    for c in 1..n {
        if p[c] > p[most_probable] {
            most_probable = c;
        }
    }
    let expected = |k: usize| -> f32 {
        (0..n).map(|t| p[t] * if k > t { costs.over_cost * (k - t) as f32 } else { (t - k) as f32 }).sum()
    };
    let mut count = 0;
    for k in 1..n {
        if expected(k) < expected(count) {
            count = k;
        }
    }
    Decision {
        most_probable,
        count,
        confidence: p[count],
        uncertain: p[count] < costs.min_confidence,
        probabilities: p,
        classes: n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits(v: &[i32], scale: f32) -> Logits {
        let mut values = [0; MAX_CLASSES];
        values[..v.len()].copy_from_slice(v);
        Logits { values, classes: v.len(), scale }
    }

    #[test]
    fn probabilities_sum_to_one_and_follow_the_logits() {
        let p = probabilities(&logits(&[0, 100, 200], 0.01));
        assert!((p[..3].iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(p[2] > p[1] && p[1] > p[0]);
        assert!((p[2] / p[1] - core::f32::consts::E).abs() < 1e-4);
    }

    #[test]
    fn a_costly_over_count_tips_a_close_call_downwards() {
        // p ~ (0, 0.45, 0.55): the most probable is 2, but saying 2 when it is
        // 1 costs 3x, so the decision is 1, and it is uncertain.
        let l = logits(&[-1000, 0, 20], 0.01);
        let d = decide(&l, &CostModel::default());
        assert_eq!(d.most_probable, 2);
        assert_eq!(d.count, 1);
        assert!(d.uncertain);
        // With symmetric costs the most probable count wins.
        let d = decide(&l, &CostModel { over_cost: 1.0, min_confidence: 0.5 });
        assert_eq!((d.count, d.uncertain), (2, false));
        // A confident answer is not uncertain.
        let d = decide(&logits(&[0, 0, 1000], 0.01), &CostModel::default());
        assert_eq!((d.count, d.uncertain), (2, false));
    }
}
