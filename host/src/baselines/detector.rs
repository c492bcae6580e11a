//! The paper's detector baseline, a single-shot grid detector in the YOLO
//! manner (Redmon et al. 2016, one box per cell, one scale): CSRNet's
//! narrowed front end ([`super::density::VggFront`], stride 8), two 3x3
//! convolutions, and a 1x1 convolution to five numbers per cell of the tiled
//! image: objectness (a logit), the box centre within the cell (`tx, ty`
//! through a sigmoid) and its size against an anchor of a quarter of a view
//! (`ln(w / anchor)`, `ln(h / anchor)`).
//!
//! **Targets** ([`grid_targets`]): every object at least
//! [`crate::sim::HIDDEN_FRACTION`] visible in a view (the simulator's rule for
//! "seen") is a box there: the box of its visible pixels (`boxes.csv`),
//! moved with the view's augmentation shift. The cell holding the box's
//! centre answers for it (of two in one cell, the larger). **Loss**: binary
//! cross-entropy on objectness over all cells (empty cells weighted 0.5),
//! squared error on the centre (weight 5) and size of the cells that hold a
//! box (YOLO v1's weights), summed over cells, mean per capture.
//!
//! **Counting**: in each view, the cells whose objectness passes
//! `score_threshold` give boxes; greedy non-maximum suppression (IoU above
//! `nms_iou` drops the lower-scored box) leaves one per object; a view's count
//! is its boxes. The four views make one count as the density map's do
//! ([`super::density::Combine`]: the largest view's, or all views' boxes over
//! the mean number of views an object shows in). Box quality is the average
//! precision at IoU 0.5 ([`average_precision`]).

use super::density::{Combine, VggFront, combine, conv3};
use crate::dataset::Dataset;
use crate::train::data::Shifts;
use burn::config::Config;
use burn::module::Module;
use burn::nn::Relu;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::prelude::*;
use burn::tensor::activation::{log_sigmoid, sigmoid};
use handcount_core::View;

/// Input pixels per grid cell along each side.
pub const STRIDE: usize = 8;
/// Numbers per cell: objectness, `tx`, `ty`, `tw`, `th`.
pub const CHANNELS: usize = 5;
const NO_OBJECT_WEIGHT: f32 = 0.5;
const COORD_WEIGHT: f32 = 5.0;

#[derive(Config, Debug)]
pub struct DetectorConfig {
    /// Largest count a capture is given.
    pub max_count: usize,
    #[config(default = 64)]
    pub view_size: usize,
    #[config(default = "[8, 16, 32]")]
    pub front: [usize; 3],
    /// Channels of the two 3x3 convolutions after the front end.
    #[config(default = "[32, 32]")]
    pub neck: [usize; 2],
    /// Objectness (after the sigmoid) a cell needs to give a box.
    #[config(default = 0.5)]
    pub score_threshold: f32,
    /// Non-maximum suppression: a box overlapping a better one by more than
    /// this IoU is dropped.
    #[config(default = 0.5)]
    pub nms_iou: f32,
    /// The mean number of views an object shows in (at least a quarter
    /// visible), measured on the run's held-out captures ([`Combine::MassOverViews`]).
    #[config(default = 1.0)]
    pub views_per_object: f32,
}

impl DetectorConfig {
    /// The anchor's side: a quarter of a view.
    pub fn anchor(&self) -> f32 {
        self.view_size as f32 / 4.0
    }

