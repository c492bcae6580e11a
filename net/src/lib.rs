#![cfg_attr(not(any(feature = "train-kernels", feature = "model-file")), no_std)]
//! The counting network: a small residual CNN encoder over the 2x2-tiled
//! views, a projection head, the Fourier term, and a dense classifier.
//!
//! ```text
//! tiled views [3, 2S, 2S] -> encoder -> h [FEATURES]
//!   -> projection head (MLP) -> z = normalize(.) [PROJECTION]
//!   -> z' = normalize(w0 * z + w1 * F(z))          (the Fourier term, below)
//!   stage 1: supervised contrastive loss on z'
//!   stage 2: classifier(z') -> logits over counts 0..=max, encoder+head frozen
//! ```
//! The classifier reads `z'`, so the Fourier term is part of inference and the
//! core computes it too (an FFT of a power-of-two vector, `PROJECTION`).
//!
//! This crate is the network's one definition: host training trains it (with
//! std, the flex backend, ndarray as a feature, and autodiff, which the host
//! turns on), quantization folds it into the int8 blob, and the float edge
//! image (`firmware/float-image/`) runs it without std. It turns on no Burn
//! backend and no std itself, except with the `train-kernels` feature (the
//! host's): [`train_kernels`], training's convolutions and batch norms on
//! flex with backward passes of our own, which needs std, flex and autodiff.
//!
//! # The input
//! Each view's 8-bit RGB pixels become `(x / 255 - MEAN) / STD` per channel,
//! channel-major, the four views tiled 2x2 (`handcount_core::View::tile`'s
//! places; [`put_view`]).
//!
//! # The Fourier term
//! `F(z)_k = |sum_n z_n exp(-2 pi i k n / N)| / sqrt(N)` for `k = 0..N`: the
//! magnitude of the DFT of the projection, over all `N` bins. For a real `z` that
//! is the magnitude of the real FFT (bins `0..=N/2`) mirrored to length `N`
//! (`|X[N-k]| = |X[k]|`), so it adds to `z` element by element. Why this one:
//! it is real, so `z' = w0*z + w1*F(z)` needs no choice of how to fold complex
//! numbers; it is invariant to circular shifts of `z`, so it adds a view of the
//! projection's *pattern* rather than its coordinates; and the `1/sqrt(N)`
//! makes `|F(z)| = |z|` (Parseval), so `w0` and `w1` weigh like against like.
//! `w0 = 1`; `w1` is `--fourier-weight` (0 gives plain SupCon). `z'` is
//! L2-normalised again before the loss. Here `F` is two matrix products with
//! fixed cosine and sine tables, which differentiate on every backend; the core
//! computes the same numbers with an FFT.

use burn::config::Config;
use burn::module::Module;
use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AdaptiveAvgPool2d, AdaptiveAvgPool2dConfig};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{
    BatchNorm, BatchNormConfig, Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig,
    PaddingConfig2d, Relu,
};
use burn::prelude::*;

extern crate alloc;
use alloc::vec;
use alloc::vec::Vec;

#[cfg(feature = "train-kernels")]
pub mod train_kernels;

#[path = "metadata_key.rs"]
mod metadata_key;
pub use metadata_key::NET_CONFIG_KEY;
#[cfg(feature = "model-file")]
pub mod model_file;

/// Length of the projection (a power of two: the core FFTs it, at this length).
pub const PROJECTION: usize = 128;

/// Total stride of the encoder (the stem and the three stages halve the
/// side each): its last map has one cell per `OUTPUT_STRIDE` x
/// `OUTPUT_STRIDE` input pixels, 4 x 4 cells a 64 px view.
pub const OUTPUT_STRIDE: usize = 16;

