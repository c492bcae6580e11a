//! From logits to what the robot does: probabilities under the task's count
//! prior, the count that minimises an expected cost in which over-counting
//! costs more than under-counting, an `uncertain` flag so the arm can look
//! again, and the capture's familiarity, so that it does not act at all on a
//! capture unlike those the blob was made on ([`Action`]).

use crate::forward::{Familiarity, Logits, MAX_CLASSES};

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
    /// How familiar the capture is (`None`: the blob cannot tell).
    pub familiarity: Option<Familiarity>,
}

/// What the robot does with a decision: the one place the rule is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Action {
    /// The capture is unlike those the blob was made on: do not act on any
    /// count (the cell needs captures and fine-tuning).
    Unfamiliar,
    /// Too unsure of the count: look again before dropping.
    LookAgain,
    /// Act on this count.
    Act(usize),
}

impl Decision {
    /// Unfamiliar first (a confident count on a capture the network never
    /// saw the like of is no count), then below the minimum confidence, else act.
    pub fn action(&self) -> Action {
        if self.familiarity.is_some_and(|f| f.unfamiliar()) {
            Action::Unfamiliar
        } else if self.uncertain {
            Action::LookAgain
        } else {
            Action::Act(self.count)
        }
    }
}

/// One probability per count (as many as the logits).
pub type Probabilities = heapless::Vec<f32, MAX_CLASSES>;

#[cfg(feature = "defmt")]
impl defmt::Format for Decision {
    fn format(&self, f: defmt::Formatter) {
        defmt::write!(
            f,
            "Decision {{ count: {}, most_probable: {}, confidence: {}, uncertain: {}, probabilities: {=[?]}, familiarity: {} }}",
            self.count,
            self.most_probable,
            self.confidence,
            self.uncertain,
            self.probabilities.as_slice(),
            self.familiarity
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
/// or, when the decision is confident, `decision: act on 1`; on a capture
/// unlike those the blob was made on (whatever the confidence):
///
/// ```text
/// decision: unfamiliar (distance 9120 > 5210): do not act; record captures of this cell and fine-tune
/// ```
///
/// `count` is the count to act on (the lowest expected cost), not the most
/// probable one.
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
        match (d.action(), d.familiarity) {
            (Action::Unfamiliar, Some(u)) => write!(
                f,
                "decision: unfamiliar (distance {} > {}): do not act; record captures of this cell and fine-tune",
                u.distance, u.threshold
            ),
            (Action::Act(count), _) => write!(f, "decision: act on {count}"),
            _ => write!(
                f,
                "decision: look again (p = {} < {}) before dropping",
                Milli(d.confidence),
                Milli(self.costs.min_confidence)
            ),
        }
    }
}

/// How often each count is met where the model counts: the task's, not the
/// model's. A blob's scores are the model's own, as trained on balanced
/// counts (`blob::Scores::AsTrained`); the prior weighs them at decision
/// time ([`probabilities`]), so one blob serves a bin of mostly single
/// objects and a cell that is asked for four alike. Made only through
/// [`Prior::new`] or [`Prior::parse`]: every weight a finite number in
/// `0..=`[`Prior::MAX_WEIGHT`], at least one above zero. The weights are
/// relative (`1,1,1` is uniform) and used as given, not normalised.
#[derive(Clone, Debug, PartialEq)]
pub struct Prior {
    /// Empty: uniform (the scores as they are).
    weights: heapless::Vec<f32, MAX_CLASSES>,
}

/// Why a prior was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PriorError {
    /// A weight is not a number in `0..=MAX_WEIGHT`.
    Weight,
    /// Every weight is zero: no count is possible.
    AllZero,
    /// More weights than the core has counts (`MAX_CLASSES`).
    TooMany,
    /// Not `uniform` nor weights separated by commas.
    Syntax,
    /// The prior has `prior` weights and the model `model` counts.
    Classes { prior: usize, model: usize },
    /// The blob's scores already carry a prior (folded at export, or not
    /// recorded): only the uniform prior leaves them as they are.
    ScoresCarryAPrior,
}

