//! The convolution on x86_64 CPUs with AVX-512 VNNI (`vpdpbusd`: 64 u8 x i8
//! products summed into 16 i32 lanes per instruction), bit-exact with the
//! portable [`super::conv2d`]: integer sums are exact in both, and the
//! requantization here is the contract's, lane by lane in i64.
//!
//! Tensors in u8 form and weights in the packed layout of [`super::packed`]
//! (made once by the plan). The accumulators of one pixel are one register
//! of 16 output channels (a channel block); each 4-byte group of the pixel's
//! patch is broadcast to all lanes and multiplied with one 64-byte group of
//! packed weights. When `c_in` is a multiple of 4 the groups are read
//! straight from the input tensor for pixels whose kernel window lies inside
//! it; border pixels (and the stem, `c_in = 3`) have their patch gathered
//! first, padding included. Up to [`PIXELS`] pixels share each weight load.
//!
//! Used only when [`available`] says the CPU and OS support it: compiled in on
//! every x86_64 target, chosen at run time by `cpuid` (or statically when the
//! build enables `avx512vnni`). The same tests run against both kernels.
#![allow(unsafe_code)]

use super::packed::{self, GROUP, Geometry, PackedConv, PackedShortcut, Source, as_u8};
use super::{KernelError, MAX_CHANNELS, Tensor};
use crate::quant::Requant;
use core::arch::x86_64::*;
use core::sync::atomic::{AtomicU8, Ordering};

pub use super::packed::to_u8_form;

/// Pixels whose accumulators are computed together (one register each).
pub const PIXELS: usize = 8;
/// Lanes (output channels) per block.
const LANES: usize = packed::LANES;
/// Longest patch: a 3x3 kernel over [`MAX_CHANNELS`] channels (a multiple of 4).
const MAX_TAPS: usize = 9 * MAX_CHANNELS;

static DETECTED: AtomicU8 = AtomicU8::new(0);

/// Whether this CPU and its OS run the AVX-512 VNNI kernel (AVX-512 F, BW and
/// VNNI, and the OS saving the ZMM registers). Detected once.
pub fn available() -> bool {
    if cfg!(all(target_feature = "avx512f", target_feature = "avx512bw", target_feature = "avx512vnni")) {
        return true;
    }
    match DETECTED.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let yes = detect();
            DETECTED.store(if yes { 2 } else { 1 }, Ordering::Relaxed);
            yes
        }
    }
}

fn detect() -> bool {
    #[allow(unused_unsafe)] // `__cpuid_count` is safe in newer compilers
    // SAFETY: cpuid exists on every x86_64 CPU.
    let (leaf1, leaf7) = unsafe { (__cpuid_count(1, 0), __cpuid_count(7, 0)) };
    let xsave = leaf1.ecx & (1 << 26) != 0 && leaf1.ecx & (1 << 27) != 0; // XSAVE, OSXSAVE
    let cpu = leaf7.ebx & (1 << 16) != 0 && leaf7.ebx & (1 << 30) != 0 && leaf7.ecx & (1 << 11) != 0;
    if !(xsave && cpu) {
        return false;
    }
    // SAFETY: the CPU supports XSAVE and the OS enabled it (checked above).
    let xcr0 = unsafe { super::xcr0() };
    // SSE, AVX, opmask, ZMM0-15 upper halves, ZMM16-31.
    xcr0 & 0b1110_0110 == 0b1110_0110
}

/// [`super::conv2d`] over tensors in u8 form (`x`, the shortcut's input and
/// `out`; zero points stay those of the i8 values) with packed weights.
/// Returns [`KernelError::Unsupported`] when [`available`] is false.
pub fn conv2d(
    x: &Tensor,
    conv: &PackedConv,
    shortcut: Option<&PackedShortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let (oh, ow) = packed::check(x, conv, shortcut, zp_out, out)?;
    if !available() {
        return Err(KernelError::Unsupported);
    }
    // SAFETY: the CPU has the features (just checked) and `packed::check`
    // validated every shape, length and zero point the kernel relies on.
    unsafe { conv_u8(x, conv, shortcut, zp_out, relu, out, (oh, ow)) };
    Ok(())
}

/// Per-lane i64 requantization constants of one channel block: `m`, `n` and
/// `2^(n-1)`, low and high eight lanes.
#[derive(Clone, Copy)]
struct Lanes64 {
    m: [__m512i; 2],
    n: [__m512i; 2],
    round: [__m512i; 2],
}

