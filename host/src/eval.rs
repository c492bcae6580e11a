//! Counting metrics: per-count and overall accuracy, RMSE of the count, the
//! over- and under-count rates (over-counting is the costly error), and the
//! confusion matrix as a table, a PNG and JSON.

pub mod inference;
pub mod layers;
pub mod prior;

use crate::text::draw_text;
use image::{Rgb, RgbImage};
use serde::Serialize;

/// Metrics of predicted against true counts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    pub captures: usize,
    /// Share of captures counted right (a fraction).
    pub accuracy: f64,
    /// Root mean square of (predicted - true).
    pub rmse: f64,
    /// Share of captures counted too high.
    pub over_count_rate: f64,
    /// Share of captures counted too low.
    pub under_count_rate: f64,
    /// Per true count: accuracy, or `None` where no capture has that count.
    pub per_count_accuracy: Vec<Option<f64>>,
    /// Per true count: captures.
    pub per_count_captures: Vec<usize>,
    /// `confusion[true][predicted]`.
    pub confusion: Vec<Vec<usize>>,
}

/// What a robot that follows the decision helper does: it acts on a count
/// unless the helper marks the capture unfamiliar (it does not act at all)
/// or the count uncertain (it looks again). Rates are shares of all captures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DecisionMetrics {
    pub captures: usize,
    pub over_cost: f32,
    pub min_confidence: f32,
    /// Marked unfamiliar (the blob's familiarity statistics): no count is
    /// acted on. Zero for a blob without them.
    pub unfamiliar_rate: f64,
    /// Familiar but uncertain: the arm looks again.
    pub look_again_rate: f64,
    /// Acted on with a count that is too high (the costly error).
    pub acted_over_count_rate: f64,
    /// Acted on with a count that is too low.
    pub acted_under_count_rate: f64,
    /// Right among the captures acted on.
    pub acted_accuracy: f64,
}

/// [`DecisionMetrics`] of `decided` (the count and the action,
/// `decide::Action`) against `truth`.
pub fn decision_metrics(
    truth: &[u32],
    decided: &[(u32, handcount_core::decide::Action)],
    over_cost: f32,
    min_confidence: f32,
) -> DecisionMetrics {
    use handcount_core::decide::Action;
    assert_eq!(truth.len(), decided.len(), "one decision per capture");
    let n = truth.len();
    let acted: Vec<(u32, u32)> =
        truth.iter().zip(decided).filter(|(_, d)| matches!(d.1, Action::Act(_))).map(|(&t, d)| (t, d.0)).collect();
    let unfamiliar = decided.iter().filter(|d| d.1 == Action::Unfamiliar).count();
    let frac = |k: usize, of: usize| if of == 0 { 0.0 } else { k as f64 / of as f64 };
    DecisionMetrics {
        captures: n,
        over_cost,
        min_confidence,
        unfamiliar_rate: frac(unfamiliar, n),
        look_again_rate: frac(n - acted.len() - unfamiliar, n),
        acted_over_count_rate: frac(acted.iter().filter(|(t, p)| p > t).count(), n),
        acted_under_count_rate: frac(acted.iter().filter(|(t, p)| p < t).count(), n),
        acted_accuracy: frac(acted.iter().filter(|(t, p)| p == t).count(), acted.len()),
    }
}

/// Metrics for `truth` and `pred` over counts `0..classes` (larger values are
/// folded into the last class of the matrix but scored exactly).
pub fn metrics(truth: &[u32], pred: &[u32], classes: usize) -> Metrics {
    assert_eq!(truth.len(), pred.len(), "one prediction per capture");
    let n = truth.len();
    let mut confusion = vec![vec![0usize; classes]; classes];
    let (mut right, mut over, mut under, mut sq) = (0usize, 0usize, 0usize, 0.0f64);
    for (&t, &p) in truth.iter().zip(pred) {
        confusion[(t as usize).min(classes - 1)][(p as usize).min(classes - 1)] += 1;
        right += (t == p) as usize;
        over += (p > t) as usize;
        under += (p < t) as usize;
        sq += (p as f64 - t as f64).powi(2);
    }
    let per_count_captures: Vec<usize> = confusion.iter().map(|r| r.iter().sum()).collect();
    let per_count_accuracy = confusion
        .iter()
        .enumerate()
        .map(|(c, r)| {
            let total: usize = r.iter().sum();
            (total > 0).then(|| r[c] as f64 / total as f64)
        })
        .collect();
    let frac = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
    Metrics {
        captures: n,
        accuracy: frac(right),
        rmse: if n == 0 { 0.0 } else { (sq / n as f64).sqrt() },
        over_count_rate: frac(over),
        under_count_rate: frac(under),
        per_count_accuracy,
        per_count_captures,
        confusion,
    }
}

impl Metrics {
    /// The confusion matrix and per-count accuracy as a text table.
    pub fn table(&self) -> String {
        let k = self.confusion.len();
        let mut s = String::from("true\\pred");
        for p in 0..k {
            s += &format!("{p:>7}");
        }
        s += "   accuracy\n";
        for (t, row) in self.confusion.iter().enumerate() {
            s += &format!("{t:>9}");
            for v in row {
                s += &format!("{v:>7}");
            }
            match self.per_count_accuracy[t] {
                Some(a) => s += &format!("   {:>6.1} %\n", 100.0 * a),
                None => s += "        -\n",
            }
        }
        s += &format!(
            "overall accuracy {:.2} %, RMSE {:.3}, over-count {:.2} %, under-count {:.2} % ({} captures)\n",
            100.0 * self.accuracy,
            self.rmse,
            100.0 * self.over_count_rate,
            100.0 * self.under_count_rate,
            self.captures
        );
        s
    }

