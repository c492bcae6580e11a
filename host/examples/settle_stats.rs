//! How often a settling attempt is thrown away, and why, per shape and count:
//! the aid for tuning the settling step (`cargo run --release --example settle_stats`).
use handcount::parry3d::math::Vec3;
use handcount::sim::scene::{ObjectShape, Reject, try_settle};
use std::collections::BTreeMap;

fn main() {
    let mut rng = handcount::sim::capture_rng(1, 0);
    println!("{:>8} count  ok  placement escaped penetrating unsupported  ms/attempt", "shape");
    for shape in ObjectShape::ALL {
        for count in 1..=5 {
            let mut hist: BTreeMap<&str, usize> = BTreeMap::new();
            let t = std::time::Instant::now();
            for _ in 0..100 {
                let key = match try_settle(&mut rng, shape, count, Vec3::Z, 0.0) {
                    Ok(_) => "ok",
                    Err(Reject::Placement) => "placement",
                    Err(Reject::Escaped) => "escaped",
                    Err(Reject::Penetrating(..)) => "penetrating",
                    Err(Reject::Unsupported) => "unsupported",
                };
                *hist.entry(key).or_default() += 1;
            }
            let h = |k| hist.get(k).copied().unwrap_or(0);
            println!(
                "{:>8} {count:>5} {:>3} {:>10} {:>7} {:>11} {:>11}  {:.2}",
                shape.name(),
                h("ok"),
                h("placement"),
                h("escaped"),
                h("penetrating"),
                h("unsupported"),
                t.elapsed().as_secs_f64() * 10.0
            );
        }
    }
}
