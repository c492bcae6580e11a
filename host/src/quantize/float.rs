//! The trained network with batch norm folded into the layers before it: one
//! flat list of layers in the blob's order, plain f32 arrays in the int8
//! layouts, wired as [`Graph`] reads the list; and a plain f32 forward pass
//! over it (calibration reads its tensors; a test checks it against Burn).

use super::graph::{Graph, LayerShape};
use super::net::Kind;
use crate::train::model::{ConvBn, CountModel};
use burn::nn::{BatchNorm, Linear};
use burn::prelude::*;

/// One layer of the folded network, in the blob's execution order (the
/// same list [`super::net::QuantNet`] holds quantized): weights
/// `[c_out][k][k][c_in]` for a convolution or shortcut, `[c_out][c_in]` for
/// a dense layer, none for the pool and the flatten.
#[derive(Clone, Debug)]
pub struct FloatLayer {
    pub kind: Kind,
    pub relu: bool,
    /// The Fourier stage follows this layer.
    pub projection: bool,
    pub k: usize,
    pub stride: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// The folded network: its layers in blob order and the Fourier weight.
#[derive(Clone, Debug)]
pub struct FloatNet {
    pub layers: Vec<FloatLayer>,
    pub fourier_weight: f32,
}

impl FloatLayer {
    fn shape(&self) -> LayerShape {
        LayerShape { kind: self.kind, projection: self.projection, k: self.k, stride: self.stride, c_out: self.c_out }
    }
}

impl FloatNet {
    /// Every weight and bias is a finite number (a run that diverged to NaN
    /// has saved weights that would quantize to a blob of zeros).
    pub fn is_finite(&self) -> bool {
        self.layers.iter().flat_map(|l| l.weights.iter().chain(&l.bias)).all(|v| v.is_finite())
            && self.fourier_weight.is_finite()
    }

    /// The data flow on views of side `view_side` (tiled: twice that).
    pub fn graph(&self, view_side: usize) -> Graph {
        Graph::new(self.layers.iter().map(FloatLayer::shape).collect(), 2 * view_side)
    }

    /// The data flow alone, for passes that read no map sides (those of a
    /// 2-pixel input).
    pub fn wiring(&self) -> Graph {
        self.graph(1)
    }

    /// The classes the logits count (0..classes objects).
    pub fn classes(&self) -> usize {
        self.layers.last().map_or(0, |l| l.c_out)
    }

    /// The channels of the network input (3: RGB).
    pub fn input_channels(&self) -> usize {
        self.layers.first().map_or(3, |l| l.c_in)
    }
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().iter::<f32>().collect()
}

/// Per-channel `(scale, shift)` of batch norm in inference mode:
/// `y = x * scale + shift`.
fn bn_affine(bn: &BatchNorm) -> (Vec<f32>, Vec<f32>) {
    let gamma = values(bn.gamma.val());
    let beta = values(bn.beta.val());
    let mean = values(bn.running_mean.value());
    let var = values(bn.running_var.value());
    let scale: Vec<f32> =
        gamma.iter().zip(&var).map(|(g, v)| (*g as f64 / (*v as f64 + bn.epsilon).sqrt()) as f32).collect();
    let shift = beta.iter().zip(&mean).zip(&scale).map(|((b, m), s)| b - m * s).collect();
    (scale, shift)
}

fn fold_conv(c: &ConvBn, kind: Kind, relu: bool) -> FloatLayer {
    let w = c.conv.weight.val();
    let [c_out, c_in, k, _] = w.dims();
    let w = values(w);
    let (scale, shift) = bn_affine(&c.bn);
    let mut weights = vec![0.0; c_out * k * k * c_in];
    for co in 0..c_out {
        for ci in 0..c_in {
            for ky in 0..k {
                for kx in 0..k {
                    weights[((co * k + ky) * k + kx) * c_in + ci] = w[((co * c_in + ci) * k + ky) * k + kx] * scale[co];
                }
            }
        }
    }
    let conv_bias = c.conv.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; c_out]);
    let bias = (0..c_out).map(|co| conv_bias[co] * scale[co] + shift[co]).collect();
    FloatLayer { kind, relu, projection: false, k, stride: c.conv.stride[0], c_in, c_out, weights, bias }
}

