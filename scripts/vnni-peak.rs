//! This CPU's AVX-512 VNNI ceiling for one core: `vpdpbusd` on sixteen
//! independent zmm accumulators, nothing else in the loop (no loads), so
//! its rate is what the instruction itself can do. The large layers of
//! `handcount bench --layers` are quoted as a share of it. Not part of the
//! build; run it beside the bench, pinned to the same core:
//!
//!     rustc -C opt-level=3 -C target-cpu=native scripts/vnni-peak.rs -o /tmp/vnni-peak
//!     taskset -c 1 /tmp/vnni-peak
use std::arch::x86_64::*;
use std::hint::black_box;
use std::time::Instant;

#[target_feature(enable = "avx512f,avx512vnni")]
fn run(n: usize) -> i32 {
    let (x, w) = (_mm512_set1_epi32(black_box(0x0506_0708)), _mm512_set1_epi32(black_box(0x0102_0304)));
    let mut acc: [__m512i; 16] = std::array::from_fn(|i| _mm512_set1_epi32(black_box(i as i32)));
    for _ in 0..n {
        for a in acc.iter_mut() {
            *a = _mm512_dpbusd_epi32(*a, x, w);
        }
    }
    acc.iter().fold(0, |s, &a| s.wrapping_add(_mm512_reduce_add_epi32(a)))
}

fn main() {
    if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vnni")) {
        eprintln!("this CPU has no AVX-512 VNNI");
        std::process::exit(1);
    }
    let n = 20_000_000;
    let mut rates = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        // SAFETY: the features were detected above.
        black_box(unsafe { run(n) });
        rates.push((16 * n) as f64 / t.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    let median = rates[2];
    println!("vpdpbusd zmm: {:.2} per ns, {:.0} GMAC/s (64 int8 products each; median of 5)", median * 1e-9, median * 64e-9);
}
