//! From logits to what the robot does: probabilities, the count that
//! minimises an expected cost in which over-counting costs more than
//! under-counting, and an `uncertain` flag so the arm can look again.

use crate::forward::{Logits, MAX_CLASSES};

/// How to weigh mistakes. Made only through [`CostModel::new`] (or
/// `default`), so a decision never runs on a cost that switches a safety
/// check off: a NaN, infinite, zero or negative over-count cost, or a minimum
/// confidence outside (0, 1].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CostModel {
    over_cost: f32,
    min_confidence: f32,
}

/// Why [`CostModel::new`] refused its arguments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum CostError {
    /// The over-count cost is not a number in (0, [`CostModel::MAX_OVER_COST`]].
    OverCost,
    /// The minimum confidence is not a number in (0, 1].
    MinConfidence,
}

impl CostError {
    pub const fn message(self) -> &'static str {
        match self {
            CostError::OverCost => "the over-count cost must be a number above 0 and at most 1e6",
            CostError::MinConfidence => "the minimum confidence must be a number above 0 and at most 1",
        }
    }
}

impl core::fmt::Display for CostError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.message())
    }
}

impl CostModel {
    /// The largest over-count cost accepted (beyond it the expected costs
    /// could overflow `f32`).
    pub const MAX_OVER_COST: f32 = 1e6;

    /// `over_cost`: the cost of saying one object too many, relative to one
    /// too few (three sugar cubes asked, four in the coffee: over-counting is
    /// worse). `min_confidence`: below this probability of the chosen count
    /// the decision is `uncertain` (1: always look again).
    pub fn new(over_cost: f32, min_confidence: f32) -> Result<CostModel, CostError> {
        // Written so that NaN fails every test.
        if !(over_cost > 0.0 && over_cost <= Self::MAX_OVER_COST) {
            return Err(CostError::OverCost);
        }
        if !(min_confidence > 0.0 && min_confidence <= 1.0) {
            return Err(CostError::MinConfidence);
        }
        Ok(CostModel { over_cost, min_confidence })
    }

    pub fn over_cost(&self) -> f32 {
        self.over_cost
    }

    pub fn min_confidence(&self) -> f32 {
        self.min_confidence
    }
}

/// Over-count cost 3 and minimum confidence 0.55: chosen on 2,000 simulated
/// `--counts paper` captures per shape of a selection seed (13) as the
/// highest confidence at which every shipped blob looks again on at most
/// 4.5 % (the guide's 5 % less one standard error; the cylinder's is the
/// binding one) while over-counting at most 0.5 % of what it acts on; 0.8
/// looked again on 10-12 % of cylinder grasps. On a look no model trained on
/// (the shifted style) the over-counts acted on double at 0.55 (cylinders
/// 0.9 -> 1.8 %): a cell whose captures differ from the simulator's, and is
/// not fine-tuned, should ask for more (docs/lab/readme-log.md, "Measured on this machine").
impl Default for CostModel {
    fn default() -> Self {
        CostModel { over_cost: 3.0, min_confidence: 0.55 }
    }
}

/// The count to act on.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// The most probable count.
    pub most_probable: usize,
    /// The count with the lowest expected cost.
    pub count: usize,
    /// Probability that `count` is right.
    pub confidence: f32,
    /// `confidence` is below the threshold: look again before acting.
    pub uncertain: bool,
    /// Probability of each count, 0..classes.
    pub probabilities: Probabilities,
}

/// One probability per count (as many as the logits).
pub type Probabilities = heapless::Vec<f32, MAX_CLASSES>;

#[cfg(feature = "defmt")]
impl defmt::Format for Decision {
    fn format(&self, f: defmt::Formatter) {
        defmt::write!(
            f,
            "Decision {{ count: {}, most_probable: {}, confidence: {}, uncertain: {}, probabilities: {=[?]} }}",
            self.count,
            self.most_probable,
            self.confidence,
            self.uncertain,
            self.probabilities.as_slice()
        )
    }
}

