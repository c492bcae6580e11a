//! Quantization-aware fine-tuning by distillation: the folded (and
//! equalized) network is trained, in Burn, with every weight and activation
//! rounded to the int8 grid it will be exported on (straight-through
//! gradients), to give the logits the float network gives. The float network
//! stays what it is (it is the teacher); only the weights and biases the blob
//! holds move, so the int8 model's counts follow the float model's more
//! closely where post-training quantization alone leaves them near a tie.
//!
//! Measured on the shipped sphere model (validation set, seed 13): it does
//! not beat post-training quantization with equalization and bias
//! correction, where it starts. The logit error stays at 0.60 % after an
//! epoch at learning rate 1e-3 and rises at 1e-2 and 3e-3 (0.64 %, 0.63 %):
//! at 8 bits what is left is rounding noise spread over every tensor
//! ([`error_budget`]), which the straight-through gradients cannot remove.
//! So [`super::export`] runs it only when asked (`handcount export
//! --fine-tune-epochs`).
//!
//! The rounding is the one [`super::int8`] and the core apply: weights
//! symmetric per output channel at `max |w| / 127`, each activation tensor at
//! its fixed `(scale, zero point)` from [`super::int8::QuantNet::grid`],
//! clamped to -128..=127 (z' to -127..=127). Biases and requantization
//! multipliers are left in float: their rounding is far below an activation
//! step.

use super::float::{FloatConv, FloatDense, FloatNet};
use super::int8::{INPUT_SCALE, QuantNet};
use crate::dataset::Dataset;
use crate::train::data::{self, Augment, Views};
use crate::train::loss::{fourier_features, l2_normalize};
use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use indicatif::ProgressBar;
use rand::seq::SliceRandom;

/// How [`fine_tune`] trains.
#[derive(Clone, Debug, PartialEq)]
pub struct FineTune {
    /// Passes over the captures.
    pub epochs: usize,
    /// Adam's learning rate, in quantization steps (see [`Conv`]).
    pub lr: f64,
    pub batch: usize,
    /// Seeds the capture order.
    pub seed: u64,
}

impl Default for FineTune {
    fn default() -> FineTune {
        FineTune { epochs: 1, lr: 1e-3, batch: 32, seed: 0 }
    }
}

/// Parameters are kept in quantization steps (each weight in its output
/// channel's initial grid step, each bias in its output's activation step), so
/// that Adam, which moves every parameter by about the learning rate, moves
/// each by the same fraction of its own rounding step: layers and channels
/// differ in scale by orders of magnitude after folding and equalization.
#[derive(Module, Debug)]
struct Conv {
    /// `[c_out, c_in, k, k]`, in units of `step`.
    weight: Param<Tensor<4>>,
    /// Per output channel, `[c_out, 1, 1, 1]`.
    step: Tensor<4>,
    /// In units of `bias_step`.
    bias: Param<Tensor<1>>,
    bias_step: f32,
    stride: usize,
}

#[derive(Module, Debug)]
struct Dense {
    /// `[c_out, c_in]`, in units of `step`.
    weight: Param<Tensor<2>>,
    /// `[c_out, 1]`.
    step: Tensor<2>,
    bias: Param<Tensor<1>>,
    bias_step: f32,
}

#[derive(Module, Debug)]
struct Block {
    conv1: Conv,
    conv2: Conv,
    shortcut: Conv,
}

/// The folded network as Burn parameters.
#[derive(Module, Debug)]
struct Net {
    stem: Conv,
    blocks: Vec<Block>,
    head1: Dense,
    head2: Dense,
    fc1: Dense,
    fc2: Dense,
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().iter::<f32>().collect()
}

/// Each row's int8 grid step, `max |w| / 127` (1 for an all-zero row).
fn row_steps(w: &[f32], rows: usize) -> Vec<f32> {
    let per = w.len() / rows;
    (0..rows)
        .map(|r| {
            let max = w[r * per..(r + 1) * per].iter().fold(0.0f32, |m, v| m.max(v.abs()));
            if max > 0.0 { max / 127.0 } else { 1.0 }
        })
        .collect()
}