/// What fixes the network's shape and what its weights mean. A model is built
/// from it ([`NetConfig::init`]) and saved with it (the host writes it into
/// the burnpack's metadata), so a `model.bpk` needs nothing beside it.
#[derive(Config, Debug)]
pub struct NetConfig {
    /// Counts the classifier tells apart: 0..classes.
    pub classes: usize,
    /// Side of each view the model was trained on (the tiled input is twice
    /// that). The convolutions run at any size; the weights mean this one.
    #[config(default = 64)]
    pub view_size: usize,
    /// Channels of the stem and the three residual stages; the last is the
    /// encoder's feature length. The stem's width sizes the core's arena
    /// (`handcount_core::forward::WIDE_LEN`), the others its flash and plan.
    #[config(default = "[16, 24, 48, 64]")]
    pub widths: [usize; 4],
    /// Units of the classifier's hidden layer.
    #[config(default = 64)]
    pub hidden: usize,
    /// `w1` of `z' = z + w1 * F(z)` (0: plain SupCon).
    #[config(default = 0.5)]
    pub fourier_weight: f32,
    /// Dropout before the classifier's last layer (training only).
    #[config(default = 0.2)]
    pub dropout: f64,
    /// Side of the grid of average pools over the encoder's last map. 1: one
    /// average over the whole tiled image (the paper's), so every view's
    /// evidence is summed before the head sees it; 2: one average per view
    /// (the 2x2 tiles), concatenated channel-major (`c * 4 + tile`), so the
    /// head can weigh one view against another. `None` (what model files
    /// written before this setting read as): 1. Read it by [`Self::grid`].
    #[config(default = "None")]
    pub pool_grid: Option<usize>,
    /// 0: the last map is average-pooled (above). More: a 1x1 convolution
    /// (batch norm, ReLU) narrows the last map to this many channels and
    /// the whole map is flattened instead of pooled, so the head sees where
    /// in which view each thing is. The cameras are fixed to the hand, so an
    /// object's place in one view fixes where it can be in another, and a
    /// dense layer over all cells can learn that correspondence. `None`
    /// (older model files): 0. Read it by [`Self::spatial`].
    #[config(default = "None")]
    pub spatial_channels: Option<usize>,
    /// 0: none. More: this many transformer encoder blocks (pre-norm,
    /// [`ATTENTION_HEADS`] heads, learned position embeddings) over the
    /// cells of the last map before its average, so that every cell, which
    /// sees one view, attends to the cells of the other views where the same
    /// object would show. Float only (the core has no attention). `None`
    /// (older model files): 0. Read it by [`Self::attention`].
    #[config(default = "None")]
    pub attention_layers: Option<usize>,
    /// Residual blocks at stride 1 after each of the three down blocks, of
    /// that stage's width: a deeper encoder at the same maps. Each is a
    /// [`DownBlock`] at stride 1, its 1x1 shortcut learned, the block shape
    /// the core already runs. `None` (older model files): none. Read it by
    /// [`Self::depth`].
    #[config(default = "None")]
    pub extra_blocks: Option<[usize; 3]>,
}

/// Heads of the attention across the last map's cells ([`NetConfig::attention_layers`]).
pub const ATTENTION_HEADS: usize = 4;

impl NetConfig {
    /// Length of the encoder's feature vector (the last stage's channels).
    pub fn features(&self) -> usize {
        self.widths[3]
    }

    /// Length of the vector the projection head reads: [`Self::features`]
    /// per cell of the [`Self::pool_grid`], or with the spatial head its
    /// narrowed channels per cell of the last map.
    pub fn pooled_features(&self) -> usize {
        if self.spatial() > 0 {
            let side = self.map_side();
            return self.spatial() * side * side;
        }
        self.features() * self.grid() * self.grid()
    }

    /// The side of the pool grid ([`Self::pool_grid`]).
    pub fn grid(&self) -> usize {
        self.pool_grid.unwrap_or(1)
    }

    /// Transformer blocks across the last map's cells, 0 for none ([`Self::attention_layers`]).
    pub fn attention(&self) -> usize {
        self.attention_layers.unwrap_or(0)
    }

    /// Width of the attention blocks' MLP: twice the features.
    pub fn attention_hidden(&self) -> usize {
        2 * self.features()
    }

    /// Stride-1 blocks after each down block ([`Self::extra_blocks`]).
    pub fn depth(&self) -> [usize; 3] {
        self.extra_blocks.unwrap_or([0; 3])
    }

