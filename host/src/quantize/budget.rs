//! The int8 error budget, a quantization debugger: the folded network run
//! in float (Burn, batched) with chosen parts rounded as the int8 network
//! rounds them, to see which tensor's rounding costs the logits the most
//! ([`error_budget`]; `cargo run --release -p handcount --example
//! int8_budget`). On the shipped sphere and cylinder models no single part
//! dominates (models/README.md), which is why agreement with the float
//! counts does not move much with any one calibration change.
//!
//! The rounding emulated is the one [`super::int8`] and the core apply:
//! weights symmetric per output channel at `max |w| / 127`, each activation
//! tensor at its `(scale, zero point)` from [`QuantNet::grid`], clamped to
//! -128..=127 (z' to -127..=127). Biases and requantization multipliers stay
//! float: their rounding is far below an activation step. With every part
//! rounded the emulation follows the integer pipeline (tested).

use super::QuantizeError;
use super::float::{FloatConv, FloatDense, FloatNet, TraceOrder};
use super::int8::{INPUT_SCALE, input_offset, quantize_weights};
use super::net::QuantNet;
use crate::dataset::Dataset;
use crate::train::data::{self, Augment, Views};
use crate::train::loss::{fourier_features, l2_normalize};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;

struct Conv {
    /// `[c_out, c_in, k, k]`.
    weight: Tensor<4>,
    bias: Tensor<1>,
    stride: usize,
}

struct Dense {
    /// `[c_out, c_in]`.
    weight: Tensor<2>,
    bias: Tensor<1>,
}

struct Block {
    conv1: Conv,
    conv2: Conv,
    shortcut: Conv,
}

/// The folded network as Burn tensors.
struct Net {
    stem: Conv,
    blocks: Vec<Block>,
    head1: Dense,
    head2: Dense,
    fc1: Dense,
    fc2: Dense,
    fourier_weight: f32,
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

impl Conv {
    fn new(c: &FloatConv, device: &Device) -> Conv {
        let (k, ci, co) = (c.k, c.c_in, c.c_out);
        let mut w = vec![0.0; c.weights.len()];
        for o in 0..co {
            for y in 0..k {
                for x in 0..k {
                    for i in 0..ci {
                        w[((o * ci + i) * k + y) * k + x] = c.weights[((o * k + y) * k + x) * ci + i];
                    }
                }
            }
        }
        Conv { weight: tensor(w, [co, ci, k, k], device), bias: tensor(c.bias.clone(), [co], device), stride: c.stride }
    }

    fn forward(&self, x: Tensor<4>, rounded: bool) -> Tensor<4> {
        let w = if rounded { round_weights(self.weight.clone()) } else { self.weight.clone() };
        let k = w.dims()[2];
        conv2d(x, w, Some(self.bias.clone()), ConvOptions::new([self.stride; 2], [k / 2; 2], [1, 1], 1))
    }
}

impl Dense {
    fn new(d: &FloatDense, device: &Device) -> Dense {
        Dense {
            weight: tensor(d.weights.clone(), [d.c_out, d.c_in], device),
            bias: tensor(d.bias.clone(), [d.c_out], device),
        }
    }

    fn forward(&self, x: Tensor<2>, rounded: bool) -> Tensor<2> {
        let w = if rounded { round_weights(self.weight.clone()) } else { self.weight.clone() };
        x.matmul(w.transpose()) + self.bias.clone().unsqueeze_dim(0)
    }
}

/// Weights rounded to their output channel's int8 grid (dimension 0 is the
/// output channel): `round(w / s) * s`, `s = max |w| / 127`.
fn round_weights<const D: usize>(w: Tensor<D>) -> Tensor<D> {
    let shape = w.dims();
    let rows: Tensor<2> = w.reshape([shape[0] as i32, -1]);
    let s = rows.clone().abs().max_dim(1).clamp_min(1e-12) / 127.0;
    ((rows / s.clone()).round().clamp(-127.0, 127.0) * s).reshape(shape)
}

/// An activation rounded to `(scale, zero point)`, clamped to `lo..=127`.
fn round_activations<const D: usize>(x: Tensor<D>, (scale, zp): (f32, i32), lo: i32) -> Tensor<D> {
    (((x / scale).round() + zp as f32).clamp(lo as f32, 127.0) - zp as f32) * scale
}

/// Which parts a forward pass rounds.
#[derive(Clone, Copy, Debug)]
struct Rounded<'a> {
    /// Activations on this grid (the order of [`QuantNet::grid`]).
    grid: &'a [(f32, i32)],
    /// Only the activation tensor with this index (none: all).
    only: Option<usize>,
    /// All activation tensors but this one.
    except: Option<usize>,
    weights: bool,
}