impl Conv {
    fn new(c: &FloatConv, bias_step: f32, device: &Device) -> Conv {
        let (k, ci, co) = (c.k, c.c_in, c.c_out);
        let steps = row_steps(&c.weights, co);
        let mut w = vec![0.0; c.weights.len()];
        for o in 0..co {
            for y in 0..k {
                for x in 0..k {
                    for i in 0..ci {
                        w[((o * ci + i) * k + y) * k + x] = c.weights[((o * k + y) * k + x) * ci + i] / steps[o];
                    }
                }
            }
        }
        Conv {
            weight: Param::from_tensor(tensor(w, [co, ci, k, k], device)),
            step: tensor(steps, [co, 1, 1, 1], device),
            bias: Param::from_tensor(tensor(c.bias.iter().map(|b| b / bias_step).collect(), [co], device)),
            bias_step,
            stride: c.stride,
        }
    }

    fn weight(&self) -> Tensor<4> {
        self.weight.val() * self.step.clone()
    }

    fn bias(&self) -> Tensor<1> {
        self.bias.val() * self.bias_step
    }

    /// Back to the host layout, each weight on its int8 grid point.
    fn to_float(&self) -> FloatConv {
        let [co, ci, k, _] = self.weight.val().dims();
        let w = values(snap(self.weight()));
        let mut weights = vec![0.0; w.len()];
        for o in 0..co {
            for y in 0..k {
                for x in 0..k {
                    for i in 0..ci {
                        weights[((o * k + y) * k + x) * ci + i] = w[((o * ci + i) * k + y) * k + x];
                    }
                }
            }
        }
        FloatConv { k, stride: self.stride, c_in: ci, c_out: co, weights, bias: values(self.bias()) }
    }

    fn forward(&self, x: Tensor<4>, quantized: bool) -> Tensor<4> {
        let w = if quantized { fake_quant_weights(self.weight()) } else { self.weight() };
        let k = w.dims()[2];
        conv2d(x, w, Some(self.bias()), ConvOptions::new([self.stride; 2], [k / 2; 2], [1, 1], 1))
    }
}

impl Dense {
    fn new(d: &FloatDense, bias_step: f32, device: &Device) -> Dense {
        let steps = row_steps(&d.weights, d.c_out);
        let w = d.weights.iter().enumerate().map(|(i, w)| w / steps[i / d.c_in]).collect();
        Dense {
            weight: Param::from_tensor(tensor(w, [d.c_out, d.c_in], device)),
            step: tensor(steps, [d.c_out, 1], device),
            bias: Param::from_tensor(tensor(d.bias.iter().map(|b| b / bias_step).collect(), [d.c_out], device)),
            bias_step,
        }
    }

    fn weight(&self) -> Tensor<2> {
        self.weight.val() * self.step.clone()
    }

    fn bias(&self) -> Tensor<1> {
        self.bias.val() * self.bias_step
    }

    fn to_float(&self) -> FloatDense {
        let [c_out, c_in] = self.weight.val().dims();
        FloatDense { c_in, c_out, weights: values(snap(self.weight())), bias: values(self.bias()) }
    }

    fn forward(&self, x: Tensor<2>, quantized: bool) -> Tensor<2> {
        let w = if quantized { fake_quant_weights(self.weight()) } else { self.weight() };
        x.matmul(w.transpose()) + self.bias().unsqueeze_dim(0)
    }
}

/// Weights rounded to their output channel's int8 grid (dimension 0 is the
/// output channel): `round(w / s) * s`, `s = max |w| / 127`.
fn snap<const D: usize>(w: Tensor<D>) -> Tensor<D> {
    let shape = w.dims();
    let rows: Tensor<2> = w.reshape([shape[0] as i32, -1]);
    let s = rows.clone().abs().max_dim(1).clamp_min(1e-12) / 127.0;
    ((rows / s.clone()).round().clamp(-127.0, 127.0) * s).reshape(shape)
}