impl PriorError {
    pub const fn message(self) -> &'static str {
        match self {
            PriorError::Weight => "every prior weight must be a number from 0 to 1e6",
            PriorError::AllZero => "a prior needs at least one weight above 0",
            PriorError::TooMany => "a prior has at most one weight per count the core knows (16)",
            PriorError::Syntax => {
                "a prior is `uniform` or one whole-number weight per count, separated by commas (200,400,...)"
            }
            PriorError::Classes { .. } => "the prior needs one weight per count of the model",
            PriorError::ScoresCarryAPrior => {
                "this blob's scores already carry a count prior (folded in at export, or a blob too old to \
                 say): re-export it without --prior to choose the prior at run time"
            }
        }
    }
}

impl core::fmt::Display for PriorError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            PriorError::Classes { prior, model } => {
                write!(f, "the prior has {prior} weights, the model counts 0..={}", model.saturating_sub(1))
            }
            e => f.write_str(e.message()),
        }
    }
}

impl Prior {
    /// Every count as likely as the next: the model's scores as they are.
    pub const UNIFORM: Prior = Prior { weights: heapless::Vec::new() };
    /// The largest weight accepted (products with probabilities stay far
    /// from `f32`'s range).
    pub const MAX_WEIGHT: f32 = 1e6;

    pub fn new(weights: &[f32]) -> Result<Prior, PriorError> {
        // Written so that NaN fails the test.
        if !weights.iter().all(|&w| (0.0..=Self::MAX_WEIGHT).contains(&w)) {
            return Err(PriorError::Weight);
        }
        if !weights.iter().any(|&w| w > 0.0) {
            return Err(PriorError::AllZero);
        }
        Ok(Prior { weights: heapless::Vec::from_slice(weights).map_err(|_| PriorError::TooMany)? })
    }

    /// `uniform`, or whole-number weights of counts 0, 1, ... separated by
    /// commas (the images' `prior=` word; `handcount count --prior` prints
    /// the weights it used in this form). Whole numbers up to
    /// [`Prior::MAX_WEIGHT`] are exact in f32, so the text means the same
    /// weights everywhere, and parsing them needs no float parser in flash
    /// (that would cost a board image about 21 KiB).
    pub fn parse(text: &str) -> Result<Prior, PriorError> {
        if text == "uniform" {
            return Ok(Prior::UNIFORM);
        }
        let mut weights: heapless::Vec<f32, MAX_CLASSES> = heapless::Vec::new();
        for w in text.split(',') {
            let w = w.trim();
            if w.is_empty() || !w.bytes().all(|b| b.is_ascii_digit()) {
                return Err(PriorError::Syntax);
            }
            // More digits than u32 holds is out of range, not bad syntax.
            let w = w.parse::<u32>().map_or(f32::INFINITY, |w| w as f32);
            weights.push(w).map_err(|_| PriorError::TooMany)?;
        }
        Prior::new(&weights)
    }

    /// Whether the prior is uniform.
    pub fn is_uniform(&self) -> bool {
        self.weights.is_empty()
    }

    /// The weights (empty when uniform).
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// The prior is uniform or has one weight per count of a model of `classes`.
    pub fn fits(&self, classes: usize) -> Result<(), PriorError> {
        match self.weights.len() {
            0 => Ok(()),
            n if n == classes => Ok(()),
            n => Err(PriorError::Classes { prior: n, model: classes }),
        }
    }

    /// [`Prior::fits`] the model's counts, and the model's scores take a
    /// prior (`Scores::AsTrained`) unless this one is uniform: checked once,
    /// before the first capture, by every image and `handcount count`.
    pub fn fits_model(&self, model: &crate::blob::Model) -> Result<(), PriorError> {
        self.fits(model.classes)?;
        if self.is_uniform() || model.scores.takes_a_prior() { Ok(()) } else { Err(PriorError::ScoresCarryAPrior) }
    }
}

