//! Where one batch-32 stage-1 training step spends its time, part by part
//! (`handcount::research::profile`), then whole steps with 1 and 2 replicas and
//! the simulator's cost per capture; each with the training convolutions
//! (`handcount_net::train_kernels`) and with Burn's own, alternating:
//! `cargo run --release -p handcount --example step_profile [REPS]`.
//! Run it pinned for a one-core figure: `taskset -c 0 ... --example step_profile`.
use burn::optim::AdamConfig;
use handcount::research::profile;
use handcount::sim::ObjectShape;
use handcount::train::source::SimulatedData;
use handcount::train::{Backend, loss, model::CountModel, step};
use std::time::Instant;

fn main() {
    let reps: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(7);
    let device = Backend::Flex.device();
    device.seed(1);
    let sim = SimulatedData {
        shape: ObjectShape::Sphere,
        captures_per_epoch: 64,
        seed: 5,
        held_out_captures: 0,
        held_out_seed: 6,
        held_out_counts: handcount::sim::CountSpec::Balanced,
        randomize: Default::default(),
    };
    let t = Instant::now();
    let set = sim.epoch(0, 64, 5, false).expect("simulates");
    let per_capture = t.elapsed().as_secs_f64() / set.len() as f64;
    println!("rayon threads: {}", rayon::current_num_threads());
    println!("{}", profile::table(&profile::stage1(&set, 32, 64, reps, &device)));
    println!("simulator, one thread: {:.2} ms per capture ({:.0} captures/s)", 1e3 * per_capture, 1.0 / per_capture);

    // Whole steps, as `train` runs them.
    let labels: Vec<u32> = (0..32u32).map(|i| (i / 2) % 6).collect();
    let samples: Vec<usize> = (0..32).map(|i| i / 2).collect();
    let mut rng = handcount::sim::capture_rng(3, 4);
    // Both convolution paths alternate, so the machine's drift hits both.
    for (replicas, own) in [(1, false), (1, true), (2, false), (2, true), (2, false), (2, true)] {
        handcount::train::model::train_kernels::OWN_KERNELS.store(own, std::sync::atomic::Ordering::Relaxed);
        let mut model = CountModel::new(6, &device);
        let mut optim = AdamConfig::new().init();
        let mut times = Vec::new();
        for _ in 0..reps {
            let x = handcount::train::data::batch(
                &set,
                handcount::train::data::Views::Tiled,
                &samples,
                handcount::train::data::Augment::DEFAULT,
                &mut rng,
                &device,
            );
            let t = Instant::now();
            let (_, _, grads) = step::supcon(&model, x, &labels, 0.1, replicas, &mut loss::Memory::new(0), None);
            model = optim.step(1e-3, model, grads);
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        println!(
            "stage-1 step, batch 32, {replicas} replica(s), {} convolutions: median {:.3} s (min {:.3}, max {:.3}) = {:.0} captures/s",
            if own { "own" } else { "Burn's" },
            times[reps / 2],
            times[0],
            times[reps - 1],
            16.0 / times[reps / 2]
        );
    }
}