fn fold_dense(l: &Linear, bn: Option<&BatchNorm>, relu: bool, projection: bool) -> FloatLayer {
    let w = l.weight.val();
    let [c_in, c_out] = w.dims();
    let w = values(w);
    let (scale, shift) = bn.map(bn_affine).unwrap_or_else(|| (vec![1.0; c_out], vec![0.0; c_out]));
    let b = l.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; c_out]);
    let mut weights = vec![0.0; c_out * c_in];
    for o in 0..c_out {
        for i in 0..c_in {
            weights[o * c_in + i] = w[i * c_out + o] * scale[o];
        }
    }
    let bias = (0..c_out).map(|o| b[o] * scale[o] + shift[o]).collect();
    FloatLayer { kind: Kind::Dense, relu, projection, k: 1, stride: 1, c_in, c_out, weights, bias }
}

/// A layer with no weights (the pool, the flatten).
fn weightless(kind: Kind, c_in: usize, c_out: usize) -> FloatLayer {
    FloatLayer { kind, relu: false, projection: false, k: 1, stride: 1, c_in, c_out, weights: vec![], bias: vec![] }
}

impl FloatNet {
    /// Fold a trained model (its batch-norm running statistics) into plain
    /// layers in blob order: the stem; per residual block (each down block,
    /// then its stride-1 blocks) its shortcut, first and second convolution;
    /// the pool (or, for the spatial head, its 1x1 narrowing and the
    /// flatten); the head's dense layer (its batch norm folded in) and the
    /// projection; the classifier's two.
    pub fn fold(model: &CountModel) -> FloatNet {
        let e = &model.embedder;
        let mut layers = vec![fold_conv(&e.encoder.stem, Kind::Conv, true)];
        for b in e.encoder.residual_blocks() {
            layers.extend([
                fold_conv(&b.shortcut, Kind::Shortcut, false),
                fold_conv(&b.conv1, Kind::Conv, true),
                fold_conv(&b.conv2, Kind::Conv, true),
            ]);
        }
        let mut head1 = fold_dense(&e.head1, Some(&e.head_bn), true, false);
        if let Some(narrow) = &e.encoder.spatial {
            // The spatial head: the 1x1 narrowing, then the whole map as one
            // vector. Burn flattens channel-major (`c * cells + cell`), the
            // blob reads cells with channels innermost (`cell * c + ch`).
            let conv = fold_conv(narrow, Kind::Conv, true);
            let (c, cells) = (conv.c_out, model.config.map_side().pow(2));
            let mut w = vec![0.0f32; head1.weights.len()];
            for o in 0..head1.c_out {
                for ch in 0..c {
                    for cell in 0..cells {
                        w[o * head1.c_in + cell * c + ch] = head1.weights[o * head1.c_in + ch * cells + cell];
                    }
                }
            }
            head1.weights = w;
            layers.push(conv);
            layers.push(weightless(Kind::Flatten, c, c * cells));
        } else {
            let channels = layers.last().map_or(0, |l| l.c_out);
            layers.push(weightless(Kind::GlobalAveragePool, channels, channels));
        }
        layers.extend([
            head1,
            fold_dense(&e.head2, None, false, true),
            fold_dense(&model.classifier.fc1, None, true, false),
            fold_dense(&model.classifier.fc2, None, false, false),
        ]);
        FloatNet { layers, fourier_weight: model.fourier_weight() }
    }
}

/// Multiply output channel `o` of a layer (weights `[c_out][taps]`, bias) by `a[o]`.
fn scale_outputs(weights: &mut [f32], bias: &mut [f32], a: &[f32]) {
    let taps = weights.len() / bias.len();
    for (o, (&a, b)) in a.iter().zip(bias.iter_mut()).enumerate() {
        *b *= a;
        weights[o * taps..(o + 1) * taps].iter_mut().for_each(|w| *w *= a);
    }
}

/// Divide the weights reading input channel `i` (channels innermost in each
/// row) by `a[i]`.
fn scale_inputs(weights: &mut [f32], a: &[f32]) {
    for (t, w) in weights.iter_mut().enumerate() {
        *w /= a[t % a.len()];
    }
}

