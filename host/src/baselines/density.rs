//! The paper's density-map baseline, CSRNet-style (Li et al. 2018): a VGG
//! front end (three stages of two 3x3 convolutions and a 2x2 max pooling:
//! output stride 8), a back end of dilated 3x3 convolutions (dilation 2,
//! CSRNet's configuration B), and a 1x1 convolution to one density per cell.
//! Narrowed to fit two cores: 8/16/32 channels in front (CSRNet's VGG-16
//! has 64/128/256/512), 32/32/16 behind; about 47 M multiply-accumulates per
//! tiled input, twice the contrastive encoder.
//!
//! It reads the tiled image and regresses the simulator's density targets
//! ([`crate::train::data::density_targets_at`] at stride 8: each object adds
//! its mass, 1 when at least a quarter of it shows, as a Gaussian of half a
//! cell around its centre in every view it shows in). The loss is the squared
//! error summed over cells, mean per capture. A view's count is the sum of
//! its quadrant of the map; how the four views make one count is
//! [`Combine`].

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{PaddingConfig2d, Relu};
use burn::prelude::*;

/// Input pixels per map cell along each side.
pub const STRIDE: usize = 8;

/// How the four views' counts make the capture's count (the density map's
/// and the detector's; the default while they train and in `eval`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Combine {
    /// The largest of the four views' rounded sums: an object hidden in
    /// some views counts if one view shows every object (under-counts when
    /// none does).
    #[default]
    MaxOverViews,
    /// The whole map's sum divided by the mean number of views an object
    /// shows in (measured on the run's held-out captures), rounded: every
    /// view adds its evidence, for hands where no single view sees all.
    MassOverViews,
}

#[derive(Config, Debug)]
pub struct DensityNetConfig {
    /// Largest count a capture is given (counts are clamped to it).
    pub max_count: usize,
    #[config(default = 64)]
    pub view_size: usize,
    /// Channels of the front end's three stages.
    #[config(default = "[8, 16, 32]")]
    pub front: [usize; 3],
    /// Channels of the back end's dilated convolutions.
    #[config(default = "[32, 32, 16]")]
    pub back: [usize; 3],
    /// The mean number of views a held object shows in, in target mass per
    /// object ([`Combine::MassOverViews`]); set from the run's held-out
    /// captures when training ends.
    #[config(default = 1.0)]
    pub views_per_object: f32,
}

/// CSRNet's front end, narrowed: three stages of two 3x3 convolutions
/// (ReLU) and a 2x2 max pooling, so one output cell per 8 x 8 input pixels.
/// The detector baseline stands on it too.
#[derive(Module, Debug)]
pub struct VggFront {
    pub convs: Vec<Conv2d>,
    pool: MaxPool2d,
    relu: Relu,
}

/// A 3x3 convolution that keeps the side, at `dilation`.
pub fn conv3(c_in: usize, c_out: usize, dilation: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_dilation([dilation, dilation])
        .with_padding(PaddingConfig2d::Explicit(dilation, dilation, dilation, dilation))
        .init(device)
}

impl VggFront {
    pub fn new(widths: [usize; 3], device: &Device) -> Self {
        let mut convs = Vec::new();
        let mut c = 3;
        for w in widths {
            convs.push(conv3(c, w, 1, device));
            convs.push(conv3(w, w, 1, device));
            c = w;
        }
        VggFront { convs, pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(), relu: Relu::new() }
    }

    /// `[B, 3, H, W]` -> `[B, widths[2], H / 8, W / 8]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for (k, conv) in self.convs.iter().enumerate() {
            x = self.relu.forward(conv.forward(x));
            if k % 2 == 1 {
                x = self.pool.forward(x);
            }
        }
        x
    }

    /// Multiply-accumulates at input side `side`.
    pub fn macs(widths: [usize; 3], side: usize) -> u64 {
        let (mut side, mut c, mut total) = (side, 3usize, 0u64);
        for w in widths {
            total += (side * side * 9 * (c * w + w * w)) as u64;
            side /= 2;
            c = w;
        }
        total
    }
}