    /// Channels of the spatial head's narrowing, 0 for none ([`Self::spatial_channels`]).
    pub fn spatial(&self) -> usize {
        self.spatial_channels.unwrap_or(0)
    }

    /// Side of the encoder's last map for this view size (the stem and each
    /// stage halve it, rounding up).
    pub fn map_side(&self) -> usize {
        (0..4).fold(2 * self.view_size, |s, _| s.div_ceil(2))
    }

    /// A freshly initialised model of this shape.
    pub fn init(&self, device: &Device) -> CountModel {
        CountModel {
            embedder: Embedder::new(self, device),
            classifier: Classifier::new(self, device),
            density: None,
            scene: None,
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass of the encoder, projection
    /// head and classifier at input side `side` (the tiled image), by counting
    /// each layer.
    pub fn macs(&self, side: usize) -> u64 {
        let w = self.widths;
        let conv =
            |out_side: usize, c_in: usize, c_out: usize, k: usize| (out_side * out_side * c_out * c_in * k * k) as u64;
        let mut s = side.div_ceil(2);
        let mut total = conv(s, 3, w[0], 3);
        for i in 0..w.len() - 1 {
            let (ci, co) = (w[i], w[i + 1]);
            s = s.div_ceil(2);
            total += conv(s, ci, co, 3) + conv(s, co, co, 3) + conv(s, ci, co, 1);
            total += self.depth()[i] as u64 * (2 * conv(s, co, co, 3) + conv(s, co, co, 1));
        }
        if self.spatial() > 0 {
            total += conv(s, self.features(), self.spatial(), 1);
        }
        let (t, d, f) = ((s * s) as u64, self.features() as u64, self.attention_hidden() as u64);
        // Per block: the four attention projections, the two attention
        // products, the MLP.
        total += self.attention() as u64 * (4 * t * d * d + 2 * t * t * d + 2 * t * d * f);
        total += (self.pooled_features() * PROJECTION + PROJECTION * PROJECTION) as u64;
        total + (PROJECTION * self.hidden + self.hidden * self.classes) as u64
    }
}

/// conv 3x3 (+ batch norm) with the given stride, "same" padding.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

impl ConvBn {
    /// A `kernel` x `kernel` convolution (no bias: batch norm follows) of
    /// `c_in` to `c_out` channels at `stride`, and its batch norm.
    pub fn new(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Self {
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

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.norm(self.conv_forward(x))
    }

    /// The batch norm after the convolution.
    pub fn norm(&self, y: Tensor<4>) -> Tensor<4> {
        // Training batch norm (Burn's own rule: an autodiff device and a
        // layer not frozen) through the training kernels.
        #[cfg(feature = "train-kernels")]
        if y.device().is_autodiff()
            && self.bn.training.is_enabled()
            && train_kernels::OWN_KERNELS.load(core::sync::atomic::Ordering::Relaxed)
        {
            return train_kernels::batch_norm_train(&self.bn, y);
        }
        self.bn.forward(y)
    }

    /// The convolution. A strided 1x1 convolution is computed as the 1x1
    /// convolution of every `stride`-th pixel: the same numbers, and on the
    /// flex backend it takes the direct matrix-product path instead of im2col
    /// (`examples/step_profile`).
    pub fn conv_forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [k, _] = self.conv.kernel_size;
        let [s, _] = self.conv.stride;
        #[cfg(feature = "train-kernels")]
        if let (Some(padding), None) = (self.square_padding(), &self.conv.bias)
            && train_kernels::OWN_KERNELS.load(core::sync::atomic::Ordering::Relaxed)
        {
            return train_kernels::conv2d(x, self.conv.weight.val(), s, padding);
        }
        if k == 1 && s > 1 {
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

    /// The padding when it is the same on every side (as [`ConvBn::new`] makes it).
    #[cfg(feature = "train-kernels")]
    fn square_padding(&self) -> Option<usize> {
        let square = self.conv.kernel_size[0] == self.conv.kernel_size[1] && self.conv.stride[0] == self.conv.stride[1];
        let plain = self.conv.dilation == [1, 1] && self.conv.groups == 1;
        match self.conv.padding {
            PaddingConfig2d::Explicit(t, l, b, r) if square && plain && t == l && l == b && b == r => Some(t),
            _ => None,
        }
    }

    fn sync(&self) {
        self.bn.running_mean.value_sync();
        self.bn.running_var.value_sync();
    }
}

/// A residual block: two 3x3 convs and a 1x1 shortcut, the first conv and
/// the shortcut at the block's stride (2 halves the resolution, the encoder's
/// three stages; 1 keeps it, [`NetConfig::extra_blocks`]).
#[derive(Module, Debug)]
pub struct DownBlock {
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    pub shortcut: ConvBn,
    relu: Relu,
}

impl DownBlock {
    fn new(c_in: usize, c_out: usize, stride: usize, device: &Device) -> Self {
        DownBlock {
            conv1: ConvBn::new(c_in, c_out, 3, stride, device),
            conv2: ConvBn::new(c_out, c_out, 3, 1, device),
            shortcut: ConvBn::new(c_in, c_out, 1, stride, device),
            relu: Relu::new(),
        }
    }

    fn sync(&self) {
        self.conv1.sync();
        self.conv2.sync();
        self.shortcut.sync();
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.relu.forward(self.conv1.forward(x.clone()));
        let y = self.conv2.forward(y);
        self.relu.forward(y + self.shortcut.forward(x))
    }
}

/// The CNN encoder: stem (stride 2) and three down blocks, average pools
/// over a [`NetConfig::grid`] of its last map, or the spatial head's narrowing.
#[derive(Module, Debug)]
pub struct Encoder {
    pub stem: ConvBn,
    pub blocks: Vec<DownBlock>,
    /// The stride-1 blocks of [`NetConfig::extra_blocks`], stage after stage
    /// (`None` where there are none, so older model files load as they were).
    pub extra: Option<Vec<DownBlock>>,
    /// Stride-1 blocks after each of `blocks` (how `extra` divides).
    depth: [usize; 3],
    /// The 1x1 narrowing before the flatten ([`NetConfig::spatial_channels`]).
    pub spatial: Option<ConvBn>,
    /// Attention across the last map's cells before the pool ([`NetConfig::attention_layers`]).
    pub attention: Option<CellAttention>,
    pool: AdaptiveAvgPool2d,
    relu: Relu,
}

impl Encoder {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        let w = config.widths;
        let blocks = (0..3).map(|i| DownBlock::new(w[i], w[i + 1], 2, device)).collect();
        let depth = config.depth();
        let extra: Vec<DownBlock> = (0..3)
            .flat_map(|i| (0..depth[i]).map(move |_| i))
            .map(|i| DownBlock::new(w[i + 1], w[i + 1], 1, device))
            .collect();
        Encoder {
            stem: ConvBn::new(3, w[0], 3, 2, device),
            blocks,
            extra: (!extra.is_empty()).then_some(extra),
            depth,
            spatial: (config.spatial() > 0).then(|| ConvBn::new(config.features(), config.spatial(), 1, 1, device)),
            attention: (config.attention() > 0).then(|| CellAttention::new(config, device)),
            pool: AdaptiveAvgPool2dConfig::new([config.grid(), config.grid()]).init(),
            relu: Relu::new(),
        }
    }

    /// Apply batch norm's last pending running-statistics update. Burn keeps
    /// the newest update aside until the next one, so a record taken without
    /// this misses one step (a resumed run would then drift from the whole one).
    pub fn sync_running_stats(&self) {
        self.stem.sync();
        for b in self.residual_blocks() {
            b.sync();
        }
        if let Some(s) = &self.spatial {
            s.sync();
        }
    }

    /// The id of the stem convolution's weights (tests compare gradients by it).
    pub fn stem_weight_id(&self) -> burn::module::ParamId {
        self.stem.conv.weight.id
    }

    /// `[B, 3, H, W]` -> `[B, pooled features]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        self.pool(self.last_map(x))
    }

    /// `[B, 3, H, W]` -> the last stage's map `[B, features, H / 16, W / 16]`
    /// ([`OUTPUT_STRIDE`]), before the pool.
    pub fn last_map(&self, x: Tensor<4>) -> Tensor<4> {
        let mut y = self.relu.forward(self.stem.forward(x));
        for b in self.residual_blocks() {
            y = b.forward(y);
        }
        y
    }

    /// Every residual block in the order the input meets them: each down
    /// block, then the stride-1 blocks of its stage.
    pub fn residual_blocks(&self) -> impl Iterator<Item = &DownBlock> {
        let extra = self.extra.as_deref().unwrap_or(&[]);
        let mut at = 0;
        self.blocks.iter().zip(self.depth).flat_map(move |(b, d)| {
            let stage = extra.get(at..at + d).unwrap_or(&[]);
            at += d;
            core::iter::once(b).chain(stage)
        })
    }

    /// What the head reads of a [`Self::last_map`]: its average pools, or
    /// the spatial head's narrowed map flattened; `[B, pooled features]`
    /// ([`NetConfig::pooled_features`]).
    pub fn pool(&self, map: Tensor<4>) -> Tensor<2> {
        if let Some(a) = &self.attention {
            return a.forward(map);
        }
        match &self.spatial {
            Some(narrow) => self.relu.forward(narrow.forward(map)).flatten(1, 3),
            None => self.pool.forward(map).flatten(1, 3),
        }
    }
}

/// Transformer blocks over the cells of the encoder's last map, then their
/// mean ([`NetConfig::attention_layers`]).
#[derive(Module, Debug)]
pub struct CellAttention {
    pub position: Param<Tensor<3>>,
    pub blocks: TransformerEncoder,
    pub norm: LayerNorm,
}

impl CellAttention {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        let (cells, d) = (config.map_side() * config.map_side(), config.features());
        let position = Tensor::random([1, cells, d], burn::tensor::Distribution::Normal(0.0, 0.02), device);
        CellAttention {
            position: Param::from_tensor(position),
            blocks: TransformerEncoderConfig::new(d, config.attention_hidden(), ATTENTION_HEADS, config.attention())
                .with_dropout(0.0)
                .with_norm_first(true)
                .init(device),
            norm: LayerNormConfig::new(d).init(device),
        }
    }

    /// `[B, C, H, W]` -> `[B, C]`: the cells as tokens, attended, averaged.
    pub fn forward(&self, map: Tensor<4>) -> Tensor<2> {
        let [b, c, h, w] = map.dims();
        let tokens = map.reshape([b, c, h * w]).swap_dims(1, 2) + self.position.val();
        let y = self.norm.forward(self.blocks.forward(TransformerEncoderInput::new(tokens)));
        y.mean_dim(1).reshape([b, c])
    }
}

/// Encoder, projection head and the Fourier term: the part stage 1 trains.
#[derive(Module, Debug)]
pub struct Embedder {
    pub encoder: Encoder,
    pub head1: Linear,
    /// Batch norm inside the head centres the all-positive pooled features
    /// across the batch; without it the projections start nearly parallel and
    /// SupCon sits on its collapsed plateau, ln(M - 1).
    pub head_bn: BatchNorm,
    pub head2: Linear,
    relu: Relu,
}

impl Embedder {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        Embedder {
            encoder: Encoder::new(config, device),
            head1: LinearConfig::new(config.pooled_features(), PROJECTION).init(device),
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
        if let Some(c) = &mut e.encoder.spatial {
            c.bn.momentum = momentum;
        }
        e.head_bn.momentum = momentum;
        e
    }

