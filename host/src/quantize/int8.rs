//! Post-training static quantization of a folded network, following the
//! numeric contract written in `handcount_core::quant`: int8 weights symmetric
//! per output channel, int8 activations per tensor with a zero point from the
//! range seen on calibration captures, int32 biases, fixed-point multipliers.
//! The result, [`QuantNet`] ([`super::net`]), is what the blob holds, layer
//! by layer in the blob's execution order.

use super::QuantizeError;
use super::float::{FloatLayer, FloatNet, Map, Trace, tiled_input};
use super::graph::{Graph, LayerShape, Source};
use super::net::{Kind, QuantLayer, QuantNet};

/// The input quantization fixed by the contract: `q = v - 128` for an 8-bit
/// value `v`, scale `1 / 63.75` (`STD * 255`), zero point 0. Training
/// normalises to `(v - 127.5) / 63.75`; the half-step offset is folded into
/// the stem's bias (exact except where a tap falls in the zero padding).
pub const INPUT_SCALE: f32 = 1.0 / 63.75;

/// Logits are i32 at a scale that maps the largest calibration logit to 2^20.
const LOGIT_RANGE: f32 = (1 << 20) as f32;

/// `M` as `(m, n)` with `m` in `2^30..2^31` and `n` in `1..=62`; multipliers
/// too small for `n <= 62` become 0 (they would round every input to 0).
pub fn quantize_multiplier(real: f64) -> Result<(i32, u8), QuantizeError> {
    if !(real.is_finite() && real >= 0.0) {
        return Err(QuantizeError::BadMultiplier(real));
    }
    if real == 0.0 {
        return Ok((0, 1));
    }
    let mut n = 30 - real.log2().floor() as i64;
    let mut m = (real * 2f64.powi(n as i32)).round() as i64;
    if m >= 1 << 31 {
        m /= 2;
        n -= 1;
    }
    if m < 1 << 30 {
        m *= 2;
        n += 1;
    }
    if n > 62 {
        return Ok((0, 1));
    }
    if n < 1 {
        return Err(QuantizeError::MultiplierTooLarge(real));
    }
    Ok((m as i32, n as u8))
}

/// How [`QuantNet::quantize`] calibrates.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    /// Captures to calibrate on (spread evenly over the dataset by
    /// [`super::export`]).
    pub captures: usize,
    /// Each activation range is this quantile (0..=1) of the per-capture
    /// extremes: 1 takes the widest range seen, a little less ignores the
    /// rare capture whose outlier would cost every other one resolution.
    pub quantile: f64,
    /// Narrow each range to the one with the least mean-square error.
    pub least_squares: bool,
    /// Sweeps of empirical bias correction through the int8 pipeline (0:
    /// only the analytic correction of the weights' rounding).
    pub bias_passes: usize,
    /// Cross-layer range equalization strength, 0..=1 (0: none;
    /// [`FloatNet::equalize`]).
    pub equalize: f32,
    /// Share of the calibration set's captures the familiarity threshold
    /// leaves beyond it (flagged unfamiliar). 1 %: chosen on decide seeds
    /// (docs/lab/familiarity.md) for the pooled features' weighted distance,
    /// which at 1 % flags 1.0-1.2 % of the simulator's seed 13 (the goal: at
    /// most 2 %) and nearly every wrong count of the second look.
    pub unfamiliar_share: f64,
    /// Folds of the familiarity threshold: 1 takes it on the distances of
    /// the captures the statistics were fitted on; k > 1 on each capture's
    /// distance from statistics fitted on the other k - 1 folds (out of
    /// fold), which read larger on a small set (docs/lab/familiarity.md).
    pub familiarity_folds: usize,
}

impl Default for Calibration {
    fn default() -> Calibration {
        Calibration {
            captures: 256,
            quantile: 1.0,
            least_squares: true,
            bias_passes: 1,
            equalize: 0.5,
            unfamiliar_share: 0.01,
            familiarity_folds: 1,
        }
    }
}

/// Range of one activation tensor as calibration saw it.
#[derive(Clone, Copy, Debug)]
struct Range {
    lo: f32,
    hi: f32,
}