#[target_feature(enable = "avx512f")]
fn lanes64(rq: &[Requant], co0: usize, c_out: usize) -> Lanes64 {
    let mut m = [0i64; LANES];
    let mut n = [1i64; LANES];
    for lane in 0..LANES.min(c_out - co0) {
        let r = rq[co0 + lane];
        m[lane] = r.m as i64;
        n[lane] = r.n.clamp(1, 62) as i64; // as `Requant::rescale` does
    }
    let load = |v: &[i64; LANES], half: usize| {
        let mut a = [0i64; 8];
        a.copy_from_slice(&v[half * 8..half * 8 + 8]);
        // SAFETY: reads 64 bytes from a 64-byte array.
        unsafe { _mm512_loadu_si512(a.as_ptr().cast()) }
    };
    let round: [i64; LANES] = core::array::from_fn(|i| 1i64 << (n[i] - 1));
    Lanes64 { m: [load(&m, 0), load(&m, 1)], n: [load(&n, 0), load(&n, 1)], round: [load(&round, 0), load(&round, 1)] }
}

/// `(a * m + 2^(n-1)) >> n` on eight i64 lanes holding i32 values.
#[target_feature(enable = "avx512f")]
fn rescale64(a: __m512i, q: &Lanes64, half: usize) -> __m512i {
    _mm512_srav_epi64(_mm512_add_epi64(_mm512_mul_epi32(a, q.m[half]), q.round[half]), q.n[half])
}

#[target_feature(enable = "avx512f")]
fn clamp64(v: __m512i, lo: i64, hi: i64) -> __m512i {
    _mm512_min_epi64(_mm512_max_epi64(v, _mm512_set1_epi64(lo)), _mm512_set1_epi64(hi))
}

/// Sixteen i32 accumulators as two registers of eight i64.
#[target_feature(enable = "avx512f")]
fn widen(a: __m512i) -> [__m512i; 2] {
    [_mm512_cvtepi32_epi64(_mm512_castsi512_si256(a)), _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(a))]
}

/// The output bytes (u8 form) of one pixel's channel block: the contract's
/// `clamp(zp_out + rescale(acc + rescale_sc(acc_sc)), lo, 127)`, with the
/// shortcut's term saturated to i32 and the sum saturated to i32 as
/// `i32::saturating_add` does.
#[target_feature(enable = "avx512f")]
fn output_bytes(acc: __m512i, sc: Option<(__m512i, &Lanes64)>, rq: &Lanes64, zp_out: i32, lo: i32) -> [u8; LANES] {
    let (i32_lo, i32_hi) = (i32::MIN as i64, i32::MAX as i64);
    let a = widen(acc);
    let s = sc.map(|(s, q)| (widen(s), q));
    let mut bytes = [0u8; LANES];
    for half in 0..2 {
        let mut v = a[half];
        if let Some((s, q)) = &s {
            let add = clamp64(rescale64(s[half], q, half), i32_lo, i32_hi);
            v = clamp64(_mm512_add_epi64(v, add), i32_lo, i32_hi);
        }
        // rescale saturates to i32 and then adds zp_out saturating; clamping
        // the i64 result to [lo, 127] - zp_out first is the same.
        let v = clamp64(rescale64(v, rq, half), (lo - zp_out) as i64, (127 - zp_out) as i64);
        let v = _mm512_add_epi64(v, _mm512_set1_epi64(zp_out as i64 + 128));
        let b = _mm512_cvtepi64_epi8(v);
        let mut eight = [0u8; 16];
        // SAFETY: writes 16 bytes into a 16-byte array.
        unsafe { _mm_storeu_si128(eight.as_mut_ptr().cast(), b) };
        bytes[half * 8..half * 8 + 8].copy_from_slice(&eight[..8]);
    }
    bytes
}