    /// The projection head on pooled features: `[B, pooled features]` -> `[B, PROJECTION]`.
    pub fn head(&self, h: Tensor<2>) -> Tensor<2> {
        self.head2.forward(self.relu.forward(self.head_bn.forward(self.head1.forward(h))))
    }

    /// The L2-normalised projection `z`, `[B, PROJECTION]`.
    pub fn project(&self, x: Tensor<4>) -> Tensor<2> {
        self.project_with_map(x).0
    }

    /// [`Self::project`], the encoder's last map and what the head read of
    /// it ([`Encoder::pool`]).
    pub fn project_with_map(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<4>, Tensor<2>) {
        let map = self.encoder.last_map(x);
        let pooled = self.encoder.pool(map.clone());
        (crate::l2_normalize(self.head(pooled.clone())), map, pooled)
    }
}

/// Dense classifier over `z'`: hidden layer with dropout, logits over counts.
#[derive(Module, Debug)]
pub struct Classifier {
    pub fc1: Linear,
    dropout: Dropout,
    pub fc2: Linear,
    relu: Relu,
}

impl Classifier {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        Classifier {
            fc1: LinearConfig::new(PROJECTION, config.hidden).init(device),
            dropout: DropoutConfig::new(config.dropout).init(),
            fc2: LinearConfig::new(config.hidden, config.classes).init(device),
            relu: Relu::new(),
        }
    }