    pub fn init(&self, device: &Device) -> Detector {
        let mut out = Conv2dConfig::new([self.neck[1], CHANNELS], [1, 1]).init(device);
        // Objectness starts at the prior of a rare object (RetinaNet's
        // initialisation): 1 % a cell, so the empty cells' loss does not
        // swamp the first steps and no view starts full of boxes.
        let mut bias = vec![0.0f32; CHANNELS];
        bias[0] = -(0.99f32 / 0.01).ln();
        out.bias = Some(burn::module::Param::from_tensor(Tensor::from_data(TensorData::new(bias, [CHANNELS]), device)));
        Detector {
            front: VggFront::new(self.front, device),
            neck: vec![conv3(self.front[2], self.neck[0], 1, device), conv3(self.neck[0], self.neck[1], 1, device)],
            out,
            relu: Relu::new(),
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass of a tiled input.
    pub fn macs(&self) -> u64 {
        let g = 2 * self.view_size / STRIDE;
        let neck = 9 * (self.front[2] * self.neck[0] + self.neck[0] * self.neck[1]) + self.neck[1] * CHANNELS;
        VggFront::macs(self.front, 2 * self.view_size) + (g * g * neck) as u64
    }
}

#[derive(Module, Debug)]
pub struct Detector {
    pub front: VggFront,
    pub neck: Vec<Conv2d>,
    pub out: Conv2d,
    relu: Relu,
    #[module(skip)]
    pub config: DetectorConfig,
}

/// A detected box in its view's pixels, `[x0, y0, x1, y1]`, with its score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    pub view: View,
    pub bbox: [f32; 4],
    pub score: f32,
}

impl Detector {
    /// The grid `[B, 5, 2S / 8, 2S / 8]` of tiled inputs `[B, 3, 2S, 2S]` (raw: no sigmoid).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = self.front.forward(x);
        for conv in &self.neck {
            x = self.relu.forward(conv.forward(x));
        }
        self.out.forward(x)
    }

    /// Each capture's boxes after non-maximum suppression, per view.
    pub fn detect(&self, grid: Tensor<4>) -> Vec<Vec<Detection>> {
        let [b, _, g, _] = grid.dims();
        let values: Vec<f32> = grid.into_data().iter::<f32>().collect();
        (0..b).map(|k| decode(&values[k * CHANNELS * g * g..(k + 1) * CHANNELS * g * g], g, &self.config)).collect()
    }

    /// Each capture's count from its boxes, by `rule`.
    pub fn counts_of(&self, detections: &[Vec<Detection>], rule: Combine) -> Vec<u32> {
        detections
            .iter()
            .map(|d| {
                let mut per_view = [0.0f32; 4];
                d.iter().for_each(|det| per_view[det.view.index()] += 1.0);
                combine(&per_view, rule, self.config.views_per_object, self.config.max_count)
            })
            .collect()
    }
}

/// The boxes of one capture's raw grid (`CHANNELS x g x g` values), per view
/// thresholded and suppressed.
fn decode(cells: &[f32], g: usize, config: &DetectorConfig) -> Vec<Detection> {
    let plane = g * g;
    let at = |c: usize, y: usize, x: usize| cells[c * plane + y * g + x];
    let s = |v: f32| 1.0 / (1.0 + (-v).exp());
    let (half, side, anchor) = (g / 2, config.view_size as f32, config.anchor());
    let mut out = Vec::new();
    for v in View::ALL {
        let (tc, tr) = v.tile();
        let mut boxes = Vec::new();
        for y in tr * half..(tr + 1) * half {
            for x in tc * half..(tc + 1) * half {
                let score = s(at(0, y, x));
                if score < config.score_threshold {
                    continue;
                }
                let cx = (x as f32 + s(at(1, y, x))) * STRIDE as f32 - tc as f32 * side;
                let cy = (y as f32 + s(at(2, y, x))) * STRIDE as f32 - tr as f32 * side;
                let (w, h) = (anchor * at(3, y, x).clamp(-8.0, 8.0).exp(), anchor * at(4, y, x).clamp(-8.0, 8.0).exp());
                boxes.push(Detection {
                    view: v,
                    bbox: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
                    score,
                });
            }
        }
        out.extend(non_maximum_suppression(boxes, config.nms_iou));
    }
    out
}