impl Range {
    fn of(values: &[f32]) -> Range {
        values.iter().fold(Range { lo: 0.0, hi: 0.0 }, |r, &v| Range { lo: r.lo.min(v), hi: r.hi.max(v) })
    }
    /// Scale and zero point covering the range (which always holds 0).
    fn params(self) -> (f32, i32) {
        let span = (self.hi - self.lo).max(1e-6);
        let scale = span / 255.0;
        let zp = (-128.0 - self.lo / scale).round().clamp(-128.0, 127.0) as i32;
        (scale, zp)
    }
}

impl Range {
    /// The range inside `self` whose quantization error (rounding inside,
    /// clipping outside) over `values` has the least mean square: both ends
    /// scaled by one factor in 0.3..=1, searched on a histogram. A ReLU
    /// tensor's long tail otherwise spends most of its 256 steps on values
    /// that hardly occur.
    fn least_squares(self, values: &mut dyn Iterator<Item = f32>) -> Range {
        const BINS: usize = 4096;
        let span = (self.hi - self.lo).max(1e-12);
        let mut hist = vec![0u64; BINS];
        for v in values {
            let b = ((v - self.lo) / span * BINS as f32).floor().clamp(0.0, (BINS - 1) as f32) as usize;
            hist[b] += 1;
        }
        let centre = |b: usize| self.lo + (b as f32 + 0.5) / BINS as f32 * span;
        let error = |r: Range| -> f64 {
            let (scale, zp) = r.params();
            hist.iter()
                .enumerate()
                .filter(|(_, n)| **n > 0)
                .map(|(b, &n)| {
                    let v = centre(b);
                    let q = ((v / scale).round() + zp as f32).clamp(-128.0, 127.0);
                    let back = (q - zp as f32) * scale;
                    n as f64 * ((back - v) as f64).powi(2)
                })
                .sum()
        };
        (30..=100)
            .map(|k| {
                let f = k as f32 / 100.0;
                Range { lo: self.lo * f, hi: self.hi * f }
            })
            .min_by(|a, b| error(*a).total_cmp(&error(*b)))
            .unwrap_or(self)
    }
}

/// The `q` quantile of the per-capture lows (from below) and highs of one
/// tensor.
fn quantile(all: &[Range], q: f64) -> Range {
    let mut lo: Vec<f32> = all.iter().map(|r| r.lo).collect();
    let mut hi: Vec<f32> = all.iter().map(|r| r.hi).collect();
    lo.sort_by(|a, b| b.total_cmp(a));
    hi.sort_by(|a, b| a.total_cmp(b));
    let k = ((q.clamp(0.0, 1.0) * (all.len() - 1) as f64).round() as usize).min(all.len() - 1);
    Range { lo: lo[k], hi: hi[k] }
}

/// Per-channel sums of a channels-innermost tensor and its pixel count.
fn channel_sums(v: &[f32], c: usize) -> (Vec<f64>, f64) {
    let mut s = vec![0.0f64; c];
    for px in v.chunks_exact(c) {
        for (a, &b) in s.iter_mut().zip(px) {
            *a += b as f64;
        }
    }
    (s, (v.len() / c) as f64)
}

/// Per-channel mean over `tensors` (channels innermost, `c` channels).
fn channel_means<'a>(tensors: impl Iterator<Item = &'a [f32]>, c: usize) -> Vec<f64> {
    let (mut sum, mut n) = (vec![0.0f64; c], 0.0);
    for t in tensors {
        let (s, k) = channel_sums(t, c);
        sum.iter_mut().zip(&s).for_each(|(a, b)| *a += b);
        n += k;
    }
    sum.iter().map(|s| s / n.max(1.0)).collect()
}

/// One tensor's per-channel statistics over several forward passes.
struct ChannelStats {
    sum: Vec<f64>,
    /// Values above zero (that a ReLU let through).
    above: Vec<f64>,
    /// Values per channel.
    n: f64,
}