/// [`snap`] forward, identity backward (the straight-through estimator).
fn fake_quant_weights<const D: usize>(w: Tensor<D>) -> Tensor<D> {
    w.clone() + (snap(w.clone()) - w).detach()
}

/// An activation rounded to `(scale, zero point)` and clamped to `lo..=127`
/// forward, identity backward.
fn fake_quant<const D: usize>(x: Tensor<D>, (scale, zp): (f32, i32), lo: i32) -> Tensor<D> {
    let q = ((x.clone() / scale).round() + zp as f32).clamp(lo as f32, 127.0);
    let back = (q - zp as f32) * scale;
    x.clone() + (back - x).detach()
}

/// Which tensors a forward pass rounds.
#[derive(Clone, Copy, Debug)]
pub struct Rounded<'a> {
    /// Activations on this grid (the order of [`QuantNet::grid`]).
    pub grid: &'a [(f32, i32)],
    /// Only the activation tensor with this index (none: all).
    pub only: Option<usize>,
    /// All activation tensors but this one.
    pub except: Option<usize>,
    /// The weights too.
    pub weights: bool,
}

/// The activation grid, consumed tensor by tensor in [`Trace`] order.
///
/// [`Trace`]: super::float::Trace
struct Rounding<'a> {
    rounded: Option<Rounded<'a>>,
    next: usize,
}

impl Rounding<'_> {
    fn next<const D: usize>(&mut self, x: Tensor<D>, lo: i32) -> Tensor<D> {
        let k = self.next;
        self.next += 1;
        match self.rounded {
            Some(r) if r.only.is_none_or(|o| o == k) && r.except != Some(k) && k < r.grid.len() => {
                fake_quant(x, r.grid[k], lo)
            }
            _ => x,
        }
    }
}

/// The logits' bias step (they have no int8 grid; logits are a few units).
const LOGIT_BIAS_STEP: f32 = 0.01;

impl Net {
    /// Biases in the steps of `grid` (the order of [`QuantNet::grid`]).
    fn new(net: &FloatNet, grid: &[(f32, i32)], device: &Device) -> Net {
        let b = net.blocks.len();
        Net {
            stem: Conv::new(&net.stem, grid[0].0, device),
            blocks: net
                .blocks
                .iter()
                .enumerate()
                .map(|(i, blk)| Block {
                    conv1: Conv::new(&blk.conv1, grid[1 + 2 * i].0, device),
                    conv2: Conv::new(&blk.conv2, grid[2 + 2 * i].0, device),
                    shortcut: Conv::new(&blk.shortcut, grid[2 + 2 * i].0, device),
                })
                .collect(),
            head1: Dense::new(&net.head1, grid[2 + 2 * b].0, device),
            head2: Dense::new(&net.head2, grid[3 + 2 * b].0, device),
            fc1: Dense::new(&net.fc1, grid[5 + 2 * b].0, device),
            fc2: Dense::new(&net.fc2, LOGIT_BIAS_STEP, device),
        }
    }

    fn to_float(&self, fourier_weight: f32) -> FloatNet {
        FloatNet {
            stem: self.stem.to_float(),
            blocks: self
                .blocks
                .iter()
                .map(|b| super::float::FloatBlock {
                    shortcut: b.shortcut.to_float(),
                    conv1: b.conv1.to_float(),
                    conv2: b.conv2.to_float(),
                })
                .collect(),
            head1: self.head1.to_float(),
            head2: self.head2.to_float(),
            fc1: self.fc1.to_float(),
            fc2: self.fc2.to_float(),
            fourier_weight,
        }
    }