/// Intersection over union of two boxes `[x0, y0, x1, y1]` (continuous corners).
pub fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: [f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// Greedy non-maximum suppression: best score first, each box dropped when
/// it overlaps a kept one by more than `threshold`.
pub fn non_maximum_suppression(mut boxes: Vec<Detection>, threshold: f32) -> Vec<Detection> {
    boxes.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for b in boxes {
        if kept.iter().all(|k| iou(k.bbox, b.bbox) <= threshold) {
            kept.push(b);
        }
    }
    kept
}

/// A mark's visible box as continuous corners (`[x0, y0, x1 + 1, y1 + 1]`
/// of the inclusive pixel box), when the object counts as seen.
fn seen_box(mark: &crate::dataset::ObjectMark) -> Option<[f32; 4]> {
    let [x0, y0, x1, y1] = mark.bbox?;
    (mark.visible >= crate::sim::HIDDEN_FRACTION).then_some([x0, y0, x1 + 1.0, y1 + 1.0])
}

/// Per capture of `samples`, per view, the boxes of the objects seen there.
pub fn ground_truth(set: &Dataset, samples: &[usize]) -> Option<Vec<[Vec<[f32; 4]>; 4]>> {
    let objects = set.objects.as_ref()?;
    Some(samples.iter().map(|&i| objects[i].each_ref().map(|v| v.iter().filter_map(seen_box).collect())).collect())
}

/// The detector's training grid `[B, 5, G, G]` for tiled `samples` shifted by
/// `shifts` (objectness 1 where a seen object's box centre falls, its centre
/// offset in the cell and its log size against the anchor); `None` without
/// object marks.
pub fn grid_targets(set: &Dataset, samples: &[usize], shifts: &[Shifts]) -> Option<TensorData> {
    let truth = ground_truth(set, samples)?;
    let s = set.size as usize;
    let g = (2 * s).div_ceil(STRIDE);
    let anchor = s as f32 / 4.0;
    let plane = g * g;
    let mut out = vec![0.0f32; samples.len() * CHANNELS * plane];
    for (k, (views, shift)) in truth.iter().zip(shifts).enumerate() {
        let cells = &mut out[k * CHANNELS * plane..(k + 1) * CHANNELS * plane];
        // Larger boxes last, so that of two centres in one cell the larger stays.
        for v in View::ALL {
            let (tc, tr) = v.tile();
            let (dx, dy) = shift[v.index()];
            let mut boxes = views[v.index()].clone();
            boxes.sort_by(|a, b| ((a[2] - a[0]) * (a[3] - a[1])).total_cmp(&((b[2] - b[0]) * (b[3] - b[1]))));
            for [x0, y0, x1, y1] in boxes {
                let (cx, cy) = ((x0 + x1) / 2.0 + dx as f32, (y0 + y1) / 2.0 + dy as f32);
                if !(0.0..s as f32).contains(&cx) || !(0.0..s as f32).contains(&cy) {
                    continue;
                }
                let (gx, gy) = ((tc * s) as f32 + cx, (tr * s) as f32 + cy);
                let (col, row) = ((gx / STRIDE as f32) as usize, (gy / STRIDE as f32) as usize);
                if col >= g || row >= g {
                    continue;
                }
                let cell = row * g + col;
                cells[cell] = 1.0;
                cells[plane + cell] = gx / STRIDE as f32 - col as f32;
                cells[2 * plane + cell] = gy / STRIDE as f32 - row as f32;
                cells[3 * plane + cell] = ((x1 - x0).max(1.0) / anchor).ln();
                cells[4 * plane + cell] = ((y1 - y0).max(1.0) / anchor).ln();
            }
        }
    }
    Some(TensorData::new(out, [samples.len(), CHANNELS, g, g]))
}

/// YOLO v1's loss on raw grids against [`grid_targets`], mean per capture.
pub fn detection_loss(grid: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    let rows = grid.dims()[0] as f32;
    let logit = grid.clone().narrow(1, 0, 1);
    let object = target.clone().narrow(1, 0, 1);
    let empty = object.clone().neg() + 1.0;
    let bce = -(object.clone() * log_sigmoid(logit.clone()) + empty * log_sigmoid(logit.neg()) * NO_OBJECT_WEIGHT);
    let centre = (sigmoid(grid.clone().narrow(1, 1, 2)) - target.clone().narrow(1, 1, 2)).powi_scalar(2);
    let size = (grid.narrow(1, 3, 2) - target.narrow(1, 3, 2)).powi_scalar(2);
    let boxes = (centre * COORD_WEIGHT + size) * object;
    (bce.sum() + boxes.sum()) / rows
}

/// Average precision of `detections` (score, whether it matched a true box)
/// against `truths` true boxes: the area under the precision-recall curve
/// with precision made non-increasing (all-point interpolation, PASCAL VOC
/// 2010 on); 0 when there is nothing to find.
pub fn average_precision(detections: &mut [(f32, bool)], truths: usize) -> f64 {
    if truths == 0 {
        return 0.0;
    }
    detections.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut points) = (0usize, Vec::with_capacity(detections.len()));
    for (k, &(_, hit)) in detections.iter().enumerate() {
        tp += hit as usize;
        points.push((tp as f64 / truths as f64, tp as f64 / (k + 1) as f64));
    }
    // Precision envelope from the right.
    for k in (0..points.len().saturating_sub(1)).rev() {
        points[k].1 = points[k].1.max(points[k + 1].1);
    }
    let mut ap = 0.0;
    let mut recall = 0.0;
    for (r, p) in points {
        ap += (r - recall) * p;
        recall = r;
    }
    ap
}

