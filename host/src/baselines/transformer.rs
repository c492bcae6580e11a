//! The paper's transformer baseline: the tiled image cut into 12 x 12-pixel
//! patches, each projected by one dense layer to 128 numbers, learned
//! position embeddings, standard (pre-norm) transformer encoder blocks, the
//! tokens' mean, and a dense classification head.
//!
//! ```text
//! tiled views [3, 2S, 2S] -> zero-pad to a multiple of the patch (128 -> 132)
//!   -> patches [T = 11 x 11, 3*12*12] -> dense -> [T, 128] + position
//!   -> 4 x (layer norm, 4-head attention, layer norm, MLP 256) -> layer norm
//!   -> mean over tokens -> dense -> logits over counts 0..=max
//! ```
//! The dense projection of each patch is a 12 x 12 convolution with stride
//! 12 (the same numbers, one matrix product). The tiled image is padded,
//! half before and half after, so that no view loses its edge: 128 px is not
//! a multiple of 12.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;

/// What fixes the transformer's shape; saved in its model file.
#[derive(Config, Debug)]
pub struct PatchTransformerConfig {
    /// Counts the head tells apart: 0..classes.
    pub classes: usize,
    /// Side of each view (the tiled input is twice that).
    #[config(default = 64)]
    pub view_size: usize,
    /// Side of a square patch in pixels (the paper's 12).
    #[config(default = 12)]
    pub patch: usize,
    /// Width of each token (the paper's 128).
    #[config(default = 128)]
    pub d_model: usize,
    #[config(default = 4)]
    pub heads: usize,
    #[config(default = 4)]
    pub layers: usize,
    /// Hidden units of each block's MLP.
    #[config(default = 256)]
    pub d_ff: usize,
    /// Dropout in the blocks. 0 by default: every epoch's captures are
    /// fresh, and dropout drawn on two replica threads would make a resumed
    /// run differ from the uninterrupted one.
    #[config(default = 0.0)]
    pub dropout: f64,
}

impl PatchTransformerConfig {
    /// Patches along each side of the padded tiled image.
    pub fn grid(&self) -> usize {
        (2 * self.view_size).div_ceil(self.patch)
    }

    /// Tokens per input.
    pub fn tokens(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Zero padding before and after the tiled image, per side.
    fn padding(&self) -> (usize, usize) {
        let total = self.grid() * self.patch - 2 * self.view_size;
        (total / 2, total - total / 2)
    }

    pub fn init(&self, device: &Device) -> PatchTransformer {
        let (before, after) = self.padding();
        let scale = 0.02;
        let position =
            Tensor::random([1, self.tokens(), self.d_model], burn::tensor::Distribution::Normal(0.0, scale), device);
        PatchTransformer {
            embed: Conv2dConfig::new([3, self.d_model], [self.patch, self.patch])
                .with_stride([self.patch, self.patch])
                .with_padding(PaddingConfig2d::Explicit(before, before, after, after))
                .init(device),
            position: Param::from_tensor(position),
            encoder: TransformerEncoderConfig::new(self.d_model, self.d_ff, self.heads, self.layers)
                .with_dropout(self.dropout)
                .with_norm_first(true)
                .init(device),
            norm: LayerNormConfig::new(self.d_model).init(device),
            head: LinearConfig::new(self.d_model, self.classes).init(device),
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass, counted per layer: the patch
    /// projection, per block the four attention projections, the two
    /// attention products and the MLP, and the head.
    pub fn macs(&self) -> u64 {
        let (t, d, f) = (self.tokens() as u64, self.d_model as u64, self.d_ff as u64);
        let embed = t * d * 3 * (self.patch * self.patch) as u64;
        let block = 4 * t * d * d + 2 * t * t * d + 2 * t * d * f;
        embed + self.layers as u64 * block + d * self.classes as u64
    }
}

/// The transformer baseline ([`PatchTransformerConfig`]).
#[derive(Module, Debug)]
pub struct PatchTransformer {
    pub embed: Conv2d,
    pub position: Param<Tensor<3>>,
    pub encoder: TransformerEncoder,
    pub norm: LayerNorm,
    pub head: Linear,
    /// Not a parameter: saved as the burnpack's metadata.
    #[module(skip)]
    pub config: PatchTransformerConfig,
}

impl PatchTransformer {
    /// Logits over counts for tiled inputs `[B, 3, 2S, 2S]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let patches = self.embed.forward(x);
        let [b, d, g, _] = patches.dims();
        let tokens = patches.reshape([b, d, g * g]).swap_dims(1, 2) + self.position.val();
        let encoded = self.norm.forward(self.encoder.forward(TransformerEncoderInput::new(tokens)));
        self.head.forward(encoded.mean_dim(1).reshape([b, d]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_64_px_tiled_input_makes_121_tokens_and_one_logit_row_per_capture() {
        let device = Device::flex();
        let config = PatchTransformerConfig::new(6).with_layers(1).with_d_model(16).with_heads(2).with_d_ff(32);
        assert_eq!((config.grid(), config.tokens(), config.padding()), (11, 121, (2, 2)));
        let model = config.init(&device);
        let x = Tensor::<4>::random([3, 3, 128, 128], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(model.forward(x).dims(), [3, 6]);
        // Views of 48 px tile to 96, a multiple of 12: no padding.
        let small = config.clone().with_view_size(48);
        assert_eq!((small.grid(), small.padding()), (8, (0, 0)));
        let x = Tensor::<4>::random([2, 3, 96, 96], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(small.init(&device).forward(x).dims(), [2, 6]);
    }

    #[test]
    fn macs_count_the_layers_of_the_default_shape() {
        let c = PatchTransformerConfig::new(6);
        let (t, d) = (121u64, 128u64);
        let expected = t * d * 432 + 4 * (4 * t * d * d + 2 * t * t * d + 2 * t * d * 256) + d * 6;
        assert_eq!(c.macs(), expected);
    }
}
