//! The paper's tactile baseline: the hand's 96 taxel readings alone
//! ([`crate::sim::tactile`]: three fingertip pads and the palm), through a
//! small MLP. Two recipes, as in the paper:
//!
//! - **cross-entropy**: MLP (96 -> 128 -> 128) and a dense head, end to end;
//! - **contrastive**: the MLP's 128 features through a dense projection,
//!   `z' = normalize(z + w1 * F(z))` (the image model's Fourier term),
//!   SupCon on `z'`; the head learns from `z'` with the gradient stopped, in
//!   the same steps, so the MLP learns from SupCon alone (the image model's
//!   two stages, run side by side: one stage, one schedule).
//!
//! Readings are noisy and 2 N of wrist force is not enough to weigh the
//! objects, so little is expected: the paper's contrastive tactile model
//! counted spheres right 64 % of the time.
//!
//! **Tactile beside the images** ([`FusedNet`]): the image model's embedder
//! (the CNN encoder and projection head, `z'` with the Fourier term) and the
//! tactile MLP side by side, their 128 + 128 features concatenated after the
//! encoders, then a dense classifier; cross-entropy end to end, so it
//! compares with the same CNN trained with cross-entropy alone.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig, Relu};
use burn::prelude::*;
use handcount_net::{Embedder, NetConfig};

#[derive(Config, Debug)]
pub struct TactileNetConfig {
    /// Counts the head tells apart: 0..classes.
    pub classes: usize,
    #[config(default = 96)]
    pub taxels: usize,
    #[config(default = 128)]
    pub hidden: usize,
    /// The contrastive recipe (SupCon + Fourier, head on the stopped `z'`)
    /// instead of cross-entropy end to end.
    #[config(default = false)]
    pub contrastive: bool,
    /// `w1` of the Fourier term (the contrastive recipe).
    #[config(default = 0.5)]
    pub fourier_weight: f32,
    /// SupCon's temperature (the contrastive recipe).
    #[config(default = 0.1)]
    pub temperature: f32,
}