    /// Logits of a batch of tiled inputs `[B, 3, H, W]`, every weight and
    /// activation on the int8 grid when `grid` is given, float otherwise.
    fn forward(&self, x: Tensor<4>, rounded: Option<Rounded>, fourier_weight: f32) -> Tensor<2> {
        let q = rounded.is_some_and(|r| r.weights);
        let mut r = Rounding { rounded, next: 0 };
        let mut y = r.next(relu(self.stem.forward(x, q)), -128);
        for b in &self.blocks {
            let a = r.next(relu(b.conv1.forward(y.clone(), q)), -128);
            y = r.next(relu(b.conv2.forward(a, q) + b.shortcut.forward(y, q)), -128);
        }
        let pooled = r.next(y.mean_dim(2).mean_dim(3).flatten::<2>(1, 3), -128);
        let h = r.next(relu(self.head1.forward(pooled, q)), -128);
        let projection = r.next(self.head2.forward(h, q), -128);
        let z = r.next(fourier_features(l2_normalize(projection), fourier_weight), -127);
        let h = r.next(relu(self.fc1.forward(z, q)), -128);
        self.fc2.forward(h, q)
    }
}

/// `net` with the biases of its quantized version `q` (bias-corrected) in
/// float, the stem's without the input's half-step offset that quantization
/// folds in: where fine-tuning starts.
pub fn with_int8_biases(net: &FloatNet, q: &QuantNet) -> Result<FloatNet, String> {
    let mut out = net.clone();
    let b = net.blocks.len();
    let mut convs: Vec<&mut FloatConv> = vec![&mut out.stem];
    for blk in &mut out.blocks {
        convs.extend([&mut blk.shortcut, &mut blk.conv1, &mut blk.conv2]);
    }
    if q.layers.len() != 3 * b + 6 {
        return Err("the int8 network has other layers than the float one".into());
    }
    let grid = q.grid();
    // Scale of each weighted layer's input, in the int8 layer order.
    let mut s_in = vec![INPUT_SCALE];
    for i in 0..b {
        let block_in = if i == 0 { grid[0].0 } else { grid[2 * i].0 };
        s_in.extend([block_in, block_in, grid[1 + 2 * i].0]);
    }
    let float_bias = |w: &[f32], s_in: f32, bias: &[i32]| -> Vec<f32> {
        let per = w.len() / bias.len();
        (0..bias.len())
            .map(|co| {
                let max = w[co * per..(co + 1) * per].iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let s_w = if max > 0.0 { max / 127.0 } else { 1.0 };
                (bias[co] as f64 * s_in as f64 * s_w as f64) as f32
            })
            .collect()
    };
    for (k, c) in convs.into_iter().enumerate() {
        c.bias = float_bias(&c.weights, s_in[k], &q.layers[k].bias);
    }
    let taps = out.stem.k * out.stem.k * out.stem.c_in;
    for co in 0..out.stem.c_out {
        out.stem.bias[co] -= 0.5 * INPUT_SCALE * out.stem.weights[co * taps..(co + 1) * taps].iter().sum::<f32>();
    }
    // Pool, then head1, head2, fc1, fc2 reading pooled, head1, z', fc1.
    let d = 3 * b + 2;
    let dense_in = [grid[1 + 2 * b].0, grid[2 + 2 * b].0, grid[4 + 2 * b].0, grid[5 + 2 * b].0];
    for (k, l) in [&mut out.head1, &mut out.head2, &mut out.fc1, &mut out.fc2].into_iter().enumerate() {
        l.bias = float_bias(&l.weights, dense_in[k], &q.layers[d + k].bias);
    }
    Ok(out)
}

