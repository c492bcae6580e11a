//! What plain Rust can get from the portable kernels' inner loop on x86-64,
//! against the same loop written with SSE2 (which every x86-64 CPU has), on
//! the network's tap counts. Not part of the build; run it with
//!
//!     rustc -C opt-level=3 scripts/dot-ceiling.rs -o /tmp/dot-ceiling
//!     taskset -c 1 /tmp/dot-ceiling
//!
//! `plain` is the loop of `handcount_core::kernels::dot4` (four output
//! pixels, one weight row of i8, patches of i16). LLVM vectorises it by
//! widening every value to an i32 lane and multiplying with `pmaddwd` on
//! half-empty registers (4 products per instruction, not 8): see its
//! disassembly (`objdump -d /tmp/dot-ceiling | grep -A40 'dot_ceiling5plain'`).
//! `sse2` does the pairwise multiply-add `pmaddwd` was made for.
use std::hint::black_box;
use std::time::Instant;

const PIXELS: usize = 4;

#[inline(never)]
fn plain(a: [&[i16]; PIXELS], w: &[u8], c_out: usize, taps: usize, out: &mut [[i32; PIXELS]]) {
    for (co, out) in out.iter_mut().enumerate().take(c_out) {
        let w = &w[co * taps..][..taps];
        let [a0, a1, a2, a3] = a.map(|a| &a[..taps]);
        let (mut s0, mut s1, mut s2, mut s3) = (0i32, 0i32, 0i32, 0i32);
        for i in 0..taps {
            let w = w[i] as i8 as i32;
            s0 = s0.wrapping_add(a0[i] as i32 * w);
            s1 = s1.wrapping_add(a1[i] as i32 * w);
            s2 = s2.wrapping_add(a2[i] as i32 * w);
            s3 = s3.wrapping_add(a3[i] as i32 * w);
        }
        *out = [s0, s1, s2, s3];
    }
}

#[inline(never)]
fn sse2(a: [&[i16]; PIXELS], w: &[u8], c_out: usize, taps: usize, out: &mut [[i32; PIXELS]]) {
    use std::arch::x86_64::*;
    assert!(taps % 8 == 0 && w.len() >= c_out * taps && a.iter().all(|a| a.len() >= taps));
    for (co, out) in out.iter_mut().enumerate().take(c_out) {
        // SAFETY: SSE2 is part of x86-64; every load lies inside the slices (asserted).
        unsafe {
            let mut s = [_mm_setzero_si128(); PIXELS];
            for i in (0..taps).step_by(8) {
                let w8 = _mm_loadl_epi64(w.as_ptr().add(co * taps + i) as *const __m128i);
                let w16 = _mm_srai_epi16(_mm_unpacklo_epi8(w8, w8), 8);
                for p in 0..PIXELS {
                    let x = _mm_loadu_si128(a[p].as_ptr().add(i) as *const __m128i);
                    s[p] = _mm_add_epi32(s[p], _mm_madd_epi16(x, w16));
                }
            }
            let sum = |v: __m128i| {
                let v = _mm_add_epi32(v, _mm_shuffle_epi32(v, 0x4e));
                _mm_cvtsi128_si32(_mm_add_epi32(v, _mm_shuffle_epi32(v, 0xb1)))
            };
            *out = s.map(sum);
        }
    }
}

type Dot = fn([&[i16]; PIXELS], &[u8], usize, usize, &mut [[i32; PIXELS]]);

fn main() {
    println!("taps  c_out  plain GMAC/s  sse2 GMAC/s  ratio   (median of 9)");
    // The stem's 27 taps padded to 32, then the block convolutions' 3x3 rows.
    for (taps, c_out) in [(32, 16), (144, 24), (224, 24), (432, 48), (576, 64)] {
        let a: Vec<Vec<i16>> =
            (0..PIXELS).map(|p| (0..taps).map(|i| ((i * 7 + p * 13) % 511) as i16 - 255).collect()).collect();
        let w: Vec<u8> = (0..taps * c_out).map(|i| (i * 31 % 255) as u8).collect();
        let a: [&[i16]; PIXELS] = std::array::from_fn(|p| &a[p][..]);
        let mut want = vec![[0; PIXELS]; c_out];
        plain(a, &w, c_out, taps, &mut want);
        let mut rates = vec![];
        for f in [plain as Dot, sse2 as Dot] {
            let mut got = vec![[0; PIXELS]; c_out];
            f(a, &w, c_out, taps, &mut got);
            assert_eq!(got, want);
            let reps = 40_000_000 / (taps * c_out);
            let mut times: Vec<f64> = (0..9)
                .map(|_| {
                    let t = Instant::now();
                    for _ in 0..reps {
                        f(black_box(a), black_box(&w), c_out, taps, &mut got);
                        black_box(&got);
                    }
                    t.elapsed().as_secs_f64()
                })
                .collect();
            times.sort_by(f64::total_cmp);
            rates.push((reps * taps * c_out * PIXELS) as f64 / times[4] / 1e9);
        }
        println!("{taps:4}  {c_out:5}  {:12.1}  {:11.1}  {:5.2}x", rates[0], rates[1], rates[1] / rates[0]);
    }
}