/// The accumulators of up to [`PIXELS`] pixels of one channel block.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn accumulate(src: &Source, packed: &[u8], init: __m512i) -> [__m512i; PIXELS] {
    macro_rules! run {
        ($($p:literal)*) => {
            match src.bases.len() {
                $($p => {
                    let acc = accumulate_n::<$p>(src, packed, init);
                    let mut all = [init; PIXELS];
                    all[..$p].copy_from_slice(&acc);
                    all
                })*
                _ => [init; PIXELS],
            }
        };
    }
    run!(1 2 3 4 5 6 7 8)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn accumulate_n<const P: usize>(src: &Source, packed: &[u8], init: __m512i) -> [__m512i; P] {
    let mut acc = [init; P];
    // Every read below is inside `src.bytes` and `packed`: checked here once.
    if !src.in_bounds::<P>(packed) {
        return acc;
    }
    let g = src.groups_per_tap;
    let bases: [usize; P] = core::array::from_fn(|j| src.bases[j]);
    let x = src.bytes.as_ptr();
    let mut wp = packed.as_ptr();
    for &off in src.offsets {
        for gi in 0..g {
            // SAFETY: `wp` advances one 64-byte group per step, offsets.len()
            // * g steps in all, within `packed` (checked above).
            let w = unsafe { _mm512_loadu_si512(wp.cast()) };
            wp = wp.wrapping_add(GROUP);
            for j in 0..P {
                // SAFETY: bases[j] + off + 4 * gi + 4 <= bases[j] + last <=
                // bytes.len() (offsets ascend; checked above).
                let a = unsafe { x.add(bases[j] + off + 4 * gi).cast::<i32>().read_unaligned() };
                acc[j] = _mm512_dpbusd_epi32(acc[j], _mm512_set1_epi32(a), w);
            }
        }
    }
    acc
}

/// Accumulators of the pixels `xs` of row `oy` for one convolution.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn accumulate_pixels(
    input: (&[u8], i32),
    g: &Geometry,
    row: (usize, &[usize]),
    packed: &[u8],
    init: __m512i,
    patches: &mut [u8; PIXELS * MAX_TAPS],
) -> [__m512i; PIXELS] {
    let (mut bases, mut offsets) = ([0usize; PIXELS], [0usize; 9]);
    accumulate(&g.source(input, row, patches, &mut bases, &mut offsets), packed, init)
}

#[target_feature(enable = "avx512f")]
fn load_i32x16(v: &[i32]) -> __m512i {
    let mut a = [0i32; LANES];
    let n = v.len().min(LANES);
    a[..n].copy_from_slice(&v[..n]);
    // SAFETY: reads 64 bytes from a 64-byte array.
    unsafe { _mm512_loadu_si512(a.as_ptr().cast()) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn conv_u8(
    x: &Tensor,
    conv: &PackedConv,
    shortcut: Option<&PackedShortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
    (oh, ow): (usize, usize),
) {
    let lo = if relu { zp_out } else { -128 };
    let g = Geometry::of(x, conv);
    let bytes = as_u8(x.data);
    let sc = shortcut.map(|s| (s, Geometry::of(&s.input, &s.conv), as_u8(s.input.data)));
    let mut patches = [0u8; PIXELS * MAX_TAPS];
    let c_out = conv.c_out;
    for co0 in (0..c_out).step_by(LANES) {
        let lanes = LANES.min(c_out - co0);
        let block = co0 / LANES;
        let weights = &conv.weights[block * g.block_len()..][..g.block_len()];
        let init_v = load_i32x16(&conv.init[co0..c_out]);
        let rq = lanes64(conv.requant, co0, c_out);
        let sc_block = sc.map(|(s, sg, sb)| {
            let w = &s.conv.weights[block * sg.block_len()..][..sg.block_len()];
            (s, sg, sb, w, load_i32x16(&s.conv.init[co0..c_out]), lanes64(s.to_main, co0, c_out))
        });
        for oy in 0..oh {
            for (xs, n) in g.runs::<PIXELS>(oy, ow) {
                let xs = &xs[..n];
                let acc = accumulate_pixels((bytes, x.zero_point), &g, (oy, xs), weights, init_v, &mut patches);
                let mut acc_sc = None;
                if let Some((s, sg, sb, w, init, q)) = &sc_block {
                    let a = accumulate_pixels((sb, s.input.zero_point), sg, (oy, xs), w, *init, &mut patches);
                    acc_sc = Some((a, q));
                }
                for (j, &px) in xs.iter().enumerate() {
                    let sc_j = acc_sc.as_ref().map(|(a, q)| (a[j], *q));
                    let b = output_bytes(acc[j], sc_j, &rq, zp_out, lo);
                    let dst = &mut out[(oy * ow + px) * c_out + co0..][..lanes];
                    for (d, &v) in dst.iter_mut().zip(&b[..lanes]) {
                        *d = v as i8;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vnni_kernel_matches_the_portable_one_bit_for_bit() {
        if !available() {
            // Nothing to compare on this CPU: said, not passed silently.
            extern crate std;
            std::eprintln!("skipped: this CPU has no AVX-512 VNNI (the kernel is compared wherever it has)");
            return;
        }
        assert_eq!(super::super::testing::random_convolutions_agree(conv2d), 245);
    }

    #[test]
    fn bad_arguments_are_the_portable_kernels_errors() {
        super::super::testing::bad_arguments_are_refused(conv2d);
    }
}
