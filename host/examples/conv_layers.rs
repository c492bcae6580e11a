//! Time each convolution of the shipped network's shape with the AVX-512
//! VNNI kernel and the portable one (synthetic data), to see where an
//! inference spends its time.
//!
//!     cargo run --release -p handcount --example conv_layers   # VNNI_ONLY=1: skip the portable kernel
use handcount_core::kernels::{self, Conv, Shortcut, Tensor, avx512};
use handcount_core::quant::Requant;
use std::time::Instant;

/// Name, input side, c_in, c_out, k, stride, fused 1x1 shortcut from (side, c).
type Layer = (&'static str, usize, usize, usize, usize, usize, Option<(usize, usize)>);

fn main() {
    let layers: [Layer; 7] = [
        ("stem", 128, 3, 16, 3, 2, None),
        ("b1.conv1", 64, 16, 24, 3, 2, None),
        ("b1.conv2+sc", 32, 24, 24, 3, 1, Some((64, 16))),
        ("b2.conv1", 32, 24, 48, 3, 2, None),
        ("b2.conv2+sc", 16, 48, 48, 3, 1, Some((32, 24))),
        ("b3.conv1", 16, 48, 64, 3, 2, None),
        ("b3.conv2+sc", 8, 64, 64, 3, 1, Some((16, 48))),
    ];
    let rq = [Requant { m: 1 << 30, n: 38 }; 128];
    let bias = [100i32; 128];
    let w: Vec<u8> = (0..9 * 128 * 128).map(|i| (i * 37 % 251) as u8 & 0x7f).collect();
    let x: Vec<i8> = (0..128 * 128 * 64).map(|i| (i * 13 % 255) as i8).collect();
    let mut out = vec![0i8; 128 * 128 * 64];
    let (mut total_v, mut total_p) = (0.0, 0.0);
    for (name, side, c_in, c_out, k, stride, sc) in layers {
        let t = Tensor { data: &x[..side * side * c_in], h: side, w: side, c: c_in, zero_point: -3 };
        let conv = Conv { k, stride, c_out, weights: &w, bias: &bias, requant: &rq };
        let o = conv.out_side(side);
        let shortcut = sc.map(|(s, c)| Shortcut {
            input: Tensor { data: &x[..s * s * c], h: s, w: s, c, zero_point: 5 },
            conv: Conv { k: 1, stride: 2, c_out, weights: &w, bias: &bias, requant: &rq },
            to_main: &rq,
        });
        let macs = o * o * c_out * (k * k * c_in + sc.map_or(0, |(_, c)| c));
        let time = |f: &mut dyn FnMut()| {
            let mut v: Vec<f64> = (0..31)
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .collect();
            v.sort_by(f64::total_cmp);
            v[15]
        };
        let vnni = time(&mut || avx512::conv2d(&t, &conv, shortcut.as_ref(), 0, true, &mut out).unwrap());
        let port = if std::env::var_os("VNNI_ONLY").is_some() {
            1.0
        } else {
            time(&mut || kernels::conv2d(&t, &conv, shortcut.as_ref(), 0, true, &mut out).unwrap())
        };
        total_v += vnni;
        total_p += port;
        println!(
            "{name:<12} {:>6.2} M MAC  vnni {:>7.1} us ({:>5.1} GMAC/s)  portable {:>7.1} us ({:>4.1} GMAC/s)",
            macs as f64 / 1e6,
            vnni * 1e6,
            macs as f64 / vnni / 1e9,
            port * 1e6,
            macs as f64 / port / 1e9
        );
    }
    println!("convolutions: vnni {:.0} us, portable {:.0} us (medians of 31)", total_v * 1e6, total_p * 1e6);
}