/// Per-channel largest magnitudes of every tensor of the float traces, in
/// [`Graph`] order.
fn channel_maxima(graph: &Graph, traces: &[Trace]) -> Vec<Vec<f32>> {
    graph
        .tensors
        .iter()
        .enumerate()
        .map(|(j, info)| {
            let mut m = vec![0.0f32; info.channels];
            for t in traces {
                for px in t.tensors[j].chunks_exact(info.channels) {
                    m.iter_mut().zip(px).for_each(|(m, v)| *m = m.max(v.abs()));
                }
            }
            m
        })
        .collect()
}

/// Per-channel means of every tensor of the float traces, in [`Graph`] order.
fn traced_means(graph: &Graph, traces: &[Trace]) -> Vec<Vec<f64>> {
    graph
        .tensors
        .iter()
        .enumerate()
        .map(|(j, info)| channel_means(traces.iter().map(|t| t.tensors[j].as_slice()), info.channels))
        .collect()
}

/// Bias correction (Nagel et al. 2019, "Data-free quantization"): rounding
/// the weights moves each output channel's mean by `sum (w_q - w) * E[x]`;
/// taking that off the bias removes the systematic part of the weight error.
/// `x_mean` is the layer input's per-channel mean (taps cycle through
/// channels, channels innermost). The zero padding at borders is ignored.
fn corrected_bias(w: &[f32], b: &[f32], scales: &[f32], q: &[i8], x_mean: &[f64]) -> Vec<f32> {
    let per = w.len() / b.len();
    b.iter()
        .enumerate()
        .map(|(co, &bias)| {
            let shift: f64 = (0..per)
                .map(|t| {
                    let i = co * per + t;
                    (q[i] as f64 * scales[co] as f64 - w[i] as f64) * x_mean[t % x_mean.len()]
                })
                .sum();
            (bias as f64 - shift) as f32
        })
        .collect()
}

/// What the int8 input's half-step offset (`q = v - 128` against training's
/// `v - 127.5`) moves each of the stem's output channels by: the part of
/// the int8 stem's bias that is not the float one.
pub(crate) fn input_offset(stem: &FloatLayer) -> Vec<f32> {
    let taps = stem.k * stem.k * stem.c_in;
    (0..stem.c_out).map(|co| 0.5 * INPUT_SCALE * stem.weights[co * taps..(co + 1) * taps].iter().sum::<f32>()).collect()
}

/// Symmetric per-channel weights: scales and int8 values.
pub(crate) fn quantize_weights(w: &[f32], c_out: usize) -> (Vec<f32>, Vec<i8>) {
    let per = w.len() / c_out;
    let mut scales = Vec::with_capacity(c_out);
    let mut q = Vec::with_capacity(w.len());
    for c in 0..c_out {
        let row = &w[c * per..(c + 1) * per];
        let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let s = if max > 0.0 { max / 127.0 } else { 1.0 };
        scales.push(s);
        q.extend(row.iter().map(|v| (v / s).round().clamp(-127.0, 127.0) as i8));
    }
    (scales, q)
}

fn quantize_bias(b: &[f32], acc_scales: &[f32]) -> Vec<i32> {
    const LIMIT: f64 = ((1 << 30) - 1) as f64;
    b.iter().zip(acc_scales).map(|(b, s)| (*b as f64 / *s as f64).round().clamp(-LIMIT, LIMIT) as i32).collect()
}

fn multipliers(real: impl Iterator<Item = f64>) -> Result<Vec<(i32, u8)>, QuantizeError> {
    real.map(quantize_multiplier).collect()
}

/// Quantize a weighted layer reading a tensor at `(s_in, zp_in)` and writing
/// `(s_out, zp_out)`; returns the layer and its accumulator scales.
fn weighted(
    kind: Kind,
    (k, stride, c_in, c_out): (usize, usize, usize, usize),
    (w, b): (&[f32], &[f32]),
    (s_in, zp_in): (f32, i32),
    (s_out, zp_out): (f32, i32),
    relu: bool,
    x_mean: &[f64],
) -> Result<(QuantLayer, Vec<f32>), QuantizeError> {
    let (ws, weights) = quantize_weights(w, c_out);
    let acc: Vec<f32> = ws.iter().map(|w| s_in * w).collect();
    let bias = quantize_bias(&corrected_bias(w, b, &ws, &weights, x_mean), &acc);
    let requant = multipliers(acc.iter().map(|a| *a as f64 / s_out as f64))?;
    let layer = QuantLayer {
        kind,
        relu,
        projection: false,
        k,
        stride,
        c_in,
        c_out,
        zp_in,
        zp_out,
        scale_out: s_out,
        weights,
        bias,
        requant,
    };
    Ok((layer, acc))
}