impl FloatNet {
    /// Cross-layer range equalization (after Nagel et al. 2019, "Data-free
    /// quantization"): a ReLU commutes with a positive per-channel scale, so
    /// multiplying a tensor's channel `i` by `a_i` in the layers that write
    /// it and dividing the weights that read it by `a_i` leaves the network's
    /// function unchanged. Int8 activations have one scale per tensor, which a
    /// few wide channels set; `a_i = (R / r_i)^alpha` (`r_i` the channel's
    /// largest magnitude, `R` the tensor's, capped at 16) gives the narrow
    /// channels more of the 256 steps. `alpha` = 1 equalizes the ranges
    /// fully; less trades that against the reading layer's per-channel weight
    /// resolution. `maxima`: per tensor of the [`Graph`], each channel's
    /// largest magnitude. Scaled: every tensor a weighted layer writes
    /// through a ReLU (a block's output by its second convolution and its
    /// shortcut together); the pool, a mean, passes the factors on to its
    /// reader. Tensors in order, so each weight is divided by its input's
    /// factor before it is multiplied by its output's, as written.
    pub fn equalize(&mut self, maxima: &[Vec<f32>], alpha: f32) {
        let factors = |r: &[f32]| -> Vec<f32> {
            let top = r.iter().fold(0.0f32, |m, v| m.max(*v));
            r.iter().map(|&v| if v > 0.0 { (top / v).powf(alpha).min(16.0) } else { 1.0 }).collect()
        };
        let graph = self.wiring();
        for (t, info) in graph.tensors.iter().enumerate() {
            let writer = &self.layers[info.layer];
            // Not through a normalisation (the projection), nor where no ReLU
            // or no weights write the tensor.
            if info.z_prime || writer.projection || !writer.relu || !matches!(writer.kind, Kind::Conv | Kind::Dense) {
                continue;
            }
            let a = factors(&maxima[t]);
            let writers = [Some(info.layer), graph.steps[info.layer].adds];
            for w in writers.into_iter().flatten() {
                let l = &mut self.layers[w];
                scale_outputs(&mut l.weights, &mut l.bias, &a);
            }
            let mut readers: Vec<usize> = graph.readers(t).collect();
            while let Some(r) = readers.pop() {
                match graph.steps[r].writes {
                    // The pool (a mean) and the flatten (the map as it is, channels
                    // innermost, which is what `scale_inputs` walks) pass them on.
                    Some(pooled) if matches!(self.layers[r].kind, Kind::GlobalAveragePool | Kind::Flatten) => {
                        readers.extend(graph.readers(pooled))
                    }
                    _ => scale_inputs(&mut self.layers[r].weights, &a),
                }
            }
        }
    }
}

/// An f32 activation map, channels innermost.
#[derive(Clone, Debug, PartialEq)]
pub struct Map {
    pub side: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl FloatLayer {
    /// A convolution (or shortcut) with zero padding `k / 2`, no activation.
    pub fn conv(&self, x: &Map) -> Map {
        let (k, pad, s) = (self.k, self.k / 2, handcount_core::kernels::out_side(x.side, self.k, self.stride));
        let mut out = vec![0.0f32; s * s * self.c_out];
        for oy in 0..s {
            for ox in 0..s {
                for co in 0..self.c_out {
                    let mut acc = self.bias[co];
                    for ky in 0..k {
                        for kx in 0..k {
                            let (iy, ix) = (
                                (oy * self.stride + ky) as isize - pad as isize,
                                (ox * self.stride + kx) as isize - pad as isize,
                            );
                            if iy < 0 || ix < 0 || iy as usize >= x.side || ix as usize >= x.side {
                                continue;
                            }
                            for ci in 0..self.c_in {
                                acc += x.data[(iy as usize * x.side + ix as usize) * x.c + ci]
                                    * self.weights[((co * k + ky) * k + kx) * self.c_in + ci];
                            }
                        }
                    }
                    out[(oy * s + ox) * self.c_out + co] = acc;
                }
            }
        }
        Map { side: s, c: self.c_out, data: out }
    }

    /// A dense layer, no activation.
    pub fn dense(&self, x: &[f32]) -> Vec<f32> {
        (0..self.c_out)
            .map(|o| {
                self.bias[o]
                    + x.iter().zip(&self.weights[o * self.c_in..][..self.c_in]).map(|(a, b)| a * b).sum::<f32>()
            })
            .collect()
    }
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    for x in v {
        *x /= n;
    }
}

/// `|DFT(z)| / sqrt(N)` over all bins, in f64 (the definition, not an FFT).
pub fn fourier_term_f64(z: &[f32]) -> Vec<f32> {
    let n = z.len();
    (0..n)
        .map(|k| {
            let (mut re, mut im) = (0.0f64, 0.0f64);
            for (j, &v) in z.iter().enumerate() {
                let a = -2.0 * std::f64::consts::PI * ((j * k) % n) as f64 / n as f64;
                re += v as f64 * a.cos();
                im += v as f64 * a.sin();
            }
            ((re * re + im * im).sqrt() / (n as f64).sqrt()) as f32
        })
        .collect()
}

/// Every tensor one forward pass writes, in the order of the network's
/// [`Graph`] (what calibration takes ranges of); the logits last.
#[derive(Clone, Debug, Default)]
pub struct Trace {
    pub tensors: Vec<Vec<f32>>,
}

impl Trace {
    pub fn logits(&self) -> &[f32] {
        self.tensors.last().map_or(&[], Vec::as_slice)
    }
}

/// What flows between two layers: a map, or a vector after the pool.
#[derive(Clone, Debug, PartialEq)]
pub enum Activation {
    Map(Map),
    Vector(Vec<f32>),
}

impl Activation {
    /// Tensor `t` of `graph` holding `data`.
    pub fn of(graph: &Graph, t: usize, data: Vec<f32>) -> Activation {
        let info = &graph.tensors[t];
        if graph.is_map(t) {
            Activation::Map(Map { side: info.side, c: info.channels, data })
        } else {
            Activation::Vector(data)
        }
    }