    pub fn forward(&self, z: Tensor<2>) -> Tensor<2> {
        self.fc2.forward(self.dropout.forward(self.relu.forward(self.fc1.forward(z))))
    }
}

/// The whole counting model, with the settings it was built from.
#[derive(Module, Debug)]
pub struct CountModel {
    pub embedder: Embedder,
    pub classifier: Classifier,
    /// Training only: a 1x1 convolution from the encoder's last map to one
    /// object density per cell, for the auxiliary loss that teaches the
    /// encoder where the objects are (the host's `--density-weight`). `None`
    /// in every saved model; inference, the quantizer and the core never read it.
    pub density: Option<Conv2d>,
    /// Training only, like [`Self::density`] and beside it: a small dense
    /// network from what the projection head reads ([`Encoder::pool`]) to
    /// the objects' places in the scene ([`SceneHead`]; the host's
    /// `--density-mass scene`).
    pub scene: Option<SceneHead>,
    /// Not a parameter: saved as the burnpack's metadata, not as a tensor.
    #[module(skip)]
    pub config: NetConfig,
}

impl CountModel {
    /// A fresh model of the default shape with `classes` counts.
    pub fn new(classes: usize, device: &Device) -> Self {
        NetConfig::new(classes).init(device)
    }

    /// `w1` of the Fourier term this model was trained with.
    pub fn fourier_weight(&self) -> f32 {
        self.config.fourier_weight
    }

