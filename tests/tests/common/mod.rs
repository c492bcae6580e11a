//! Helpers that more than one test file needs (each file under tests/ is a
//! crate of its own, so they share this module by `mod common;`).
#![allow(dead_code)] // each file uses some of them

use burn::prelude::*;
use handcount::dataset::{self, LoadOptions, simulate_to_dir};
use handcount::quantize::{self, float::FloatNet, int8::Calibration, net::QuantNet};
use handcount::sim::{CountSpec, ObjectShape, SimConfig};
use handcount::train::{
    Backend,
    model::{CountModel, NetConfig},
};
use indicatif::ProgressBar;

/// A random network (batch norm statistics moved off their defaults), folded,
/// calibrated on a few simulated captures and quantized.
pub fn random_blob(view: u32, seed: u64, dir: &std::path::Path) -> (FloatNet, QuantNet, Vec<u8>, dataset::Dataset) {
    random_blob_of(&NetConfig::new(6), view, seed, dir)
}

/// [`random_blob`] of a network of shape `config`.
pub fn random_blob_of(
    config: &NetConfig,
    view: u32,
    seed: u64,
    dir: &std::path::Path,
) -> (FloatNet, QuantNet, Vec<u8>, dataset::Dataset) {
    let device = Backend::Flex.device();
    // The device's random generator is one for the whole process: tests on
    // other threads drawing from it between the seed and the last draw
    // would make the network depend on timing (an empirical-bias test failed
    // so once, its classifier drawn after the lock). One seeded build at a
    // time.
    static SEEDED: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let guard = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let model: CountModel = config.init(&device);
    for _ in 0..2 {
        let x = Tensor::<4>::random(
            [4, 3, 2 * view as usize, 2 * view as usize],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let _ = model.embedder.project(x);
    }
    model.embedder.sync_running_stats();
    // Burn initialises parameters lazily, at first use: fold (which reads
    // every one, the classifier's too) before another test may draw.
    let net = FloatNet::fold(&model);
    drop(guard);
    let cfg = SimConfig {
        shape: ObjectShape::Cube,
        n: 24,
        seed,
        size: view,
        counts: CountSpec::Balanced,
        ..SimConfig::default()
    };
    simulate_to_dir(&cfg, dir, &ProgressBar::hidden()).unwrap();
    let set = dataset::load(dir, &LoadOptions { size: view, ..LoadOptions::default() }).unwrap();
    let options = Calibration { captures: 8, bias_passes: 1, ..Calibration::default() };
    let e = quantize::export(&net, &set, &options, &[], None).unwrap();
    (net, e.net, e.bytes, set)
}

/// A tiny simulated set: 48 spheres at 16 px, counts 0 and 3.
pub fn tiny_set(dir: &std::path::Path) -> dataset::Dataset {
    // Small views keep the run to seconds; counts 0 and 3 are easy to tell apart.
    let cfg = SimConfig {
        shape: ObjectShape::Sphere,
        n: 48,
        seed: 21,
        size: 16,
        max_count: 3,
        counts: CountSpec::Weights(vec![1.0, 0.0, 0.0, 1.0]),
        ..SimConfig::default()
    };
    simulate_to_dir(&cfg, dir, &ProgressBar::hidden()).unwrap();
    dataset::load(dir, &LoadOptions { size: 16, ..LoadOptions::default() }).unwrap()
}

/// A tiny run's options on [`tiny_set`].
pub fn tiny_config() -> handcount::train::TrainConfig {
    use handcount::train::{RunOptions, Schedule, TrainConfig, model::NetConfig};
    TrainConfig {
        net: NetConfig::new(4).with_view_size(16),
        // One replica and a constant rate, not the recipe's: a few steps
        // each, and the simulated runs below set their own.
        run: RunOptions {
            batch: 16,
            augment: false,
            seed: 5,
            replicas: 1,
            schedule: Schedule::Constant,
            warmup_steps: 0,
            ..RunOptions::default()
        },
        contrastive_epochs: 4,
        classifier_epochs: 4,
        backend: Backend::Flex,
        ..TrainConfig::default()
    }
}

/// The kernel sets this CPU runs (portable first), each x86 set it lacks
/// named on stderr: a run on a smaller CPU says what it did not check
/// instead of passing quietly on fewer sets.
pub fn kernel_sets() -> Vec<handcount_core::forward::Kernels> {
    use handcount_core::forward::Kernels;
    let have = Kernels::available();
    #[cfg(target_arch = "x86_64")]
    for k in [Kernels::Avx2, Kernels::Avx512Vnni] {
        if !have.contains(&k) {
            eprintln!("skipped the {k:?} kernels: this CPU lacks their instructions (checked: {have:?})");
        }
    }
    have.to_vec()
}