    /// The confusion matrix as an image: rows true counts, columns predicted,
    /// cells shaded by the share of their row.
    pub fn confusion_image(&self, title: &str) -> RgbImage {
        let k = self.confusion.len() as u32;
        let cell = 56u32;
        let (left, top) = (70u32, 56u32);
        let mut img = RgbImage::from_pixel(left + k * cell + 20, top + k * cell + 40, Rgb([255, 255, 255]));
        draw_text(&mut img, 8, 8, title, 2, Rgb([0, 0, 0]));
        draw_text(&mut img, left, top - 18, "predicted count", 1, Rgb([60, 60, 60]));
        draw_text(&mut img, 4, top + k * cell + 16, "rows: true count", 1, Rgb([60, 60, 60]));
        for (t, row) in self.confusion.iter().enumerate() {
            let total: usize = row.iter().sum::<usize>().max(1);
            draw_text(&mut img, left - 24, top + t as u32 * cell + cell / 2 - 8, &t.to_string(), 2, Rgb([0, 0, 0]));
            for (p, &v) in row.iter().enumerate() {
                let share = v as f64 / total as f64;
                let shade = (255.0 * (1.0 - share)) as u8;
                let colour = if t == p { Rgb([shade, shade, 255]) } else { Rgb([255, shade, shade]) };
                let (x0, y0) = (left + p as u32 * cell, top + t as u32 * cell);
                for y in y0 + 1..y0 + cell {
                    for x in x0 + 1..x0 + cell {
                        img.put_pixel(x, y, colour);
                    }
                }
                let ink = if share > 0.6 { Rgb([255, 255, 255]) } else { Rgb([0, 0, 0]) };
                draw_text(&mut img, x0 + 6, y0 + cell / 2 - 4, &v.to_string(), 1, ink);
            }
        }
        for p in 0..k {
            draw_text(&mut img, left + p * cell + cell / 2 - 4, top + k * cell + 4, &p.to_string(), 1, Rgb([0, 0, 0]));
        }
        img
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_of_a_known_confusion() {
        // truth:  0 0 1 1 1 2 2 3
        // pred:   0 1 1 1 0 2 3 3   -> 5 right of 8; over: (0->1), (2->3); under: (1->0)
        let truth = [0, 0, 1, 1, 1, 2, 2, 3];
        let pred = [0, 1, 1, 1, 0, 2, 3, 3];
        let m = metrics(&truth, &pred, 4);
        assert_eq!(m.captures, 8);
        assert!((m.accuracy - 5.0 / 8.0).abs() < 1e-12);
        assert!((m.over_count_rate - 2.0 / 8.0).abs() < 1e-12);
        assert!((m.under_count_rate - 1.0 / 8.0).abs() < 1e-12);
        assert!((m.rmse - (3.0f64 / 8.0).sqrt()).abs() < 1e-12);
        assert_eq!(m.confusion, vec![vec![1, 1, 0, 0], vec![1, 2, 0, 0], vec![0, 0, 1, 1], vec![0, 0, 0, 1]]);
        assert_eq!(m.per_count_accuracy, vec![Some(0.5), Some(2.0 / 3.0), Some(0.5), Some(1.0)]);
        assert_eq!(m.per_count_captures, vec![2, 3, 2, 1]);
        let t = m.table();
        assert!(t.contains("overall accuracy 62.50 %"), "{t}");
        let img = m.confusion_image("test");
        assert!(img.width() > 4 * 56 && img.height() > 4 * 56);
    }

    #[test]
    fn absent_counts_have_no_accuracy() {
        let m = metrics(&[0, 0], &[0, 2], 3);
        assert_eq!(m.per_count_accuracy, vec![Some(0.5), None, None]);
        assert!((m.rmse - 2.0f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn decisions_split_into_look_agains_and_acted_on_errors() {
        use handcount_core::decide::Action::{Act, LookAgain, Unfamiliar};
        // truth, (count, action): one right, one over, one under, two looked
        // at again, one unfamiliar (its count not acted on).
        let truth = [1, 2, 3, 0, 4, 1];
        let decided = [(1, Act(1)), (3, Act(3)), (2, Act(2)), (2, LookAgain), (4, LookAgain), (0, Unfamiliar)];
        let d = decision_metrics(&truth, &decided, 3.0, 0.8);
        assert_eq!(d.captures, 6);
        assert!((d.unfamiliar_rate - 1.0 / 6.0).abs() < 1e-12);
        assert!((d.look_again_rate - 2.0 / 6.0).abs() < 1e-12);
        assert!((d.acted_over_count_rate - 1.0 / 6.0).abs() < 1e-12);
        assert!((d.acted_under_count_rate - 1.0 / 6.0).abs() < 1e-12);
        assert!((d.acted_accuracy - 1.0 / 3.0).abs() < 1e-12);
        // Nothing acted on: no accuracy to divide by zero for.
        assert_eq!(decision_metrics(&[1], &[(0, LookAgain)], 3.0, 0.8).acted_accuracy, 0.0);
    }
}