impl TactileNetConfig {
    pub fn init(&self, device: &Device) -> TactileNet {
        TactileNet {
            fc1: LinearConfig::new(self.taxels, self.hidden).init(device),
            fc2: LinearConfig::new(self.hidden, self.hidden).init(device),
            projection: LinearConfig::new(self.hidden, handcount_net::PROJECTION).init(device),
            head: LinearConfig::new(
                if self.contrastive { handcount_net::PROJECTION } else { self.hidden },
                self.classes,
            )
            .init(device),
            relu: Relu::new(),
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass (the projection only in the
    /// contrastive recipe).
    pub fn macs(&self) -> u64 {
        let p = if self.contrastive { self.hidden * handcount_net::PROJECTION } else { 0 };
        let head_in = if self.contrastive { handcount_net::PROJECTION } else { self.hidden };
        (self.taxels * self.hidden + self.hidden * self.hidden + p + head_in * self.classes) as u64
    }
}

#[derive(Module, Debug)]
pub struct TactileNet {
    pub fc1: Linear,
    pub fc2: Linear,
    /// The contrastive recipe's projection (unused by cross-entropy).
    pub projection: Linear,
    pub head: Linear,
    relu: Relu,
    #[module(skip)]
    pub config: TactileNetConfig,
}

impl TactileNet {
    fn features(&self, t: Tensor<2>) -> Tensor<2> {
        self.relu.forward(self.fc2.forward(self.relu.forward(self.fc1.forward(t))))
    }

    /// `z'` of readings `[B, taxels]` (the contrastive recipe).
    pub fn embed(&self, t: Tensor<2>) -> Tensor<2> {
        handcount_net::fourier_features(self.projection.forward(self.features(t)), self.config.fourier_weight)
    }

    /// Logits over counts of readings `[B, taxels]`.
    pub fn forward(&self, t: Tensor<2>) -> Tensor<2> {
        if self.config.contrastive { self.head.forward(self.embed(t)) } else { self.head.forward(self.features(t)) }
    }

    /// The training loss of a batch and its logits: cross-entropy, or
    /// SupCon on `z'` plus the head's cross-entropy on `z'` with its
    /// gradient stopped.
    pub fn loss(&self, t: Tensor<2>, labels: &[u32]) -> (Tensor<1>, Tensor<2>) {
        if !self.config.contrastive {
            let logits = self.forward(t);
            return (super::loss::cross_entropy(logits.clone(), labels), logits);
        }
        let z = self.embed(t);
        let logits = self.head.forward(z.clone().detach());
        let supcon = crate::train::loss::supcon_loss(z, labels, self.config.temperature);
        (supcon + super::loss::cross_entropy(logits.clone(), labels), logits)
    }
}

#[derive(Config, Debug)]
pub struct FusedNetConfig {
    /// The image side: the contrastive model's network (its embedder is used).
    pub net: NetConfig,
    #[config(default = 96)]
    pub taxels: usize,
    /// Width of the tactile MLP.
    #[config(default = 128)]
    pub hidden: usize,
}

impl FusedNetConfig {
    pub fn init(&self, device: &Device) -> FusedNet {
        let features = handcount_net::PROJECTION + self.hidden;
        FusedNet {
            embedder: Embedder::new(&self.net, device),
            tactile1: LinearConfig::new(self.taxels, self.hidden).init(device),
            tactile2: LinearConfig::new(self.hidden, self.hidden).init(device),
            fc1: LinearConfig::new(features, self.net.hidden).init(device),
            fc2: LinearConfig::new(self.net.hidden, self.net.classes).init(device),
            relu: Relu::new(),
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass (image side at the tiled
    /// input of its view size).
    pub fn macs(&self) -> u64 {
        let n = &self.net;
        let image = n.macs(2 * n.view_size) - (handcount_net::PROJECTION * n.hidden + n.hidden * n.classes) as u64;
        let tactile = self.taxels * self.hidden + self.hidden * self.hidden;
        let head = (handcount_net::PROJECTION + self.hidden) * n.hidden + n.hidden * n.classes;
        image + (tactile + head) as u64
    }
}

/// The images' embedder and the tactile MLP, fused after the encoders.
#[derive(Module, Debug)]
pub struct FusedNet {
    pub embedder: Embedder,
    pub tactile1: Linear,
    pub tactile2: Linear,
    pub fc1: Linear,
    pub fc2: Linear,
    relu: Relu,
    #[module(skip)]
    pub config: FusedNetConfig,
}

impl FusedNet {
    /// Logits over counts of tiled views `[B, 3, 2S, 2S]` and readings `[B, taxels]`.
    pub fn forward(&self, x: Tensor<4>, t: Tensor<2>) -> Tensor<2> {
        let z = handcount_net::fourier_features(self.embedder.project(x), self.config.net.fourier_weight);
        let h = self.relu.forward(self.tactile2.forward(self.relu.forward(self.tactile1.forward(t))));
        let joint = Tensor::cat(vec![z, h], 1);
        self.fc2.forward(self.relu.forward(self.fc1.forward(joint)))
    }
}

/// The readings of `samples` of `set` as `[B, taxels]`, or `None` when the
/// set has none.
pub fn batch_data(set: &crate::dataset::Dataset, samples: &[usize]) -> Option<TensorData> {
    let readings = set.tactile.as_ref()?;
    let taxels = readings.first().map_or(0, |r| r.len());
    let flat: Vec<f32> = samples.iter().flat_map(|&i| readings[i].iter().copied()).collect();
    Some(TensorData::new(flat, [samples.len(), taxels]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_recipes_give_logits_and_only_supcon_trains_the_contrastive_features() {
        let device = Device::flex().autodiff();
        let t = Tensor::<2>::random([8, 96], burn::tensor::Distribution::Uniform(0.0, 1.0), &device);
        let labels = [0, 1, 2, 0, 1, 2, 0, 1];
        for contrastive in [false, true] {
            let net = TactileNetConfig::new(3).with_contrastive(contrastive).init(&device);
            let (l, logits) = net.loss(t.clone(), &labels);
            assert_eq!(logits.dims(), [8, 3]);
            assert!(l.clone().into_scalar::<f32>().is_finite());
            let grads = l.backward();
            assert!(net.fc1.weight.grad(&grads).is_some());
            assert_eq!(net.projection.weight.grad(&grads).is_some(), contrastive);
        }
        // The head's cross-entropy does not reach the contrastive MLP: its
        // gradient there is SupCon's alone.
        let net = TactileNetConfig::new(3).with_contrastive(true).init(&device);
        let z = net.embed(t.clone());
        let supcon = crate::train::loss::supcon_loss(z, &labels, 0.1).backward();
        let (both, _) = net.loss(t, &labels);
        let both = both.backward();
        let a: Vec<f32> = net.fc1.weight.grad(&supcon).unwrap().into_data().iter::<f32>().collect();
        let b: Vec<f32> = net.fc1.weight.grad(&both).unwrap().into_data().iter::<f32>().collect();
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6));
        assert_eq!(TactileNetConfig::new(6).macs(), (96 * 128 + 128 * 128 + 128 * 6) as u64);
    }

    #[test]
    fn the_fused_net_reads_views_and_readings_and_both_reach_the_logits() {
        let device = Device::flex().autodiff();
        let net = FusedNetConfig::new(NetConfig::new(4).with_view_size(16)).init(&device);
        let x = Tensor::<4>::random([4, 3, 32, 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<2>::random([4, 96], burn::tensor::Distribution::Uniform(0.0, 1.0), &device);
        let logits = net.forward(x, t);
        assert_eq!(logits.dims(), [4, 4]);
        let grads = super::super::loss::cross_entropy(logits, &[0, 1, 2, 3]).backward();
        assert!(net.tactile1.weight.grad(&grads).is_some());
        assert!(net.embedder.head1.weight.grad(&grads).is_some());
    }
}
