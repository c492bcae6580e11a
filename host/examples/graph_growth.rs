//! Does Burn's autodiff bookkeeping grow with training steps? Burn 0.22.1
//! sweeps a map of every live graph node after each `backward()`
//! (`GraphCleaner::cleanup_orphaned_entries`), so the time of a trivial
//! backward pass measures that map's size. This runs training steps on small
//! (16 px) views and prints the probe's time every `EVERY` steps:
//! `cargo run -p handcount --example graph_growth -- [supcon|classifier|ce] [replicas] [steps]`
//! (dev profile; docs/lab/slowdown.md).
use burn::optim::AdamConfig;
use burn::prelude::*;
use handcount::train::{Backend, loss, step};
use std::time::Instant;

const EVERY: usize = 25;

/// Median time of a backward pass through one tiny graph, in microseconds.
fn probe(device: &Device) -> f64 {
    let mut t: Vec<f64> = (0..7)
        .map(|_| {
            let x = Tensor::<1>::ones([1], device).require_grad();
            let s = Instant::now();
            let _ = (x * 2.0).sum().backward();
            s.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[3]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args.get(1).map_or("supcon", String::as_str).to_string();
    let replicas: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2);
    let steps: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(200);
    let device = Backend::Flex.device();
    device.seed(1);
    let mut model = handcount::train::model::CountModel::new(6, &device);
    let mut optim = AdamConfig::new().init();
    let ce = burn::nn::loss::CrossEntropyLossConfig::new().init(&device);
    let labels: Vec<u32> = (0..16).map(|i| i % 6).collect();
    let frozen = model.embedder.valid();
    println!("mode {mode}, {replicas} replicas, batch 16 at 32x32 tiled input");
    println!("step  probe_us  step_ms");
    let mut t0 = Instant::now();
    for k in 0..=steps {
        if k % EVERY == 0 {
            let ms = t0.elapsed().as_secs_f64() * 1e3 / EVERY as f64;
            println!("{k:5} {:9.1} {:8.2}", probe(&device), if k == 0 { 0.0 } else { ms });
            t0 = Instant::now();
        }
        let x = Tensor::<4>::random([16, 3, 32, 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let grads = match mode.as_str() {
            "supcon" => step::supcon(&model, x, &labels, 0.1, replicas, &mut loss::Memory::new(0), None).2,
            "classifier" => step::classifier(&model, &frozen, x, &labels, &ce, replicas).2,
            _ => step::cross_entropy(&model, x, &labels, &ce, replicas).2,
        };
        model = optim.step(1e-3, model, grads);
    }
}