/// Fine-tune `start` (the equalized network, as it will be exported, biases
/// from [`with_int8_biases`]) so that its int8 version on `grid`
/// ([`QuantNet::grid`]) gives the logits `teacher` gives in float, on the
/// captures `captures` of `set` (mean square logit error, Adam). Returns the
/// network with every weight on its int8 grid point (the blob's weights,
/// exactly) and the mean loss of each epoch. `bar` counts steps.
pub fn fine_tune(
    teacher: &FloatNet,
    start: &FloatNet,
    grid: &[(f32, i32)],
    set: &Dataset,
    captures: &[usize],
    options: &FineTune,
    bar: &ProgressBar,
) -> Result<(FloatNet, Vec<f64>), String> {
    if captures.is_empty() || options.batch == 0 {
        return Err("no captures to fine-tune on".into());
    }
    let device = crate::train::Backend::Flex.device();
    device.seed(options.seed);
    let net = teacher;
    if grid.len() != 2 * net.blocks.len() + 6 {
        return Err(format!("a grid of {} tensors for a network with {}", grid.len(), 2 * net.blocks.len() + 6));
    }
    let teacher = Net::new(teacher, grid, &device).valid();
    let mut student = Net::new(start, grid, &device);
    let mut optim = AdamConfig::new().init();
    let mut rng = crate::sim::capture_rng(options.seed, 0);
    let steps = captures.len().div_ceil(options.batch);
    bar.set_length((options.epochs * steps) as u64);
    let mut losses = vec![];
    let mut order = captures.to_vec();
    for epoch in 0..options.epochs {
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        for (k, chunk) in order.chunks(options.batch).enumerate() {
            let x = data::batch(set, Views::Tiled, chunk, Augment::NONE, &mut rng, &device);
            let target = teacher.forward(x.clone().inner(), None, net.fourier_weight).autodiff();
            let logits =
                student.forward(x, Some(Rounded { grid, only: None, except: None, weights: true }), net.fourier_weight);
            let loss = (logits - target).powf_scalar(2.0).mean();
            sum += loss.clone().into_scalar::<f32>() as f64;
            let grads = GradientsParams::from_grads(loss.backward(), &student);
            student = optim.step(options.lr, student, grads);
            bar.inc(1);
            bar.set_message(format!(
                "fine-tune epoch {}/{}: logit MSE {:.5}",
                epoch + 1,
                options.epochs,
                sum / (k + 1) as f64
            ));
        }
        losses.push(sum / steps as f64);
    }
    Ok((student.to_float(net.fourier_weight), losses))
}

/// What rounding each part costs (a quantization debugger): the mean square
/// logit error against float of `net` on `captures` of `set` with only the
/// weights rounded, only each activation tensor in turn (the order of
/// [`QuantNet::grid`]), everything but each activation tensor in turn, and
/// everything (the int8 network up to its biases' and multipliers'
/// rounding). Where weights are rounded, the biases are `corrected`'s (e.g.
/// [`with_int8_biases`] of the exported network: corrected for the rounding).
/// The parts' sum differs from the whole where their errors correlate or the
/// bias correction compensates one with another.
pub fn error_budget(
    net: &FloatNet,
    corrected: &FloatNet,
    grid: &[(f32, i32)],
    set: &Dataset,
    captures: &[usize],
) -> Vec<(String, f64)> {
    let device = crate::train::Backend::Flex.device();
    let net_b = Net::new(net, grid, &device).valid();
    let corrected = Net::new(corrected, grid, &device).valid();
    let inner = device.clone().inner();
    let mut cases: Vec<(String, Rounded)> =
        vec![("weights".into(), Rounded { grid: &[], only: None, except: None, weights: true })];
    for k in 0..grid.len() {
        cases.push((format!("tensor {k}"), Rounded { grid, only: Some(k), except: None, weights: false }));
    }
    for k in 0..grid.len() {
        cases.push((format!("all but {k}"), Rounded { grid, only: None, except: Some(k), weights: true }));
    }
    cases.push(("all".into(), Rounded { grid, only: None, except: None, weights: true }));
    let mut sums = vec![0.0f64; cases.len()];
    let mut rng = crate::sim::capture_rng(0, 0);
    for chunk in captures.chunks(32) {
        let x = data::batch(set, Views::Tiled, chunk, Augment::NONE, &mut rng, &inner);
        let float = net_b.forward(x.clone(), None, net.fourier_weight);
        for (s, (_, r)) in sums.iter_mut().zip(&cases) {
            let with = if r.weights { &corrected } else { &net_b };
            let q = with.forward(x.clone(), Some(*r), net.fourier_weight);
            *s += (q - float.clone()).powf_scalar(2.0).sum().into_scalar::<f32>() as f64;
        }
    }
    let n = (captures.len() * net.fc2.c_out).max(1) as f64;
    cases.into_iter().zip(sums).map(|((name, _), s)| (name, s / n)).collect()
}