/// [`weighted`] for a folded layer.
fn weighted_layer(
    l: &FloatLayer,
    input: (f32, i32),
    output: (f32, i32),
    x_mean: &[f64],
) -> Result<(QuantLayer, Vec<f32>), QuantizeError> {
    let (layer, acc) =
        weighted(l.kind, (l.k, l.stride, l.c_in, l.c_out), (&l.weights, &l.bias), input, output, l.relu, x_mean)?;
    Ok((QuantLayer { projection: l.projection, ..layer }, acc))
}

impl QuantNet {
    /// Calibrate on `calibration` (each four RGB8 views of side `view_side`)
    /// as `options` say, and quantize. Also returns the bias correction's
    /// largest remaining mean offset (in output steps) before each sweep and
    /// after the last.
    pub fn quantize(
        net: &FloatNet,
        calibration: &[[Vec<u8>; 4]],
        view_side: usize,
        options: &Calibration,
    ) -> Result<(QuantNet, Vec<f64>), QuantizeError> {
        if calibration.is_empty() {
            return Err(QuantizeError::NoCalibration);
        }
        use rayon::prelude::*;
        let equalized;
        let net = if options.equalize > 0.0 {
            equalized = QuantNet::equalized(net, calibration, view_side, options.equalize);
            &equalized
        } else {
            net
        };
        let graph = net.graph(view_side);
        graph.check().map_err(QuantizeError::Mismatch)?;
        let inputs: Vec<Map> = calibration.par_iter().map(|views| tiled_input(views, view_side)).collect();
        let traces: Vec<Trace> = inputs.par_iter().map(|x| net.trace(x)).collect();
        let logits = graph.logits();
        let mut ranges: Vec<Range> = (0..graph.tensors.len())
            .map(|t| quantile(&traces.iter().map(|tr| Range::of(&tr.tensors[t])).collect::<Vec<_>>(), options.quantile))
            .collect();
        let float_means = traced_means(&graph, &traces);
        if options.least_squares {
            // Not z' (a unit vector, symmetric) nor the logits (i32).
            for (t, r) in ranges.iter_mut().enumerate() {
                if !graph.tensors[t].z_prime && t != logits {
                    *r = r.least_squares(&mut traces.iter().flat_map(|tr| tr.tensors[t].iter().copied()));
                }
            }
        }
        // The int8 input is the normalised one less the half step.
        let offset = 0.5 * INPUT_SCALE;
        let mut input_means = channel_means(inputs.iter().map(|m| m.data.as_slice()), net.input_channels());
        input_means.iter_mut().for_each(|m| *m -= offset as f64);
        drop((inputs, traces));

        // Each tensor's (scale, zero point): z' is a unit vector (symmetric,
        // zero point 0, scale from its largest component); the logits are
        // i32 at a scale that maps the largest calibration logit to 2^20.
        let mut params: Vec<(f32, i32)> = (0..graph.tensors.len())
            .map(|t| {
                let r = ranges[t];
                if graph.tensors[t].z_prime {
                    ((r.lo.abs().max(r.hi) / 127.0).clamp(1e-6, 1.0), 0)
                } else if t == logits {
                    (r.lo.abs().max(r.hi).max(1e-3) / LOGIT_RANGE, 0)
                } else {
                    r.params()
                }
            })
            .collect();
        // A flatten moves no value: its vector keeps the map's (scale, zero point).
        for (i, step) in graph.steps.iter().enumerate() {
            if let (Kind::Flatten, Source::Tensor(t), Some(w)) = (net.layers[i].kind, step.reads, step.writes) {
                params[w] = params[t];
            }
        }
        let input_of = |i: usize| match graph.steps[i].reads {
            Source::Input => ((INPUT_SCALE, 0), &input_means),
            Source::Tensor(t) => (params[t], &float_means[t]),
        };
        let written = |i: usize| graph.steps[i].writes.map(|t| params[t]);
        let mut layers = Vec::with_capacity(net.layers.len());
        // Each layer's accumulator scales (none for the pool): a shortcut's
        // multipliers rescale its accumulator to its adder's, set below.
        let mut acc_scales: Vec<Vec<f32>> = Vec::with_capacity(net.layers.len());
        for (i, l) in net.layers.iter().enumerate() {
            let (input, x_mean) = input_of(i);
            let mismatch = || QuantizeError::Mismatch(format!("layer {i} ({:?}) is not wired as a network", l.kind));
            let (layer, acc) = match l.kind {
                Kind::Conv | Kind::Dense => {
                    let output = written(i).ok_or_else(mismatch)?;
                    if graph.steps[i].reads == Source::Input {
                        // The stem, with the input's half-step offset folded into its bias.
                        let mut stem = l.clone();
                        stem.bias.iter_mut().zip(input_offset(l)).for_each(|(b, o)| *b += o);
                        weighted_layer(&stem, input, output, x_mean)?
                    } else {
                        weighted_layer(l, input, output, x_mean)?
                    }
                }
                Kind::Shortcut => {
                    let adder = graph.steps[i].added_by.ok_or_else(mismatch)?;
                    let out = written(adder).ok_or_else(mismatch)?;
                    let (ws, weights) = quantize_weights(&l.weights, l.c_out);
                    let acc_sc: Vec<f32> = ws.iter().map(|w| input.0 * w).collect();
                    let sc_bias = corrected_bias(&l.weights, &l.bias, &ws, &weights, x_mean);
                    let layer = QuantLayer {
                        kind: Kind::Shortcut,
                        relu: false,
                        projection: false,
                        k: l.k,
                        stride: l.stride,
                        c_in: l.c_in,
                        c_out: l.c_out,
                        zp_in: input.1,
                        zp_out: 0,
                        scale_out: out.0,
                        weights,
                        bias: quantize_bias(&sc_bias, &acc_sc),
                        requant: vec![],
                    };
                    (layer, acc_sc)
                }
                // Layers without weights: the flatten keeps its map's grid;
                // the pool's M = s_in / (s_out * positions).
                Kind::Flatten | Kind::GlobalAveragePool => {
                    let (out, requant) = if l.kind == Kind::Flatten {
                        (input, vec![])
                    } else {
                        let pooled = written(i).ok_or_else(mismatch)?;
                        let side = graph.input_side(i, 2 * view_side);
                        let m = input.0 as f64 / (pooled.0 as f64 * (side * side) as f64);
                        (pooled, vec![quantize_multiplier(m)?; l.c_out])
                    };
                    let layer = QuantLayer {
                        kind: l.kind,
                        relu: false,
                        projection: false,
                        k: 1,
                        stride: 1,
                        c_in: l.c_in,
                        c_out: l.c_out,
                        zp_in: input.1,
                        zp_out: out.1,
                        scale_out: out.0,
                        weights: vec![],
                        bias: vec![],
                        requant,
                    };
                    (layer, vec![])
                }
            };
            layers.push(layer);
            acc_scales.push(acc);
        }
        // A shortcut's accumulator, rescaled to the accumulator scale of the
        // convolution that adds it (the blob's wiring: two layers on).
        for (i, step) in graph.steps.iter().enumerate() {
            if let (Kind::Shortcut, Some(adder)) = (layers[i].kind, step.added_by) {
                let (sc, main) = (&acc_scales[i], &acc_scales[adder]);
                layers[i].requant = multipliers(sc.iter().zip(main).map(|(s, m)| *s as f64 / *m as f64))?;
            }
        }
        // One z' (checked above).
        let z_prime = graph.tensors.iter().position(|t| t.z_prime).map_or(1.0, |t| params[t].0);
        let mut q = QuantNet {
            view_side,
            classes: net.classes(),
            fourier_weight: net.fourier_weight,
            input_scale: INPUT_SCALE,
            input_zero_point: 0,
            classifier_input_scale: z_prime,
            scores: handcount_core::blob::Scores::AsTrained,
            shape: handcount_core::blob::Shape::NotRecorded,
            familiarity: None,
            layers,
        };
        let offsets = q.correct_biases(calibration, &float_means, options.bias_passes)?;
        Ok((q, offsets))
    }