#[cfg(feature = "defmt")]
impl defmt::Format for Prior {
    fn format(&self, f: defmt::Formatter) {
        if self.is_uniform() {
            defmt::write!(f, "uniform")
        } else {
            defmt::write!(f, "{=[?]}", self.weights.as_slice())
        }
    }
}

impl Default for Prior {
    /// Uniform: the README's recommendation when the task's counts are not
    /// known (it assumes nothing about the bin; the over-count cost, not
    /// the prior, keeps the arm from over-counting).
    fn default() -> Self {
        Prior::UNIFORM
    }
}

/// The count probabilities under `prior`, as the numeric contract
/// (`quant`, "Logits") states them: `e[c] = libm::expf(scale * (l[c] - max
/// l))`, times the prior's weight `w[c]` unless the prior is uniform (one f32
/// multiply; a count past the prior's weights has weight 0), then each
/// divided by their sum, summed upwards (all zero when the sum is).
pub fn probabilities(logits: &Logits, prior: &Prior) -> Probabilities {
    let max = logits.values.iter().copied().max().unwrap_or(0);
    // The same capacity as the logits: every push fits.
    let mut p: Probabilities =
        logits.values.iter().map(|&l| libm::expf(logits.scale * (l as i64 - max as i64) as f32)).collect();
    if !prior.is_uniform() {
        for (c, v) in p.iter_mut().enumerate() {
            *v *= prior.weights.get(c).copied().unwrap_or(0.0);
        }
    }
    let sum: f32 = p.iter().sum();
    if sum > 0.0 {
        for v in &mut p {
            *v /= sum;
        }
    }
    p
}