/// Rounds the activation tensors in [`Trace`] order as they come.
///
/// [`Trace`]: super::float::Trace
struct Rounding<'a> {
    rounded: Rounded<'a>,
    next: usize,
}

impl Rounding<'_> {
    fn next<const D: usize>(&mut self, x: Tensor<D>, lo: i32) -> Tensor<D> {
        let (k, r) = (self.next, self.rounded);
        self.next += 1;
        if r.only.is_none_or(|o| o == k) && r.except != Some(k) && k < r.grid.len() {
            round_activations(x, r.grid[k], lo)
        } else {
            x
        }
    }
}

impl Net {
    fn new(net: &FloatNet, device: &Device) -> Net {
        Net {
            stem: Conv::new(&net.stem, device),
            blocks: net
                .blocks
                .iter()
                .map(|b| Block {
                    conv1: Conv::new(&b.conv1, device),
                    conv2: Conv::new(&b.conv2, device),
                    shortcut: Conv::new(&b.shortcut, device),
                })
                .collect(),
            head1: Dense::new(&net.head1, device),
            head2: Dense::new(&net.head2, device),
            fc1: Dense::new(&net.fc1, device),
            fc2: Dense::new(&net.fc2, device),
            fourier_weight: net.fourier_weight,
        }
    }

    /// Logits of a batch of tiled inputs `[B, 3, H, W]` with the parts
    /// `rounded` says rounded.
    fn forward(&self, x: Tensor<4>, rounded: Rounded) -> Tensor<2> {
        let q = rounded.weights;
        let mut r = Rounding { rounded, next: 0 };
        let mut y = r.next(relu(self.stem.forward(x, q)), -128);
        for b in &self.blocks {
            let a = r.next(relu(b.conv1.forward(y.clone(), q)), -128);
            y = r.next(relu(b.conv2.forward(a, q) + b.shortcut.forward(y, q)), -128);
        }
        let pooled = r.next(y.mean_dim(2).mean_dim(3).flatten::<2>(1, 3), -128);
        let h = r.next(relu(self.head1.forward(pooled, q)), -128);
        let projection = r.next(self.head2.forward(h, q), -128);
        let z = r.next(fourier_features(l2_normalize(projection), self.fourier_weight), -127);
        let h = r.next(relu(self.fc1.forward(z, q)), -128);
        self.fc2.forward(h, q)
    }
}

