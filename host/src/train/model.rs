//! The counting network: a small residual CNN encoder over the 2x2-tiled
//! views, a projection head, the Fourier term, and a dense classifier.
//!
//! ```text
//! tiled views [3, 2S, 2S] -> encoder -> h [FEATURES]
//!   -> projection head (MLP) -> z = normalize(.) [PROJECTION]
//!   -> z' = normalize(w0 * z + w1 * F(z))          (the Fourier term, see `loss`)
//!   stage 1: supervised contrastive loss on z'
//!   stage 2: classifier(z') -> logits over counts 0..=max, encoder+head frozen
//! ```
//! The classifier reads `z'`, so the Fourier term is part of inference and the
//! core computes it too (an FFT of a power-of-two vector, `PROJECTION`).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AdaptiveAvgPool2d, AdaptiveAvgPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig, Linear, LinearConfig, PaddingConfig2d, Relu};
use burn::prelude::*;

/// Length of the encoder's feature vector (a power of two).
pub const FEATURES: usize = 64;
/// Length of the projection (a power of two: the core FFTs it).
pub const PROJECTION: usize = 128;

/// Channels of the stem and the three residual stages.
pub const WIDTHS: [usize; 4] = [16, 24, 48, 64];

/// Whether strided 1x1 convolutions take [`ConvBn::conv_forward`]'s direct path (the profile compares both).
pub static FAST_STRIDED_1X1: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// conv 3x3 (+ batch norm) with the given stride, "same" padding.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub(crate) conv: Conv2d,
    pub(crate) bn: BatchNorm,
}

impl ConvBn {
    fn new(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        let pad = kernel / 2;
        ConvBn {
            conv: Conv2dConfig::new([c_in, c_out], [kernel, kernel])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                .with_bias(false)
                .init(device),
            bn: BatchNormConfig::new(c_out).init(device),
        }
    }

    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.bn.forward(self.conv_forward(x))
    }

    /// The convolution. A strided 1x1 convolution is computed as the 1x1
    /// convolution of every `stride`-th pixel: the same numbers, and on the
    /// flex backend it takes the direct matrix-product path instead of im2col
    /// (`examples/step_profile`).
    pub(crate) fn conv_forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [k, _] = self.conv.kernel_size;
        let [s, _] = self.conv.stride;
        if k == 1 && s > 1 && FAST_STRIDED_1X1.load(std::sync::atomic::Ordering::Relaxed) {
            let x = x.slice(burn::tensor::s![.., .., ..;s as isize, ..;s as isize]);
            let options = burn::tensor::ops::ConvOptions::new([1, 1], [0, 0], [1, 1], 1);
            return burn::tensor::module::conv2d(
                x,
                self.conv.weight.val(),
                self.conv.bias.as_ref().map(|b| b.val()),
                options,
            );
        }
        self.conv.forward(x)
    }

    fn sync(&self) {
        self.bn.running_mean.value_sync();
        self.bn.running_var.value_sync();
    }
}

/// A residual block that halves the resolution: two 3x3 convs, 1x1 shortcut.
#[derive(Module, Debug)]
pub struct DownBlock {
    pub(crate) conv1: ConvBn,
    pub(crate) conv2: ConvBn,
    pub(crate) shortcut: ConvBn,
    relu: Relu,
}

impl DownBlock {
    fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        DownBlock {
            conv1: ConvBn::new(c_in, c_out, 3, 2, device),
            conv2: ConvBn::new(c_out, c_out, 3, 1, device),
            shortcut: ConvBn::new(c_in, c_out, 1, 2, device),
            relu: Relu::new(),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.relu.forward(self.conv1.forward(x.clone()));
        let y = self.conv2.forward(y);
        self.relu.forward(y + self.shortcut.forward(x))
    }
}

/// The CNN encoder: stem (stride 2) and three down blocks, global average pool.
#[derive(Module, Debug)]
pub struct Encoder {
    pub(crate) stem: ConvBn,
    pub(crate) blocks: Vec<DownBlock>,
    pool: AdaptiveAvgPool2d,
    relu: Relu,
}

impl Encoder {
    pub fn new(device: &Device) -> Self {
        let blocks = (0..3).map(|i| DownBlock::new(WIDTHS[i], WIDTHS[i + 1], device)).collect();
        Encoder {
            stem: ConvBn::new(3, WIDTHS[0], 3, 2, device),
            blocks,
            pool: AdaptiveAvgPool2dConfig::new([1, 1]).init(),
            relu: Relu::new(),
        }
    }

    /// Apply batch norm's last pending running-statistics update. Burn keeps
    /// the newest update aside until the next one, so a record taken without
    /// this misses one step (a resumed run would then drift from the whole one).
    pub fn sync_running_stats(&self) {
        self.stem.sync();
        for b in &self.blocks {
            b.conv1.sync();
            b.conv2.sync();
            b.shortcut.sync();
        }
    }

    /// The id of the stem convolution's weights (tests compare gradients by it).
    pub fn stem_weight_id(&self) -> burn::module::ParamId {
        self.stem.conv.weight.id
    }