    /// `z'` for a batch of tiled inputs: what SupCon and the classifier read.
    pub fn features(&self, x: Tensor<4>) -> Tensor<2> {
        crate::fourier_features(self.embedder.project(x), self.fourier_weight())
    }

    /// Logits over counts for a batch of tiled inputs.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        self.classifier.forward(self.features(x))
    }

    /// This model with a fresh density head (see [`Self::density`]).
    pub fn with_density_head(mut self, device: &Device) -> Self {
        self.density = Some(Conv2dConfig::new([self.config.features(), 1], [1, 1]).init(device));
        self
    }

    /// This model with a fresh scene head (see [`Self::scene`]).
    pub fn with_scene_head(mut self, device: &Device) -> Self {
        self.scene = Some(SceneHead::new(self.config.pooled_features(), device));
        self
    }

    /// `z'` and, when the model has a density head, its density map
    /// `[B, 1, H / 16, W / 16]`; with a scene head too, that map's cells
    /// and the scene's side by side, `[B, 1, 1, H W / 256 + SCENE_CELLS]`
    /// (one squared error then covers both).
    pub fn features_and_density(&self, x: Tensor<4>) -> (Tensor<2>, Option<Tensor<4>>) {
        let (z, map, pooled) = self.embedder.project_with_map(x);
        let density = self.density.as_ref().map(|head| head.forward(map));
        let density = match (density, &self.scene) {
            (Some(d), Some(scene)) => {
                let both = Tensor::cat(vec![d.flatten(1, 3), scene.forward(pooled)], 1);
                let [b, n] = both.dims();
                Some(both.reshape([b, 1, 1, n]))
            }
            (d, _) => d,
        };
        (crate::fourier_features(z, self.fourier_weight()), density)
    }
}

/// Cells a side of the grid of the scene around the point the cameras aim
/// at, that [`SceneHead`] predicts the objects' places on.
pub const SCENE_GRID: usize = 4;
/// Cells of the scene's grid, `SCENE_GRID^3`.
pub const SCENE_CELLS: usize = SCENE_GRID * SCENE_GRID * SCENE_GRID;