    /// `net` with cross-layer range equalization of strength `alpha`
    /// ([`FloatNet::equalize`]) from its channel ranges on `calibration`.
    pub fn equalized(net: &FloatNet, calibration: &[[Vec<u8>; 4]], view_side: usize, alpha: f32) -> FloatNet {
        use rayon::prelude::*;
        let traces: Vec<Trace> =
            calibration.par_iter().map(|views| net.trace(&tiled_input(views, view_side))).collect();
        let mut e = net.clone();
        e.equalize(&channel_maxima(&net.graph(view_side), &traces), alpha);
        e
    }

    /// The data flow of the int8 network ([`Graph`]).
    pub fn graph(&self) -> Graph {
        let shapes = self
            .layers
            .iter()
            .map(|l| LayerShape { kind: l.kind, projection: l.projection, k: l.k, stride: l.stride, c_out: l.c_out })
            .collect();
        Graph::new(shapes, 2 * self.view_side)
    }

    /// The `(scale, zero point)` of every activation tensor the int8 network
    /// writes, in [`Graph`] order without the logits (z' is symmetric: zero
    /// point 0, range -127..=127).
    pub fn grid(&self) -> Vec<(f32, i32)> {
        let graph = self.graph();
        let mut g: Vec<(f32, i32)> = graph
            .tensors
            .iter()
            .map(|t| {
                let l = &self.layers[t.layer];
                if t.z_prime { (self.classifier_input_scale, 0) } else { (l.scale_out, l.zp_out) }
            })
            .collect();
        g.pop();
        g
    }

