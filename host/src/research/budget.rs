//! The int8 error budget, a quantization debugger: the folded network run
//! in float (Burn, batched) with chosen parts rounded as the int8 network
//! rounds them, to see which tensor's rounding costs the logits the most
//! ([`error_budget`]; `cargo run --release -p handcount --example
//! int8_budget`). On the first sphere and cylinder models no single part
//! dominated (docs/lab/int8-error.md), which is why agreement with the float
//! counts did not move much with any one calibration change.
//!
//! The rounding emulated is the one [`super::int8`] and the core apply:
//! weights symmetric per output channel at `max |w| / 127`, each activation
//! tensor at its `(scale, zero point)` from [`QuantNet::grid`], clamped to
//! -128..=127 (z' to -127..=127). Biases and requantization multipliers stay
//! float: their rounding is far below an activation step. With every part
//! rounded the emulation follows the integer pipeline (tested).

use crate::dataset::Dataset;
use crate::quantize::QuantizeError;
use crate::quantize::float::{FloatLayer, FloatNet};
use crate::quantize::graph::{Graph, Source};
use crate::quantize::int8::{INPUT_SCALE, input_offset, quantize_weights};
use crate::quantize::net::{Kind, QuantNet};
use crate::train::data::{self, Augment, Views};
use crate::train::loss::{fourier_features, l2_normalize};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;

/// One folded layer as Burn tensors.
enum Layer {
    /// A convolution or shortcut: weight `[c_out, c_in, k, k]`.
    Conv {
        weight: Tensor<4>,
        bias: Tensor<1>,
        stride: usize,
        relu: bool,
    },
    Pool,
    /// The map as a vector, cells row-major and channels innermost (the blob's order).
    Flatten,
    /// Weight `[c_out, c_in]`.
    Dense {
        weight: Tensor<2>,
        bias: Tensor<1>,
        relu: bool,
    },
}

/// The folded network as Burn tensors, with its wiring.
struct Net {
    layers: Vec<Layer>,
    graph: Graph,
    fourier_weight: f32,
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

impl Layer {
    fn new(l: &FloatLayer, device: &Device) -> Layer {
        let (k, ci, co) = (l.k, l.c_in, l.c_out);
        match l.kind {
            Kind::Conv | Kind::Shortcut => {
                let mut w = vec![0.0; l.weights.len()];
                for o in 0..co {
                    for y in 0..k {
                        for x in 0..k {
                            for i in 0..ci {
                                w[((o * ci + i) * k + y) * k + x] = l.weights[((o * k + y) * k + x) * ci + i];
                            }
                        }
                    }
                }
                Layer::Conv {
                    weight: tensor(w, [co, ci, k, k], device),
                    bias: tensor(l.bias.clone(), [co], device),
                    stride: l.stride,
                    relu: l.relu,
                }
            }
            Kind::GlobalAveragePool => Layer::Pool,
            Kind::Flatten => Layer::Flatten,
            Kind::Dense => Layer::Dense {
                weight: tensor(l.weights.clone(), [co, ci], device),
                bias: tensor(l.bias.clone(), [co], device),
                relu: l.relu,
            },
        }
    }
}

fn conv(x: Tensor<4>, weight: &Tensor<4>, bias: &Tensor<1>, stride: usize, rounded: bool) -> Tensor<4> {
    let w = if rounded { round_weights(weight.clone()) } else { weight.clone() };
    let k = w.dims()[2];
    conv2d(x, w, Some(bias.clone()), ConvOptions::new([stride; 2], [k / 2; 2], [1, 1], 1))
}

fn dense(x: Tensor<2>, weight: &Tensor<2>, bias: &Tensor<1>, rounded: bool) -> Tensor<2> {
    let w = if rounded { round_weights(weight.clone()) } else { weight.clone() };
    x.matmul(w.transpose()) + bias.clone().unsqueeze_dim(0)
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

/// Rounds the activation tensors in [`Graph`] order as they come.
struct Rounding<'a> {
    rounded: Rounded<'a>,
    next: usize,
}

impl Rounding<'_> {
    /// Step past a tensor that is never rounded on its own.
    fn pass(&mut self) {
        self.next += 1;
    }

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

/// A batch between two layers: maps `[B, C, H, W]` or vectors `[B, C]`.
enum Batch {
    Maps(Tensor<4>),
    Vectors(Tensor<2>),
}

impl Net {
    fn new(net: &FloatNet, device: &Device) -> Net {
        Net {
            layers: net.layers.iter().map(|l| Layer::new(l, device)).collect(),
            // The batch's own sides flow through Burn.
            graph: net.wiring(),
            fourier_weight: net.fourier_weight,
        }
    }