impl DensityNetConfig {
    pub fn init(&self, device: &Device) -> DensityNet {
        let mut back = Vec::new();
        let mut c = self.front[2];
        for &w in &self.back {
            back.push(conv3(c, w, 2, device));
            c = w;
        }
        DensityNet {
            front: VggFront::new(self.front, device),
            back,
            out: Conv2dConfig::new([c, 1], [1, 1]).init(device),
            relu: Relu::new(),
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass of a tiled input.
    pub fn macs(&self) -> u64 {
        let side = 2 * self.view_size / STRIDE;
        let (mut total, mut c) = (VggFront::macs(self.front, 2 * self.view_size), self.front[2]);
        for &w in &self.back {
            total += (side * side * 9 * c * w) as u64;
            c = w;
        }
        total + (side * side * c) as u64
    }
}

#[derive(Module, Debug)]
pub struct DensityNet {
    pub front: VggFront,
    pub back: Vec<Conv2d>,
    pub out: Conv2d,
    relu: Relu,
    #[module(skip)]
    pub config: DensityNetConfig,
}

impl DensityNet {
    /// The density map `[B, 1, 2S / 8, 2S / 8]` of tiled inputs `[B, 3, 2S, 2S]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = self.front.forward(x);
        for conv in &self.back {
            x = self.relu.forward(conv.forward(x));
        }
        self.out.forward(x)
    }

    /// Each capture's count from its map, by `rule`.
    pub fn counts_of(&self, map: Tensor<4>, rule: Combine) -> Vec<u32> {
        let views = view_sums(map);
        views.iter().map(|v| combine(v, rule, self.config.views_per_object, self.config.max_count)).collect()
    }
}

/// The sum of each view's quadrant of each map (`View::ALL` order; the
/// tiled places of `handcount_core::View::tile`).
pub fn view_sums(map: Tensor<4>) -> Vec<[f32; 4]> {
    let [b, _, g, _] = map.dims();
    let half = g / 2;
    let values: Vec<f32> = map.into_data().iter::<f32>().collect();
    (0..b)
        .map(|k| {
            let cells = &values[k * g * g..(k + 1) * g * g];
            let mut sums = [0.0f32; 4];
            for v in handcount_core::View::ALL {
                let (tc, tr) = v.tile();
                for y in tr * half..(tr + 1) * half {
                    for x in tc * half..(tc + 1) * half {
                        sums[v.index()] += cells[y * g + x];
                    }
                }
            }
            sums
        })
        .collect()
}

/// One capture's count from its four views' counts (or sums).
pub fn combine(views: &[f32; 4], rule: Combine, views_per_object: f32, max_count: usize) -> u32 {
    let count = match rule {
        Combine::MaxOverViews => views.iter().map(|s| s.round()).fold(0.0f32, f32::max),
        Combine::MassOverViews => (views.iter().sum::<f32>() / views_per_object.max(1e-3)).round(),
    };
    count.clamp(0.0, max_count as f32) as u32
}

/// The squared error of `predicted` against `target`, summed over cells,
/// mean per capture.
pub fn map_loss(predicted: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    let rows = predicted.dims()[0];
    (predicted - target).powi_scalar(2).sum() / rows as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_64_px_tiled_input_makes_a_16_by_16_map_and_the_macs_count_its_layers() {
        let device = Device::flex();
        let config = DensityNetConfig::new(5);
        let x = Tensor::<4>::random([2, 3, 128, 128], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(config.init(&device).forward(x).dims(), [2, 1, 16, 16]);
        let expected = 128 * 128 * 9 * (3 * 8 + 64)
            + 64 * 64 * 9 * (8 * 16 + 256)
            + 32 * 32 * 9 * (16 * 32 + 1024)
            + 16 * 16 * 9 * (32 * 32 + 32 * 32 + 32 * 16)
            + 16 * 16 * 16;
        assert_eq!(config.macs(), expected as u64);
    }

    #[test]
    fn views_are_the_maps_quadrants_and_the_rules_combine_them() {
        let device = Device::flex();
        // One unit of mass in each cell of the top-left quadrant's first row
        // (8 cells: the back view), 2 in one cell of the bottom-right (right view).
        let mut cells = vec![0.0f32; 16 * 16];
        cells[..8].iter_mut().for_each(|c| *c = 0.25);
        cells[15 * 16 + 15] = 2.0;
        let map = Tensor::<4>::from_data(TensorData::new(cells, [1, 1, 16, 16]), &device);
        let sums = view_sums(map);
        let (back, right) = (handcount_core::View::ALL[0], handcount_core::View::ALL[3]);
        assert_eq!(back.tile(), (0, 0));
        assert_eq!(right.tile(), (1, 1));
        assert_eq!(sums[0][back.index()], 2.0);
        assert_eq!(sums[0][right.index()], 2.0);
        assert_eq!(sums[0].iter().sum::<f32>(), 4.0);
        assert_eq!(combine(&sums[0], Combine::MaxOverViews, 1.0, 5), 2);
        // Each object shows in two views on average: 4 units of mass are 2 objects.
        assert_eq!(combine(&sums[0], Combine::MassOverViews, 2.0, 5), 2);
        assert_eq!(combine(&sums[0], Combine::MassOverViews, 1.0, 3), 3, "clamped to the largest count");
        assert_eq!(combine(&[-0.4, 0.0, 0.2, 0.0], Combine::MaxOverViews, 1.0, 5), 0);
    }

    #[test]
    fn the_map_loss_is_the_squared_error_summed_over_cells_mean_per_capture() {
        let device = Device::flex();
        let map = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [2, 1, 2, 2]), &device);
        let predicted = map(vec![1.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0]);
        let target = map(vec![0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 1.0, 1.0]);
        // Capture 0: 1; capture 1: 2; mean 1.5.
        assert!((map_loss(predicted, target).into_scalar::<f32>() - 1.5).abs() < 1e-6);
    }
}