/// `net` with the biases of its quantized version `q` (bias-corrected) in
/// float, the stem's without the input's half-step offset that quantization
/// folds in (the biases [`error_budget`] rounds the weights with).
pub fn with_int8_biases(net: &FloatNet, q: &QuantNet) -> Result<FloatNet, QuantizeError> {
    let mut out = net.clone();
    let b = net.blocks.len();
    let mut convs: Vec<&mut FloatConv> = vec![&mut out.stem];
    for blk in &mut out.blocks {
        convs.extend([&mut blk.shortcut, &mut blk.conv1, &mut blk.conv2]);
    }
    if q.layers.len() != 3 * b + 6 {
        return Err(QuantizeError::Mismatch("the int8 network has other layers than the float one".into()));
    }
    let (grid, o) = (q.grid(), TraceOrder { blocks: b });
    // Scale of each weighted layer's input, in the int8 layer order.
    let mut s_in = vec![INPUT_SCALE];
    for i in 0..b {
        let block_in = grid[o.block_in(i)].0;
        s_in.extend([block_in, block_in, grid[o.block_inner(i)].0]);
    }
    let float_bias = |w: &[f32], s_in: f32, bias: &[i32]| -> Vec<f32> {
        let (steps, _) = quantize_weights(w, bias.len());
        bias.iter().zip(steps).map(|(&b, s_w)| (b as f64 * s_in as f64 * s_w as f64) as f32).collect()
    };
    for (k, c) in convs.into_iter().enumerate() {
        c.bias = float_bias(&c.weights, s_in[k], &q.layers[k].bias);
    }
    let offset = input_offset(&out.stem);
    out.stem.bias.iter_mut().zip(offset).for_each(|(b, o)| *b -= o);
    // Pool, then head1, head2, fc1, fc2 reading pooled, head1, z', fc1.
    let d = 3 * b + 2;
    let dense_in = [o.pool(), o.head1(), o.z_prime(), o.fc1()].map(|t| grid[t].0);
    for (k, l) in [&mut out.head1, &mut out.head2, &mut out.fc1, &mut out.fc2].into_iter().enumerate() {
        l.bias = float_bias(&l.weights, dense_in[k], &q.layers[d + k].bias);
    }
    Ok(out)
}

/// What rounding each part costs: the mean square logit error against float
/// of `net` on `captures` of `set`, named by case ("weights", "only T",
/// "all but T", "all"; T as [`super::float::Trace::layers`] names tensors) with only the
/// weights rounded, only each activation tensor in turn (on `grid`, the order of [`QuantNet::grid`]),
/// everything but each activation tensor in turn, and everything. Where
/// weights are rounded, the biases are `corrected`'s ([`with_int8_biases`]
/// of the exported network: corrected for the rounding). The parts' sum
/// differs from the whole where their errors correlate or the bias
/// correction offsets one against another.
pub fn error_budget(
    net: &FloatNet,
    corrected: &FloatNet,
    grid: &[(f32, i32)],
    set: &Dataset,
    captures: &[usize],
) -> Result<Vec<(String, f64)>, QuantizeError> {
    let tensors = TraceOrder { blocks: net.blocks.len() }.logits();
    if grid.len() != tensors {
        return Err(QuantizeError::Mismatch(format!("a grid of {} tensors for a network with {tensors}", grid.len())));
    }
    let device = Device::flex();
    let float = Net::new(net, &device);
    let corrected = Net::new(corrected, &device);
    let none = Rounded { grid, only: None, except: None, weights: false };
    let mut cases: Vec<(String, Rounded)> = vec![("weights".into(), Rounded { grid: &[], weights: true, ..none })];
    let names = TraceOrder { blocks: net.blocks.len() }.names();
    for (k, name) in names.iter().enumerate().take(grid.len()) {
        cases.push((format!("only {name}"), Rounded { only: Some(k), ..none }));
    }
    for (k, name) in names.iter().enumerate().take(grid.len()) {
        cases.push((format!("all but {name}"), Rounded { except: Some(k), weights: true, ..none }));
    }
    cases.push(("all".into(), Rounded { weights: true, ..none }));
    let mut sums = vec![0.0f64; cases.len()];
    let mut rng = crate::sim::capture_rng(0, 0);
    for chunk in captures.chunks(32) {
        let x = data::batch(set, Views::Tiled, chunk, Augment::NONE, &mut rng, &device);
        let want = float.forward(x.clone(), Rounded { grid: &[], ..none });
        for (s, (_, r)) in sums.iter_mut().zip(&cases) {
            let with = if r.weights { &corrected } else { &float };
            let got = with.forward(x.clone(), *r);
            *s += (got - want.clone()).powf_scalar(2.0).sum().into_scalar::<f32>() as f64;
        }
    }
    let n = (captures.len() * net.fc2.c_out).max(1) as f64;
    Ok(cases.into_iter().zip(sums).map(|((name, _), s)| (name, s / n)).collect())
}