    fn values(&self) -> &[f32] {
        match self {
            Activation::Map(m) => &m.data,
            Activation::Vector(v) => v,
        }
    }
}

/// The network input from four RGB8 views tiled 2x2, normalised as training
/// does: `(v / 255 - MEAN) / STD`.
pub fn tiled_input(views: &[Vec<u8>; 4], view_side: usize) -> Map {
    use crate::train::data::{MEAN, STD};
    let side = 2 * view_side;
    let mut data = vec![0.0f32; side * side * 3];
    for v in handcount_core::View::ALL {
        let (col, row) = v.tile();
        let px = &views[v.index()];
        for y in 0..view_side {
            for x in 0..view_side {
                for ch in 0..3 {
                    let value = px[(y * view_side + x) * 3 + ch] as f32;
                    data[((row * view_side + y) * side + col * view_side + x) * 3 + ch] = (value / 255.0 - MEAN) / STD;
                }
            }
        }
    }
    Map { side, c: 3, data }
}

impl FloatNet {
    /// Forward pass of one tiled input, keeping every tensor.
    pub fn trace(&self, x: &Map) -> Trace {
        self.run_from(0, Activation::Map(x.clone()))
    }

    /// The layers from `first` on, fed `x` (what layer `first` reads): the
    /// tensors they write, e.g. to see what one tensor's int8 version
    /// costs when everything after it is float. Start only at a
    /// [`Graph::handovers`] tensor's next layer: a shortcut pending from
    /// before `first` is not replayed. On a list [`Graph::check`] refuses
    /// the trace stops where the list stops making sense (a map where a
    /// vector belongs), so its last tensor is then not the logits.
    pub fn run_from(&self, first: usize, mut x: Activation) -> Trace {
        let graph_steps = self.wiring().steps;
        let mut t = Trace::default();
        let mut pending: Option<(usize, Map)> = None;
        for (i, l) in self.layers.iter().enumerate().skip(first) {
            let step = graph_steps[i];
            x = match (l.kind, &x) {
                (Kind::Shortcut, Activation::Map(m)) => {
                    pending = Some((i, l.conv(m)));
                    continue;
                }
                (Kind::Conv, Activation::Map(m)) => {
                    let mut out = l.conv(m);
                    if let Some((_, sc)) = pending.take_if(|(j, _)| step.adds == Some(*j)) {
                        // Same length: the shortcut has the adder's stride and width (checked).
                        out.data.iter_mut().zip(&sc.data).for_each(|(o, s)| *o += s);
                    }
                    if l.relu {
                        relu(&mut out.data);
                    }
                    Activation::Map(out)
                }
                (Kind::GlobalAveragePool, Activation::Map(m)) => {
                    let positions = (m.side * m.side) as f32;
                    let mut pooled = vec![0.0f32; m.c];
                    for px in m.data.chunks_exact(m.c) {
                        pooled.iter_mut().zip(px).for_each(|(p, v)| *p += v);
                    }
                    pooled.iter_mut().for_each(|p| *p /= positions);
                    Activation::Vector(pooled)
                }
                (Kind::Flatten, Activation::Map(m)) => Activation::Vector(m.data.clone()),
                (Kind::Dense, Activation::Vector(v)) => {
                    let mut h = l.dense(v);
                    if l.relu {
                        relu(&mut h);
                    }
                    Activation::Vector(h)
                }
                // A map where a vector belongs or the reverse: not a
                // network ([`Graph::check`]).
                _ => break,
            };
            t.tensors.push(x.values().to_vec());
            if l.projection {
                let mut z = x.values().to_vec();
                normalize(&mut z);
                let f = fourier_term_f64(&z);
                let mut u: Vec<f32> = z.iter().zip(&f).map(|(z, f)| z + self.fourier_weight * f).collect();
                normalize(&mut u);
                t.tensors.push(u.clone());
                x = Activation::Vector(u);
            }
        }
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::Backend;

    #[test]
    fn the_folded_network_computes_what_burn_computes() {
        let device = Backend::Flex.device();
        device.seed(3);
        let model = CountModel::new(6, &device);
        // Move the batch-norm statistics away from (0, 1) so the folding matters.
        for _ in 0..3 {
            let x = Tensor::<4>::random([4, 3, 32, 32], burn::tensor::Distribution::Normal(0.3, 1.5), &device);
            let _ = model.embedder.project(x);
        }
        model.embedder.sync_running_stats();
        let views: [Vec<u8>; 4] =
            std::array::from_fn(|v| (0..16 * 16 * 3).map(|i| ((i * 7 + v * 50) % 256) as u8).collect());
        let input = tiled_input(&views, 16);
        // Burn wants [1, 3, H, W] from the channels-innermost map.
        let mut chw = vec![0.0f32; input.data.len()];
        for p in 0..32 * 32 {
            for c in 0..3 {
                chw[c * 32 * 32 + p] = input.data[p * 3 + c];
            }
        }
        let inner = device.clone().inner();
        let x = Tensor::<4>::from_data(TensorData::new(chw, [1, 3, 32, 32]), &inner);
        let burn_logits = values(model.valid().forward(x));
        let net = FloatNet::fold(&model);
        let ours = net.trace(&input).logits().to_vec();
        assert_eq!(ours.len(), 6);
        for (a, b) in ours.iter().zip(&burn_logits) {
            assert!((a - b).abs() < 1e-3 * (1.0 + b.abs()), "{ours:?} vs {burn_logits:?}");
        }
    }

    #[test]
    fn equalization_leaves_the_function_unchanged() {
        let device = Backend::Flex.device();
        device.seed(5);
        let net = FloatNet::fold(&CountModel::new(6, &device));
        let views: [Vec<u8>; 4] =
            std::array::from_fn(|v| (0..16 * 16 * 3).map(|i| ((i * 11 + v * 70) % 256) as u8).collect());
        let input = tiled_input(&views, 16);
        let before = net.trace(&input);
        // Uneven made-up channel ranges, so every factor differs from 1.
        let maxima: Vec<Vec<f32>> = net
            .graph(16)
            .tensors
            .iter()
            .map(|t| (0..t.channels).map(|i| 0.5 + (i * 7 % 13) as f32).collect())
            .collect();
        let mut eq = net.clone();
        eq.equalize(&maxima, 1.0);
        assert_ne!(eq.layers[0].weights, net.layers[0].weights);
        let after = eq.trace(&input);
        for (a, b) in after.logits().iter().zip(before.logits()) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{:?} vs {:?}", after.logits(), before.logits());
        }
        // Inside, the stem's channel c is scaled by (12.5 / maxima[0][c]).min(16).
        let (c, stem) = (1, net.layers[0].c_out);
        let a = (12.5f32 / maxima[0][c]).min(16.0);
        for (x, y) in after.tensors[0].iter().skip(c).step_by(stem).zip(before.tensors[0].iter().skip(c).step_by(stem))
        {
            assert!((x - a * y).abs() < 1e-3 * (1.0 + x.abs()));
        }
    }

