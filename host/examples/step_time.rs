//! Time one batch-32 stage-1 training step (forward, SupCon + Fourier loss,
//! backward, Adam) on each CPU backend, at the default 64x64 views (tiled
//! 128x128): `cargo run --release --example step_time` (add `--features
//! ndarray` for Burn's ndarray backend beside flex). Prints medians.
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use handcount::train::{Backend, loss, model::CountModel};
use std::time::Instant;

fn main() {
    let steps = 7;
    let m = CountModel::new(6, &Backend::Flex.device());
    println!(
        "model: {} parameters, {:.2} M multiply-accumulates per capture (128x128 tiled input)",
        m.num_params(),
        m.config.macs(128) as f64 / 1e6
    );
    for backend in [Backend::Flex, Backend::Ndarray].into_iter().filter(|b| b.available()) {
        let device = backend.device();
        device.seed(1);
        let mut model = CountModel::new(6, &device);
        let mut optim = AdamConfig::new().init();
        let labels: Vec<u32> = (0..32).map(|i| i % 6).collect();
        let mut times = Vec::new();
        for _ in 0..steps {
            let x = Tensor::<4>::random([32, 3, 128, 128], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let t = Instant::now();
            let z = loss::fourier_features(model.embedder.project(x), 0.5);
            let l = loss::supcon_loss(z, &labels, 0.1);
            let grads = GradientsParams::from_grads(l.backward(), &model);
            model = optim.step(1e-3, model, grads);
            let _ = model.classifier.clone();
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{backend:?}: batch-32 step median {:.3} s (min {:.3}, max {:.3}, {steps} steps)",
            times[steps / 2],
            times[0],
            times[steps - 1]
        );
    }
}