/// What the firmware image and `handcount count` both print for a decision,
/// in the same words (so a log line means one thing wherever it came from):
///
/// ```text
/// count 1 (most probable 2, p = 0.450)
/// decision: look again (p = 0.450 < 0.550) before dropping
/// ```
///
/// or, when the decision is confident, `decision: act on 1`. `count` is the
/// count to act on (the lowest expected cost), not the most probable one.
/// Probabilities are printed to three decimals without float formatting
/// (which the image does not link).
pub struct Report<'a> {
    pub decision: &'a Decision,
    pub costs: &'a CostModel,
}

/// `p` in [0, 1] as `0.ddd`.
struct Milli(f32);

impl core::fmt::Display for Milli {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let m = (self.0.clamp(0.0, 1.0) * 1000.0 + 0.5) as u32;
        write!(f, "{}.{:03}", m / 1000, m % 1000)
    }
}

impl core::fmt::Display for Report<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let d = self.decision;
        writeln!(f, "count {} (most probable {}, p = {})", d.count, d.most_probable, Milli(d.confidence))?;
        if d.uncertain {
            write!(
                f,
                "decision: look again (p = {} < {}) before dropping",
                Milli(d.confidence),
                Milli(self.costs.min_confidence)
            )
        } else {
            write!(f, "decision: act on {}", d.count)
        }
    }
}

/// Softmax of `scale * (l - max l)` with `libm::expf`, summed upwards.
pub fn probabilities(logits: &Logits) -> Probabilities {
    let max = logits.values.iter().copied().max().unwrap_or(0);
    // The same capacity as the logits: every push fits.
    let mut p: Probabilities =
        logits.values.iter().map(|&l| libm::expf(logits.scale * (l as i64 - max as i64) as f32)).collect();
    let sum: f32 = p.iter().sum();
    if sum > 0.0 {
        for v in &mut p {
            *v /= sum;
        }
    }
    p
}

/// Decide from `logits` under `costs`.
pub fn decide(logits: &Logits, costs: &CostModel) -> Decision {
    let p = probabilities(logits);
    let n = p.len();
    // No logits (no model gives none): nothing to act on.
    if n == 0 {
        return Decision { most_probable: 0, count: 0, confidence: 0.0, uncertain: true, probabilities: p };
    }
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits(v: &[i32], scale: f32) -> Logits {
        Logits { values: heapless::Vec::from_slice(v).unwrap(), scale }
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
        let d = decide(&l, &CostModel::new(1.0, 0.5).unwrap());
        assert_eq!((d.count, d.uncertain), (2, false));
        // A confident answer is not uncertain.
        let d = decide(&logits(&[0, 0, 1000], 0.01), &CostModel::default());
        assert_eq!((d.count, d.uncertain), (2, false));
    }

    #[test]
    fn the_report_says_the_count_to_act_on_and_whether_to_look_again() {
        extern crate std;
        use std::string::ToString;
        let costs = CostModel::default();
        let d = decide(&logits(&[-1000, 0, 20], 0.01), &costs);
        assert_eq!(
            Report { decision: &d, costs: &costs }.to_string(),
            "count 1 (most probable 2, p = 0.450)\ndecision: look again (p = 0.450 < 0.550) before dropping"
        );
        let d = decide(&logits(&[0, 0, 1000], 0.01), &costs);
        assert_eq!(
            Report { decision: &d, costs: &costs }.to_string(),
            "count 2 (most probable 2, p = 1.000)\ndecision: act on 2"
        );
    }

    #[test]
    fn costs_that_would_switch_a_check_off_are_refused() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -1.0, 2e6] {
            assert_eq!(CostModel::new(bad, 0.8), Err(CostError::OverCost), "over cost {bad}");
        }
        for bad in [f32::NAN, f32::INFINITY, 0.0, -1.0, 1.01] {
            assert_eq!(CostModel::new(3.0, bad), Err(CostError::MinConfidence), "min confidence {bad}");
        }
        let d = CostModel::default();
        assert_eq!(CostModel::new(d.over_cost(), d.min_confidence()), Ok(d));
        assert!(CostModel::new(0.5, 1.0).is_ok());
    }
}
