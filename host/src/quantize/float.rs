//! The trained network with batch norm folded into the layers before it, as
//! plain f32 arrays in the int8 layouts, and a plain f32 forward pass over it
//! (calibration reads its activations; a test checks it against Burn).

use crate::train::model::{ConvBn, CountModel, PROJECTION};
use burn::nn::{BatchNorm, Linear};
use burn::prelude::*;

/// A convolution with batch norm folded in: weights `[c_out][k][k][c_in]`.
#[derive(Clone, Debug)]
pub struct FloatConv {
    pub k: usize,
    pub stride: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// A dense layer (batch norm folded in where one follows): weights `[c_out][c_in]`.
#[derive(Clone, Debug)]
pub struct FloatDense {
    pub c_in: usize,
    pub c_out: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// One residual down block.
#[derive(Clone, Debug)]
pub struct FloatBlock {
    pub shortcut: FloatConv,
    pub conv1: FloatConv,
    pub conv2: FloatConv,
}

/// The folded network.
#[derive(Clone, Debug)]
pub struct FloatNet {
    pub stem: FloatConv,
    pub blocks: Vec<FloatBlock>,
    /// Linear 64 -> 128 with the head's batch norm folded in (ReLU after).
    pub head1: FloatDense,
    /// Linear 128 -> 128: the projection before normalisation.
    pub head2: FloatDense,
    pub fc1: FloatDense,
    pub fc2: FloatDense,
    pub fourier_weight: f32,
}

impl FloatNet {
    /// Every weight and bias is a finite number (a run that diverged to NaN
    /// has saved weights that would quantize to a blob of zeros).
    pub fn is_finite(&self) -> bool {
        let convs = [&self.stem].into_iter().chain(self.blocks.iter().flat_map(|b| [&b.shortcut, &b.conv1, &b.conv2]));
        let dense = [&self.head1, &self.head2, &self.fc1, &self.fc2];
        convs.flat_map(|c| c.weights.iter().chain(&c.bias)).all(|v| v.is_finite())
            && dense.iter().flat_map(|d| d.weights.iter().chain(&d.bias)).all(|v| v.is_finite())
            && self.fourier_weight.is_finite()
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

fn fold_conv(c: &ConvBn) -> FloatConv {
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
    FloatConv { k, stride: c.conv.stride[0], c_in, c_out, weights, bias }
}

fn fold_dense(l: &Linear, bn: Option<&BatchNorm>) -> FloatDense {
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
    FloatDense { c_in, c_out, weights, bias: (0..c_out).map(|o| b[o] * scale[o] + shift[o]).collect() }
}

impl FloatNet {
    /// Fold a trained model (its batch-norm running statistics) into plain layers.
    pub fn fold(model: &CountModel) -> FloatNet {
        let e = &model.embedder;
        FloatNet {
            stem: fold_conv(&e.encoder.stem),
            blocks: e
                .encoder
                .blocks
                .iter()
                .map(|b| FloatBlock {
                    shortcut: fold_conv(&b.shortcut),
                    conv1: fold_conv(&b.conv1),
                    conv2: fold_conv(&b.conv2),
                })
                .collect(),
            head1: fold_dense(&e.head1, Some(&e.head_bn)),
            head2: fold_dense(&e.head2, None),
            fc1: fold_dense(&model.classifier.fc1, None),
            fc2: fold_dense(&model.classifier.fc2, None),
            fourier_weight: model.fourier_weight(),
        }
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
    /// resolution. `maxima`: per tensor of a [`Trace`] (in
    /// [`Trace::layers`] order), each channel's largest magnitude. Scaled:
    /// the stem's output, each block's inner and output tensors, and the two
    /// hidden dense layers (not the projection, which is normalised).
    pub fn equalize(&mut self, maxima: &[Vec<f32>], alpha: f32) {
        let factors = |r: &[f32]| -> Vec<f32> {
            let top = r.iter().fold(0.0f32, |m, v| m.max(*v));
            r.iter().map(|&v| if v > 0.0 { (top / v).powf(alpha).min(16.0) } else { 1.0 }).collect()
        };
        let (b, o) = (self.blocks.len(), TraceOrder { blocks: self.blocks.len() });
        let a = factors(&maxima[TraceOrder::STEM]);
        scale_outputs(&mut self.stem.weights, &mut self.stem.bias, &a);
        let mut input_factors = a;
        for i in 0..b {
            let block = &mut self.blocks[i];
            scale_inputs(&mut block.conv1.weights, &input_factors);
            scale_inputs(&mut block.shortcut.weights, &input_factors);
            let inner = factors(&maxima[o.block_inner(i)]);
            scale_outputs(&mut block.conv1.weights, &mut block.conv1.bias, &inner);
            scale_inputs(&mut block.conv2.weights, &inner);
            let out = factors(&maxima[o.block_out(i)]);
            scale_outputs(&mut block.conv2.weights, &mut block.conv2.bias, &out);
            scale_outputs(&mut block.shortcut.weights, &mut block.shortcut.bias, &out);
            input_factors = out;
        }
        // The pool is a mean: the last block's factors reach head1 as they are.
        scale_inputs(&mut self.head1.weights, &input_factors);
        let h = factors(&maxima[o.head1()]);
        scale_outputs(&mut self.head1.weights, &mut self.head1.bias, &h);
        scale_inputs(&mut self.head2.weights, &h);
        let f = factors(&maxima[o.fc1()]);
        scale_outputs(&mut self.fc1.weights, &mut self.fc1.bias, &f);
        scale_inputs(&mut self.fc2.weights, &f);
    }
}

/// An f32 activation map, channels innermost.
#[derive(Clone, Debug, PartialEq)]
pub struct Map {
    pub side: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl FloatConv {
    pub fn out_side(&self, side: usize) -> usize {
        handcount_core::kernels::out_side(side, self.k, self.stride)
    }

    pub fn forward(&self, x: &Map) -> Map {
        let (k, pad, s) = (self.k, self.k / 2, self.out_side(x.side));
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
}

impl FloatDense {
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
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

/// Every intermediate tensor of one forward pass, in execution order (what
/// calibration takes ranges of).
#[derive(Clone, Debug, Default)]
pub struct Trace {
    pub stem: Vec<f32>,
    /// Per block: conv1's output (after ReLU) and the block's output.
    pub blocks: Vec<(Vec<f32>, Vec<f32>)>,
    pub pooled: Vec<f32>,
    pub head1: Vec<f32>,
    /// The projection before normalisation.
    pub projection: Vec<f32>,
    /// `z'`, the classifier input.
    pub z_prime: Vec<f32>,
    pub fc1: Vec<f32>,
    pub logits: Vec<f32>,
}

impl Trace {
    /// Every layer's output with its name, in the order of
    /// [`super::reference::trace`].
    pub fn layers(&self) -> Vec<(String, &[f32])> {
        let mut v: Vec<(String, &[f32])> = vec![("stem".into(), &self.stem)];
        for (i, (a, out)) in self.blocks.iter().enumerate() {
            v.push((format!("block{}.conv1", i + 1), a));
            v.push((format!("block{}.out", i + 1), out));
        }
        v.push(("pool".into(), &self.pooled));
        v.push(("head1".into(), &self.head1));
        v.push(("projection".into(), &self.projection));
        v.push(("z'".into(), &self.z_prime));
        v.push(("fc1".into(), &self.fc1));
        v.push(("logits".into(), &self.logits));
        v
    }
}

/// Where each tensor sits in the order of [`Trace::layers`] (and of
/// [`super::net::QuantNet::grid`], which stops before the logits) for a
/// network of `blocks` residual blocks: the one place that order is spelled
/// out as indices.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TraceOrder {
    pub blocks: usize,
}

impl TraceOrder {
    pub const STEM: usize = 0;
    /// Block `i`'s conv1 output.
    pub fn block_inner(self, i: usize) -> usize {
        1 + 2 * i
    }
    /// Block `i`'s output.
    pub fn block_out(self, i: usize) -> usize {
        2 + 2 * i
    }
    /// Block `i`'s input: the stem's output or the block before's.
    pub fn block_in(self, i: usize) -> usize {
        if i == 0 { Self::STEM } else { self.block_out(i - 1) }
    }
    pub fn pool(self) -> usize {
        1 + 2 * self.blocks
    }
    pub fn head1(self) -> usize {
        2 + 2 * self.blocks
    }
    pub fn projection(self) -> usize {
        3 + 2 * self.blocks
    }
    pub fn z_prime(self) -> usize {
        4 + 2 * self.blocks
    }
    pub fn fc1(self) -> usize {
        5 + 2 * self.blocks
    }
    /// The last; also the number of tensors before it.
    pub fn logits(self) -> usize {
        6 + 2 * self.blocks
    }
    /// Every tensor's name, as [`Trace::layers`] gives them.
    pub fn names(self) -> Vec<String> {
        let t = Trace { blocks: vec![(vec![], vec![]); self.blocks], ..Trace::default() };
        t.layers().into_iter().map(|(n, _)| n).collect()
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
    /// The channel count of each tensor of a [`Trace`], in the order of
    /// [`Trace::layers`].
    pub fn traced_channels(&self) -> Vec<usize> {
        let mut c = vec![self.stem.c_out];
        for b in &self.blocks {
            c.extend([b.conv1.c_out, b.conv2.c_out]);
        }
        c.extend([self.head1.c_in, self.head1.c_out, self.head2.c_out, self.fc1.c_in, self.fc1.c_out, self.fc2.c_out]);
        c
    }

    /// Forward pass of one tiled input, keeping every intermediate.
    pub fn trace(&self, x: &Map) -> Trace {
        let mut t = Trace::default();
        let mut y = self.stem.forward(x);
        relu(&mut y.data);
        t.stem = y.data.clone();
        self.blocks_from(0, y, &mut t);
        t
    }

    /// The rest of [`FloatNet::trace`] from the input `y` of block `first`
    /// (the stem's output for 0) on, e.g. to see what one layer's int8
    /// output costs when everything after it is float.
    pub fn blocks_from(&self, first: usize, mut y: Map, t: &mut Trace) {
        t.blocks.truncate(first);
        for b in &self.blocks[first.min(self.blocks.len())..] {
            let mut a = b.conv1.forward(&y);
            relu(&mut a.data);
            let mut out = b.conv2.forward(&a);
            let sc = b.shortcut.forward(&y);
            for (o, s) in out.data.iter_mut().zip(&sc.data) {
                *o += s;
            }
            relu(&mut out.data);
            t.blocks.push((a.data, out.data.clone()));
            y = out;
        }
        let positions = (y.side * y.side) as f32;
        let mut pooled = vec![0.0f32; y.c];
        for px in y.data.chunks_exact(y.c) {
            for (p, v) in pooled.iter_mut().zip(px) {
                *p += v;
            }
        }
        pooled.iter_mut().for_each(|p| *p /= positions);
        self.head(pooled, t);
    }

    /// The vector part of [`FloatNet::trace`], from the pooled features on.
    pub fn head(&self, pooled: Vec<f32>, t: &mut Trace) {
        t.pooled = pooled;
        let mut h = self.head1.forward(&t.pooled);
        relu(&mut h);
        t.head1 = h;
        t.projection = self.head2.forward(&t.head1);
        let mut z = t.projection.clone();
        normalize(&mut z);
        let f = fourier_term_f64(&z);
        let mut u: Vec<f32> = z.iter().zip(&f).map(|(z, f)| z + self.fourier_weight * f).collect();
        normalize(&mut u);
        debug_assert_eq!(u.len(), PROJECTION);
        self.classify(u, t);
    }

    /// The classifier part of [`FloatNet::trace`], from z' on.
    pub fn classify(&self, z_prime: Vec<f32>, t: &mut Trace) {
        t.z_prime = z_prime;
        let mut h = self.fc1.forward(&t.z_prime);
        relu(&mut h);
        t.fc1 = h;
        t.logits = self.fc2.forward(&t.fc1);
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
        let ours = net.trace(&input).logits;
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
        let maxima: Vec<Vec<f32>> =
            net.traced_channels().iter().map(|&c| (0..c).map(|i| 0.5 + (i * 7 % 13) as f32).collect()).collect();
        let mut eq = net.clone();
        eq.equalize(&maxima, 1.0);
        assert_ne!(eq.stem.weights, net.stem.weights);
        let after = eq.trace(&input);
        for (a, b) in after.logits.iter().zip(&before.logits) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{:?} vs {:?}", after.logits, before.logits);
        }
        // Inside, the stem's channel c is scaled by (12.5 / maxima[0][c]).min(16).
        let c = 1;
        let a = (12.5f32 / maxima[0][c]).min(16.0);
        for (x, y) in
            after.stem.iter().skip(c).step_by(net.stem.c_out).zip(before.stem.iter().skip(c).step_by(net.stem.c_out))
        {
            assert!((x - a * y).abs() < 1e-3 * (1.0 + x.abs()));
        }
    }

    #[test]
    fn the_trace_order_names_the_tensors_trace_layers_lists() {
        let o = TraceOrder { blocks: 3 };
        let names = o.names();
        assert_eq!(names.len(), o.logits() + 1);
        let at = |i: usize| names[i].as_str();
        assert_eq!(at(TraceOrder::STEM), "stem");
        assert_eq!(
            (at(o.block_inner(1)), at(o.block_out(1)), at(o.block_in(2))),
            ("block2.conv1", "block2.out", "block2.out")
        );
        assert_eq!(at(o.block_in(0)), "stem");
        let tail = [o.pool(), o.head1(), o.projection(), o.z_prime(), o.fc1(), o.logits()].map(at);
        assert_eq!(tail, ["pool", "head1", "projection", "z'", "fc1", "logits"]);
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