/// Training only: pooled features -> hidden layer -> one object mass per cell
/// of the scene's grid, `[B, SCENE_CELLS]`. Each object is there once,
/// however many views show it (the map sums to the count), so predicting it
/// asks the encoder to tell one object seen in three views from three.
#[derive(Module, Debug)]
pub struct SceneHead {
    pub fc1: Linear,
    pub fc2: Linear,
    relu: Relu,
}

impl SceneHead {
    /// Hidden units of the scene head.
    pub const HIDDEN: usize = 128;

    pub fn new(pooled: usize, device: &Device) -> Self {
        SceneHead {
            fc1: LinearConfig::new(pooled, Self::HIDDEN).init(device),
            fc2: LinearConfig::new(Self::HIDDEN, SCENE_CELLS).init(device),
            relu: Relu::new(),
        }
    }

    pub fn forward(&self, pooled: Tensor<2>) -> Tensor<2> {
        self.fc2.forward(self.relu.forward(self.fc1.forward(pooled)))
    }
}

/// Per-channel normalisation of 8-bit input: `(x / 255 - MEAN) / STD`.
pub const MEAN: f32 = 0.5;
pub const STD: f32 = 0.25;

/// One input value from one 8-bit pixel channel.
pub fn input_value(x: u8) -> f32 {
    (x as f32 / 255.0 - MEAN) / STD
}

/// Write one view (`side` x `side` RGB, row-major, 3 bytes a pixel) into
/// the channel-major tiled input `out` (`3 * (2 side)^2` values) at tile
/// column `tc`, row `tr`. Returns false, writing nothing, when the sizes do
/// not fit.
pub fn put_view(out: &mut [f32], side: usize, (tc, tr): (usize, usize), pixels: &[u8]) -> bool {
    let full = 2 * side;
    if pixels.len() != 3 * side * side || out.len() != 3 * full * full || tc > 1 || tr > 1 {
        return false;
    }
    for y in 0..side {
        for x in 0..side {
            let dst = (tr * side + y) * full + tc * side + x;
            for ch in 0..3 {
                out[ch * full * full + dst] = input_value(pixels[(y * side + x) * 3 + ch]);
            }
        }
    }
    true
}

/// Divide each row by its L2 norm (plus a tiny floor).
pub fn l2_normalize(z: Tensor<2>) -> Tensor<2> {
    let norm = z.clone().powf_scalar(2.0).sum_dim(1).sqrt().clamp_min(1e-12);
    z / norm
}

/// Cosine and sine tables of the `n`-point DFT, as `[n, n]` matrices.
fn dft_tables(n: usize, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let mut c = Vec::with_capacity(n * n);
    let mut s = Vec::with_capacity(n * n);
    for j in 0..n {
        for k in 0..n {
            let a = -2.0 * core::f64::consts::PI * ((j * k) % n) as f64 / n as f64;
            c.push(libm::cos(a) as f32);
            s.push(libm::sin(a) as f32);
        }
    }
    (Tensor::from_data(TensorData::new(c, [n, n]), device), Tensor::from_data(TensorData::new(s, [n, n]), device))
}

/// `F(z)`: DFT magnitude over all bins, divided by `sqrt(N)`; `[B, N]` -> `[B, N]`.
pub fn fourier_term(z: Tensor<2>) -> Tensor<2> {
    let [_, n] = z.dims();
    let (c, s) = dft_tables(n, &z.device());
    let re = z.clone().matmul(c);
    let im = z.matmul(s);
    (re.powf_scalar(2.0) + im.powf_scalar(2.0) + 1e-12).sqrt() / libm::sqrtf(n as f32)
}

/// `z' = normalize(z + w1 * F(z))`; with `w1 = 0`, just `normalize(z)`.
pub fn fourier_features(z: Tensor<2>, fourier_weight: f32) -> Tensor<2> {
    if fourier_weight == 0.0 {
        return l2_normalize(z);
    }
    l2_normalize(z.clone() + fourier_term(z) * fourier_weight)
}