    /// Empirical bias correction (Nagel et al. 2019, section 4.2, run through
    /// the integer pipeline): the reference forward pass on the calibration
    /// captures gives a layer's per-channel output mean as the int8 network
    /// computes it, from int8 inputs that carry every earlier layer's error;
    /// its difference from the float network's mean, divided by the fraction
    /// of outputs a ReLU lets through, comes off the layer's bias. Layers are
    /// corrected one after the other, first to last (correcting them all at
    /// once overshoots: a layer's offset partly comes from the layers before
    /// it, which are being corrected too), `sweeps` times over, and the
    /// biases of the sweep with the smallest offsets are kept. Returns the
    /// largest per-channel mean offset of any layer before each sweep and
    /// after the last, in output steps (a logit's step taken as an int8
    /// output's would be: the logit range over 127).
    fn correct_biases(
        &mut self,
        calibration: &[[Vec<u8>; 4]],
        float_means: &[Vec<f64>],
        sweeps: usize,
    ) -> Result<Vec<f64>, QuantizeError> {
        // Per tensor of the graph: the layer whose bias sets it (none for
        // the pool and z') and its channels.
        let graph = self.graph();
        let traced: Vec<(Option<usize>, usize)> =
            graph.tensors.iter().enumerate().map(|(i, t)| (graph.has_bias(i).then_some(t.layer), t.channels)).collect();
        if traced.len() != float_means.len() || traced.iter().zip(float_means).any(|((_, c), m)| *c != m.len()) {
            return Err(QuantizeError::Mismatch("the float trace and the int8 network have different tensors".into()));
        }
        let last = self.layers.len() - 1;
        let mut offsets: Vec<f64> = vec![];
        let mut best: Option<(f64, Vec<QuantLayer>)> = None;
        for sweep in 0..=sweeps {
            let mut stats = self.output_stats(calibration, &traced)?;
            offsets.push(
                traced
                    .iter()
                    .zip(&stats)
                    .zip(float_means)
                    .filter_map(|((&(layer, _), s), float)| {
                        let l = &self.layers[layer?];
                        let step = if layer == Some(last) { l.scale_out * LOGIT_RANGE / 127.0 } else { l.scale_out };
                        Some(
                            (0..l.c_out)
                                .map(|co| (s.sum[co] / s.n - float[co]).abs() / step as f64)
                                .fold(0.0, f64::max),
                        )
                    })
                    .fold(0.0, f64::max),
            );
            let now = offsets[offsets.len() - 1];
            if best.as_ref().is_none_or(|(b, _)| now < *b) {
                best = Some((now, self.layers.clone()));
            }
            if sweep == sweeps {
                break;
            }
            for (t, &(layer, _)) in traced.iter().enumerate() {
                let Some(i) = layer else { continue };
                if t > 0 {
                    // The layers before this one changed: measure again.
                    stats = self.output_stats(calibration, &traced)?;
                }
                let ChannelStats { sum, above, n } = &stats[t];
                let l = &mut self.layers[i];
                for co in 0..l.c_out {
                    let offset = sum[co] / n - float_means[t][co];
                    let passed = if l.relu { (above[co] / n).max(0.1) } else { 1.0 };
                    let (m, shift) = l.requant[co];
                    let acc_scale = m as f64 / 2f64.powi(shift as i32) * l.scale_out as f64;
                    if acc_scale > 0.0 {
                        const LIMIT: f64 = ((1 << 30) - 1) as f64;
                        let b = l.bias[co] as f64 - offset / passed / acc_scale;
                        l.bias[co] = b.round().clamp(-LIMIT, LIMIT) as i32;
                    }
                }
            }
        }
        // A channel clipped at 127 or mostly cut by its ReLU moves less than
        // the correction assumes, so a sweep can overshoot: keep the best.
        if let Some((_, layers)) = best {
            self.layers = layers;
        }
        Ok(offsets)
    }