    /// `[B, 3, H, W]` -> `[B, FEATURES]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let mut y = self.relu.forward(self.stem.forward(x));
        for b in &self.blocks {
            y = b.forward(y);
        }
        self.pool.forward(y).flatten(1, 3)
    }
}

/// Encoder, projection head and the Fourier term: the part stage 1 trains.
#[derive(Module, Debug)]
pub struct Embedder {
    pub encoder: Encoder,
    pub(crate) head1: Linear,
    /// Batch norm inside the head centres the all-positive pooled features
    /// across the batch; without it the projections start nearly parallel and
    /// SupCon sits on its collapsed plateau, ln(M - 1).
    pub(crate) head_bn: BatchNorm,
    pub(crate) head2: Linear,
    relu: Relu,
}

impl Embedder {
    pub fn new(device: &Device) -> Self {
        Embedder {
            encoder: Encoder::new(device),
            head1: LinearConfig::new(FEATURES, PROJECTION).init(device),
            head_bn: BatchNormConfig::new(PROJECTION).init(device),
            head2: LinearConfig::new(PROJECTION, PROJECTION).init(device),
            relu: Relu::new(),
        }
    }

    /// Apply every batch norm's pending running-statistics update (see
    /// [`Encoder::sync_running_stats`]).
    pub fn sync_running_stats(&self) {
        self.encoder.sync_running_stats();
        self.head_bn.running_mean.value_sync();
        self.head_bn.running_var.value_sync();
    }

    /// A copy whose batch norms update their running statistics with
    /// `momentum` (the statistics themselves are shared with `self`).
    pub fn with_bn_momentum(&self, momentum: f64) -> Embedder {
        let mut e = self.clone();
        e.encoder.stem.bn.momentum = momentum;
        for b in &mut e.encoder.blocks {
            for c in [&mut b.conv1, &mut b.conv2, &mut b.shortcut] {
                c.bn.momentum = momentum;
            }
        }
        e.head_bn.momentum = momentum;
        e
    }

    /// The projection head on pooled features: `[B, FEATURES]` -> `[B, PROJECTION]`.
    pub fn head(&self, h: Tensor<2>) -> Tensor<2> {
        self.head2.forward(self.relu.forward(self.head_bn.forward(self.head1.forward(h))))
    }

    /// The L2-normalised projection `z`, `[B, PROJECTION]`.
    pub fn project(&self, x: Tensor<4>) -> Tensor<2> {
        super::loss::l2_normalize(self.head(self.encoder.forward(x)))
    }
}

/// Dense classifier over `z'`: hidden layer with dropout, logits over counts.
#[derive(Module, Debug)]
pub struct Classifier {
    pub(crate) fc1: Linear,
    dropout: Dropout,
    pub(crate) fc2: Linear,
    relu: Relu,
}

impl Classifier {
    pub fn new(classes: usize, device: &Device) -> Self {
        Classifier {
            fc1: LinearConfig::new(PROJECTION, 64).init(device),
            dropout: DropoutConfig::new(0.2).init(),
            fc2: LinearConfig::new(64, classes).init(device),
            relu: Relu::new(),
        }
    }

    pub fn forward(&self, z: Tensor<2>) -> Tensor<2> {
        self.fc2.forward(self.dropout.forward(self.relu.forward(self.fc1.forward(z))))
    }
}

/// The whole counting model.
#[derive(Module, Debug)]
pub struct CountModel {
    pub embedder: Embedder,
    pub classifier: Classifier,
}

impl CountModel {
    pub fn new(classes: usize, device: &Device) -> Self {
        CountModel { embedder: Embedder::new(device), classifier: Classifier::new(classes, device) }
    }

    /// Logits over counts for a batch of tiled inputs.
    pub fn forward(&self, x: Tensor<4>, fourier_weight: f32) -> Tensor<2> {
        let z = self.embedder.project(x);
        self.classifier.forward(super::loss::fourier_features(z, fourier_weight))
    }
}

/// Multiply-accumulates of one forward pass of the encoder, projection head and
/// classifier at input side `side` (the tiled image), by counting each layer.
pub fn macs(side: usize, classes: usize) -> u64 {
    let mut total = 0u64;
    let conv =
        |out_side: usize, c_in: usize, c_out: usize, k: usize| (out_side * out_side * c_out * c_in * k * k) as u64;
    let mut s = side.div_ceil(2);
    total += conv(s, 3, WIDTHS[0], 3);
    for i in 0..3 {
        let (ci, co) = (WIDTHS[i], WIDTHS[i + 1]);
        s = s.div_ceil(2);
        total += conv(s, ci, co, 3) + conv(s, co, co, 3) + conv(s, ci, co, 1);
    }
    total += (FEATURES * PROJECTION + PROJECTION * PROJECTION) as u64;
    total += (PROJECTION * 64 + 64 * classes) as u64;
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_direct_strided_1x1_path_computes_the_strided_convolution() {
        let device = Device::flex();
        let c = ConvBn::new(5, 7, 1, 2, &device);
        for side in [8, 9] {
            let x = Tensor::<4>::random([2, 5, side, side], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let direct = c.conv_forward(x.clone());
            let reference = c.conv.forward(x);
            assert_eq!(direct.dims(), reference.dims());
            let diff = (direct - reference).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "largest difference {diff}");
        }
    }
}