/// Each detection of one view matched to the true boxes (best score first,
/// each true box once, IoU at least 0.5): (score, matched).
pub fn match_detections(detections: &[Detection], truths: &[[f32; 4]]) -> Vec<(f32, bool)> {
    let mut order: Vec<&Detection> = detections.iter().collect();
    order.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut taken = vec![false; truths.len()];
    order
        .into_iter()
        .map(|d| {
            let best = (0..truths.len())
                .filter(|&t| !taken[t])
                .map(|t| (t, iou(d.bbox, truths[t])))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((t, overlap)) if overlap >= 0.5 => {
                    taken[t] = true;
                    (d.score, true)
                }
                _ => (d.score, false),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(view: View, bbox: [f32; 4], score: f32) -> Detection {
        Detection { view, bbox, score }
    }

    #[test]
    fn nms_keeps_the_best_of_overlapping_boxes_and_both_of_apart_ones() {
        let v = View::Back;
        let boxes = vec![
            det(v, [0.0, 0.0, 10.0, 10.0], 0.6),
            det(v, [1.0, 1.0, 11.0, 11.0], 0.9),
            det(v, [20.0, 20.0, 30.0, 30.0], 0.7),
        ];
        let kept = non_maximum_suppression(boxes, 0.5);
        assert_eq!(kept.iter().map(|d| d.score).collect::<Vec<_>>(), vec![0.9, 0.7]);
        assert!((iou([0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0]) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(iou([0.0, 0.0, 1.0, 1.0], [2.0, 2.0, 3.0, 3.0]), 0.0);
    }

    #[test]
    fn average_precision_of_perfect_mixed_and_empty_detections() {
        assert_eq!(average_precision(&mut [(0.9, true), (0.8, true)], 2), 1.0);
        // Hit, miss, hit of 2 truths: recall 0.5 at precision 1, then 1.0 at 2/3.
        let ap = average_precision(&mut [(0.9, true), (0.8, false), (0.7, true)], 2);
        assert!((ap - (0.5 + 0.5 * 2.0 / 3.0)).abs() < 1e-9, "{ap}");
        assert_eq!(average_precision(&mut [(0.9, false)], 0), 0.0);
        assert_eq!(average_precision(&mut [], 3), 0.0);
        let matched = match_detections(
            &[det(View::Back, [0.0, 0.0, 10.0, 10.0], 0.8), det(View::Back, [0.0, 0.0, 10.0, 10.0], 0.9)],
            &[[0.0, 0.0, 10.0, 10.0]],
        );
        assert_eq!(matched, vec![(0.9, true), (0.8, false)], "each true box matches once, best score first");
    }

    #[test]
    fn a_target_box_decodes_back_to_itself_and_counts_one() {
        // One 64 px capture, one object seen in the left view (tile 0, 1).
        let mark =
            crate::dataset::ObjectMark { centre: [20.0, 30.0], visible: 0.8, bbox: Some([14.0, 22.0, 25.0, 37.0]) };
        let hidden = crate::dataset::ObjectMark { visible: 0.1, ..mark };
        let set = Dataset {
            root: "mem".into(),
            size: 64,
            rows: vec![crate::dataset::LabelRow { line: 2, capture: "c".into(), count: Some(1), shape: None }],
            pixels: vec![Default::default()],
            objects: Some(vec![[vec![hidden], vec![], vec![mark], vec![]]]),
            ..Dataset::default()
        };
        let t = grid_targets(&set, &[0], &[[(0, 0), (0, 0), (2, -1), (0, 0)]]).unwrap();
        let cells: Vec<f32> = t.iter::<f32>().collect();
        let (g, plane) = (16, 256);
        assert_eq!(cells[..plane].iter().filter(|&&c| c == 1.0).count(), 1, "only the seen object is a box");
        // The box, moved by (2, -1), as the raw grid a perfect detector would give.
        let cell = cells[..plane].iter().position(|&c| c == 1.0).unwrap();
        let (row, col) = (cell / g, cell % g);
        let logit = |p: f32| (p / (1.0 - p)).ln();
        let mut raw = vec![-10.0f32; CHANNELS * plane];
        raw[cell] = 10.0;
        raw[plane + cell] = logit(cells[plane + cell]);
        raw[2 * plane + cell] = logit(cells[2 * plane + cell]);
        raw[3 * plane + cell] = cells[3 * plane + cell];
        raw[4 * plane + cell] = cells[4 * plane + cell];
        let config = DetectorConfig::new(5);
        let found = decode(&raw, g, &config);
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].view, View::Left);
        assert_eq!((row / 8, col / 8), (1, 0), "the left view's tile");
        let want = [16.0, 21.0, 28.0, 37.0];
        for (a, b) in found[0].bbox.iter().zip(want) {
            assert!((a - b).abs() < 1e-3, "{:?} against {want:?}", found[0].bbox);
        }
        let detector = config.init(&Device::flex());
        assert_eq!(detector.counts_of(&[found], Combine::MaxOverViews), vec![1]);
    }

    #[test]
    fn the_detection_loss_is_near_zero_for_a_perfect_grid_and_counts_each_part() {
        let device = Device::flex();
        let (g, plane) = (4, 16);
        // One box in cell 5: centre (0.25, 0.75) in the cell, sizes ln 2 and 0.
        let mut target = vec![0.0f32; CHANNELS * plane];
        target[5] = 1.0;
        target[plane + 5] = 0.25;
        target[2 * plane + 5] = 0.75;
        target[3 * plane + 5] = 2f32.ln();
        let logit = |p: f32| (p / (1.0 - p)).ln();
        let mut perfect = vec![-30.0f32; CHANNELS * plane];
        perfect[5] = 30.0;
        perfect[plane + 5] = logit(0.25);
        perfect[2 * plane + 5] = logit(0.75);
        perfect[3 * plane + 5] = 2f32.ln();
        perfect[4 * plane + 5] = 0.0;
        let t = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [1, CHANNELS, g, g]), &device);
        let value = |grid: Vec<f32>| detection_loss(t(grid), t(target.clone())).into_scalar::<f32>();
        assert!(value(perfect.clone()) < 1e-4, "{}", value(perfect.clone()));
        // The size off by 1 in the box's cell: the squared error, weight 1.
        let mut wide = perfect.clone();
        wide[4 * plane + 5] = 1.0;
        assert!((value(wide) - 1.0).abs() < 1e-3);
        // A confident box in an empty cell: its cross-entropy (30) at the empty cells' weight 0.5.
        let mut ghost = perfect.clone();
        ghost[0] = 30.0;
        assert!((value(ghost) - 15.0).abs() < 1e-2);
        // Sizes of empty cells are free.
        let mut free = perfect;
        free[3 * plane] = 5.0;
        assert!(value(free) < 1e-4);
    }
}