    #[test]
    fn the_trace_holds_the_tensors_the_graph_lists() {
        let device = Backend::Flex.device();
        device.seed(7);
        let net = FloatNet::fold(&CountModel::new(6, &device));
        let views: [Vec<u8>; 4] = std::array::from_fn(|v| vec![(40 * v) as u8; 16 * 16 * 3]);
        let trace = net.trace(&tiled_input(&views, 16));
        let graph = net.graph(16);
        assert_eq!(trace.tensors.len(), graph.tensors.len());
        for (t, info) in trace.tensors.iter().zip(&graph.tensors) {
            assert_eq!(t.len(), info.channels * info.side * info.side, "{}", info.name);
        }
        // From a handover on, the float pass computes what the whole pass did.
        for h in graph.handovers().into_iter().filter(|&h| h < graph.logits()) {
            let x = Activation::of(&graph, h, trace.tensors[h].clone());
            let rest = net.run_from(graph.tensors[h].layer + 1, x);
            assert_eq!(rest.logits(), trace.logits(), "handover at {}", graph.tensors[h].name);
        }
    }

    #[test]
    fn the_f64_fourier_term_matches_the_core_fft() {
        let z: Vec<f32> = (0..128).map(|i| ((i * 13 % 17) as f32 - 8.0) / 20.0).collect();
        let f = fourier_term_f64(&z);
        let g = handcount_core::fourier::fourier_term(&z.clone().try_into().unwrap());
        for (a, b) in f.iter().zip(&g) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
}