/// Decide from `logits` under the task's `prior` and `costs`.
pub fn decide(logits: &Logits, costs: &CostModel, prior: &Prior) -> Decision {
    let p = probabilities(logits, prior);
    let n = p.len();
    // No logits (no model gives none): nothing to act on.
    if n == 0 {
        return Decision {
            most_probable: 0,
            count: 0,
            confidence: 0.0,
            uncertain: true,
            probabilities: p,
            familiarity: logits.familiarity,
        };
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
        familiarity: logits.familiarity,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits(v: &[i32], scale: f32) -> Logits {
        Logits { values: heapless::Vec::from_slice(v).unwrap(), scale, familiarity: None }
    }

    #[test]
    fn probabilities_sum_to_one_and_follow_the_logits() {
        let p = probabilities(&logits(&[0, 100, 200], 0.01), &Prior::UNIFORM);
        assert!((p[..3].iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(p[2] > p[1] && p[1] > p[0]);
        assert!((p[2] / p[1] - core::f32::consts::E).abs() < 1e-4);
    }

    #[test]
    fn a_costly_over_count_tips_a_close_call_downwards() {
        // p ~ (0, 0.45, 0.55): the most probable is 2, but saying 2 when it is
        // 1 costs 3x, so the decision is 1, and it is uncertain.
        let l = logits(&[-1000, 0, 20], 0.01);
        let d = decide(&l, &CostModel::default(), &Prior::UNIFORM);
        assert_eq!(d.most_probable, 2);
        assert_eq!(d.count, 1);
        assert!(d.uncertain);
        // With symmetric costs the most probable count wins.
        let d = decide(&l, &CostModel::new(1.0, 0.5).unwrap(), &Prior::UNIFORM);
        assert_eq!((d.count, d.uncertain), (2, false));
        // A confident answer is not uncertain.
        let d = decide(&logits(&[0, 0, 1000], 0.01), &CostModel::default(), &Prior::UNIFORM);
        assert_eq!((d.count, d.uncertain), (2, false));
    }

    #[test]
    fn the_report_says_the_count_to_act_on_and_whether_to_look_again() {
        extern crate std;
        use std::string::ToString;
        let costs = CostModel::default();
        let d = decide(&logits(&[-1000, 0, 20], 0.01), &costs, &Prior::UNIFORM);
        assert_eq!(
            Report { decision: &d, costs: &costs }.to_string(),
            "count 1 (most probable 2, p = 0.450)\ndecision: look again (p = 0.450 < 0.550) before dropping"
        );
        let d = decide(&logits(&[0, 0, 1000], 0.01), &costs, &Prior::UNIFORM);
        assert_eq!(
            Report { decision: &d, costs: &costs }.to_string(),
            "count 2 (most probable 2, p = 1.000)\ndecision: act on 2"
        );
    }

    #[test]
    fn an_unfamiliar_capture_is_not_acted_on_however_confident() {
        extern crate std;
        use std::string::ToString;
        let costs = CostModel::default();
        let mut l = logits(&[0, 0, 1000], 0.01);
        l.familiarity = Some(Familiarity { distance: 9120, threshold: 5210 });
        let d = decide(&l, &costs, &Prior::UNIFORM);
        assert_eq!((d.count, d.uncertain, d.action()), (2, false, Action::Unfamiliar));
        assert_eq!(
            Report { decision: &d, costs: &costs }.to_string(),
            "count 2 (most probable 2, p = 1.000)\ndecision: unfamiliar (distance 9120 > 5210): do not act; \
             record captures of this cell and fine-tune"
        );
        // At the threshold it is familiar.
        l.familiarity = Some(Familiarity { distance: 5210, threshold: 5210 });
        assert_eq!(decide(&l, &costs, &Prior::UNIFORM).action(), Action::Act(2));
        l.familiarity = None;
        assert_eq!(decide(&l, &costs, &Prior::UNIFORM).action(), Action::Act(2));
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

    #[test]
    fn the_prior_weighs_the_scores_and_uniform_changes_nothing() {
        let l = logits(&[0, 100, 200], 0.01);
        let uniform = probabilities(&l, &Prior::UNIFORM);
        // Weights of one are the uniform prior, bit for bit.
        assert_eq!(probabilities(&l, &Prior::parse("1,1,1").unwrap()), uniform);
        assert_eq!(probabilities(&l, &Prior::new(&[1.0; 3]).unwrap()), uniform);
        // p ~ (0.09, 0.24, 0.67); a task that meets ones four times as often
        // as twos makes one the most probable.
        let p = probabilities(&l, &Prior::parse("1, 4, 1").unwrap());
        assert!(p[1] > p[2] && (p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let d = decide(&l, &CostModel::new(1.0, 0.5).unwrap(), &Prior::parse("1,4,1").unwrap());
        assert_eq!(d.most_probable, 1);
        // A zero weight rules a count out.
        let d = decide(&l, &CostModel::new(1.0, 0.5).unwrap(), &Prior::parse("1,1,0").unwrap());
        assert_eq!((d.count, d.probabilities[2]), (1, 0.0));
        assert_eq!(Prior::default(), Prior::UNIFORM);
    }

    #[test]
    fn priors_that_cannot_be_weighed_are_refused() {
        for (text, e) in [
            ("", PriorError::Syntax),
            ("1,,2", PriorError::Syntax),
            ("balanced", PriorError::Syntax),
            ("1,NaN", PriorError::Syntax),
            ("-1,2", PriorError::Syntax),
            ("0.5,1", PriorError::Syntax),
            ("2000000", PriorError::Weight),
            ("99999999999", PriorError::Weight),
            ("0,0,0", PriorError::AllZero),
            ("1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1", PriorError::TooMany),
        ] {
            assert_eq!(Prior::parse(text), Err(e), "{text:?}");
        }
        let p = Prior::parse("2, 1,1").unwrap();
        assert_eq!(p.weights(), &[2.0, 1.0, 1.0]);
        for bad in [f32::NAN, f32::INFINITY, -1.0, 2e6] {
            assert_eq!(Prior::new(&[1.0, bad]), Err(PriorError::Weight), "{bad}");
        }
        assert_eq!(p.fits(3), Ok(()));
        assert_eq!(p.fits(6), Err(PriorError::Classes { prior: 3, model: 6 }));
        assert_eq!(Prior::UNIFORM.fits(6), Ok(()));
    }
}
