//! Time the simulator's phases per capture (settle, render, tactile, PNG): a tuning aid.
use handcount::parry3d::math::Vec3;
use handcount::sim::{self, ObjectShape, SimConfig};
use std::time::Instant;
fn main() {
    for shape in ObjectShape::ALL {
        let config = SimConfig { shape, n: 300, ..SimConfig::default() };
        let t = Instant::now();
        let caps: Vec<_> = (0..config.n).map(|i| sim::simulate_capture(&config, i).unwrap()).collect();
        let total = t.elapsed().as_secs_f64() / config.n as f64;
        let t = Instant::now();
        for (i, c) in caps.iter().enumerate() {
            let mut rng = sim::capture_rng(99, i);
            std::hint::black_box(sim::scene::settle(&mut rng, shape, c.count, Vec3::Z).unwrap());
        }
        let settle = t.elapsed().as_secs_f64() / config.n as f64;
        let t = Instant::now();
        for c in &caps {
            for v in &c.views {
                std::hint::black_box(handcount::dataset::write::encode_png(v, 64));
            }
        }
        let png = t.elapsed().as_secs_f64() / config.n as f64;
        println!(
            "{:>8}: capture {:.3} ms (settle ~{:.3} ms), png x4 {:.3} ms",
            shape.name(),
            total * 1e3,
            settle * 1e3,
            png * 1e3
        );
    }
}