    /// Logits of a batch of tiled inputs `[B, 3, H, W]` with the parts
    /// `rounded` says rounded, the layers run as [`Graph`] wires them.
    fn forward(&self, x: Tensor<4>, rounded: Rounded) -> Tensor<2> {
        let q = rounded.weights;
        let mut r = Rounding { rounded, next: 0 };
        let mut pending: Option<(usize, Tensor<4>)> = None;
        let mut x = Batch::Maps(x);
        let last = self.layers.len().saturating_sub(1);
        for (i, (layer, step)) in self.layers.iter().zip(&self.graph.steps).enumerate() {
            x = match (layer, x) {
                (Layer::Conv { weight, bias, stride, .. }, Batch::Maps(y))
                    if self.graph.layers[i].kind == Kind::Shortcut =>
                {
                    pending = Some((i, conv(y.clone(), weight, bias, *stride, q)));
                    Batch::Maps(y)
                }
                (Layer::Conv { weight, bias, stride, relu: act }, Batch::Maps(y)) => {
                    let mut out = conv(y, weight, bias, *stride, q);
                    if let Some((_, sc)) = pending.take_if(|(j, _)| step.adds == Some(*j)) {
                        out = out + sc;
                    }
                    Batch::Maps(r.next(if *act { relu(out) } else { out }, -128))
                }
                (Layer::Pool, Batch::Maps(y)) => {
                    Batch::Vectors(r.next(y.mean_dim(2).mean_dim(3).flatten::<2>(1, 3), -128))
                }
                // The map's values on the map's grid: nothing of its own to round.
                (Layer::Flatten, Batch::Maps(y)) => {
                    r.pass();
                    Batch::Vectors(y.permute([0, 2, 3, 1]).flatten::<2>(1, 3))
                }
                (Layer::Dense { weight, bias, relu: act }, Batch::Vectors(v)) => {
                    let out = dense(v, weight, bias, q);
                    if i == last {
                        return out;
                    }
                    let mut out = r.next(if *act { relu(out) } else { out }, -128);
                    if self.graph.layers[i].projection {
                        out = r.next(fourier_features(l2_normalize(out), self.fourier_weight), -127);
                    }
                    Batch::Vectors(out)
                }
                // Not a network: `error_budget` refuses it first.
                (_, x) => x,
            };
        }
        match x {
            Batch::Vectors(v) => v,
            Batch::Maps(m) => m.flatten::<2>(1, 3),
        }
    }
}

/// `net` with the biases of its quantized version `q` (bias-corrected) in
/// float, the stem's without the input's half-step offset that quantization
/// folds in (the biases [`error_budget`] rounds the weights with).
pub fn with_int8_biases(net: &FloatNet, q: &QuantNet) -> Result<FloatNet, QuantizeError> {
    if q.layers.len() != net.layers.len() || q.layers.iter().zip(&net.layers).any(|(a, b)| a.kind != b.kind) {
        return Err(QuantizeError::Mismatch("the int8 network has other layers than the float one".into()));
    }
    let (graph, grid) = (q.graph(), q.grid());
    let mut out = net.clone();
    for (i, (l, step)) in out.layers.iter_mut().zip(&graph.steps).enumerate() {
        if !l.kind.has_weights() {
            continue;
        }
        // The scale of the layer's input: the accumulator's is it times the weights' step.
        let s_in = match step.reads {
            Source::Input => INPUT_SCALE,
            Source::Tensor(t) => grid[t].0,
        };
        let (steps, _) = quantize_weights(&l.weights, l.c_out);
        l.bias =
            q.layers[i].bias.iter().zip(steps).map(|(&b, s_w)| (b as f64 * s_in as f64 * s_w as f64) as f32).collect();
        if step.reads == Source::Input {
            let offset = input_offset(l);
            l.bias.iter_mut().zip(offset).for_each(|(b, o)| *b -= o);
        }
    }
    Ok(out)
}

/// What rounding each part costs: the mean square logit error against float
/// of `net` on `captures` of `set`, named by case ("weights", "only T",
/// "all but T", "all"; T as [`Graph`] names tensors) with only the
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
    let graph = net.graph(set.size as usize);
    graph.check().map_err(QuantizeError::Mismatch)?;
    let tensors = graph.activations();
    if grid.len() != tensors {
        return Err(QuantizeError::Mismatch(format!("a grid of {} tensors for a network with {tensors}", grid.len())));
    }
    let device = Device::flex();
    let float = Net::new(net, &device);
    let corrected = Net::new(corrected, &device);
    let none = Rounded { grid, only: None, except: None, weights: false };
    let mut cases: Vec<(String, Rounded)> = vec![("weights".into(), Rounded { grid: &[], weights: true, ..none })];
    let names = graph.names();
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
    let n = (captures.len() * net.classes()).max(1) as f64;
    Ok(cases.into_iter().zip(sums).map(|((name, _), s)| (name, s / n)).collect())
}