    /// Per traced tensor, its [`ChannelStats`] over the reference's forward
    /// passes on `calibration`.
    fn output_stats(
        &self,
        calibration: &[[Vec<u8>; 4]],
        traced: &[(Option<usize>, usize)],
    ) -> Result<Vec<ChannelStats>, QuantizeError> {
        use rayon::prelude::*;
        calibration
            .par_iter()
            .map(|views| {
                let (_, t) = super::reference::trace(self, views);
                t.iter()
                    .zip(traced)
                    .map(|(v, &(_, c))| {
                        let (sum, n) = channel_sums(v, c);
                        let mut above = vec![0.0f64; c];
                        for px in v.chunks_exact(c) {
                            above.iter_mut().zip(px).for_each(|(a, &x)| *a += (x > 0.0) as u8 as f64);
                        }
                        ChannelStats { sum, above, n }
                    })
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<_>>()
            // Summed in capture order, not in rayon's (work-stealing) order:
            // f64 sums that depend on the split made the biases, and the
            // blob, differ from run to run.
            .into_iter()
            .reduce(|mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    x.sum.iter_mut().zip(&y.sum).for_each(|(p, q)| *p += q);
                    x.above.iter_mut().zip(&y.above).for_each(|(p, q)| *p += q);
                    x.n += y.n;
                }
                a
            })
            .ok_or(QuantizeError::NoCalibration)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multipliers_land_in_range_and_round_trip() {
        for real in [1e-9, 3.7e-5, 0.001234, 0.5, 0.999_999_9, 1.0, 1.5, 77.0, 1e6] {
            let (m, n) = quantize_multiplier(real).unwrap();
            assert!((1 << 30..=i32::MAX).contains(&m) && (1..=62).contains(&n), "{real}: {m} {n}");
            let back = m as f64 / 2f64.powi(n as i32);
            assert!(((back - real) / real).abs() < 1e-9, "{real} -> {back}");
        }
        assert_eq!(quantize_multiplier(0.0).unwrap(), (0, 1));
        assert_eq!(quantize_multiplier(1e-30).unwrap(), (0, 1));
        assert!(quantize_multiplier(2f64.powi(31)).is_err());
        assert!(quantize_multiplier(f64::NAN).is_err());
    }

    #[test]
    fn activation_ranges_hold_zero_exactly() {
        for (lo, hi) in [(0.0, 6.0), (-1.0, 3.0), (-2.5, 0.0), (0.0, 0.0)] {
            let (s, zp) = Range { lo, hi }.params();
            assert!(s > 0.0 && (-128..=127).contains(&zp));
            // Both ends representable within one step.
            assert!(s * (-128 - zp) as f32 <= lo + s && s * (127 - zp) as f32 >= hi - s);
        }
    }
}
