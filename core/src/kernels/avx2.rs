//! The convolution on x86_64 CPUs with AVX2 (no AVX-512), bit-exact with the
//! portable [`super::conv2d`].
//!
//! Same tensors (u8 form) and packed weights as [`super::avx512`]
//! ([`super::packed`]). AVX2 has no u8 x i8 dot product that cannot saturate
//! (`vpmaddubsw` saturates at i16), so each 64-byte weight group is widened
//! to i16 once (`vpmovsxbw`, four registers of 4 channels x 4 taps) and
//! multiplied with the pixel's 4 taps, also widened and repeated in every
//! 64-bit lane, by `vpmaddwd` (i16 pairs summed into i32, exact). A pixel's
//! 16 channels then sit in four registers as two partial sums each (taps
//! 0+1 and 2+3 of every group), added across lanes only once at the end.
//! Up to [`PIXELS`] pixels share each widened weight group.
//!
//! The stem (3 input channels: every pixel read through a gathered patch)
//! has its own loop (`conv_stem`): the patches of a run of pixels are
//! gathered and widened to i16 ahead of their use and the block's weights
//! widened once, so the taps are one broadcast from memory, and no load
//! waits on the small stores that built its patch.
//!
//! The requantization is the contract's in i64: `vpmuldq` on the even and the
//! odd i32 lanes, the arithmetic shift built from the logical one
//! (`x >> n = ((x + 2^63) >>> n) - 2^(63 - n)`), clamps by compare and blend;
//! where every shift is at least 32 and there is no shortcut (the shipped
//! models' plain convolutions: 36..41), only the products' high halves are
//! needed and the rest is i32 work on 8 lanes (`output8`).
//!
//! Used only when [`available`] says the CPU and OS support AVX2 (chosen at
//! run time by `cpuid`); the same tests run against it as against the others.
#![allow(unsafe_code)]

use super::packed::{self, GROUP, Geometry, PackedConv, PackedShortcut, Source, as_u8};
use super::{KernelError, MAX_CHANNELS, Tensor};
use crate::quant::Requant;
use core::arch::x86_64::*;
use core::sync::atomic::{AtomicU8, Ordering};

/// Pixels whose accumulators are computed together (four registers each).
pub const PIXELS: usize = 2;
const LANES: usize = packed::LANES;
const MAX_TAPS: usize = 9 * MAX_CHANNELS;

static DETECTED: AtomicU8 = AtomicU8::new(0);

/// Whether this CPU and its OS run the AVX2 kernel (AVX2, and the OS saving
/// the YMM registers). Detected once.
pub fn available() -> bool {
    if cfg!(target_feature = "avx2") {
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
    let os = leaf1.ecx & (1 << 27) != 0 && leaf1.ecx & (1 << 28) != 0; // OSXSAVE, AVX
    if !(os && leaf7.ebx & (1 << 5) != 0) {
        return false;
    }
    // SAFETY: the CPU supports XSAVE and the OS enabled it (checked above).
    let xcr0 = unsafe { super::xcr0() };
    xcr0 & 0b110 == 0b110 // SSE and AVX state
}

/// [`super::conv2d`] over tensors in u8 form with packed weights (as
/// [`super::avx512::conv2d`]). Returns [`KernelError::Unsupported`] when
/// [`available`] is false.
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
    let taps = packed::groups(conv.k * conv.k * conv.c_in) * 4;
    // SAFETY: the CPU has AVX2 (just checked) and `packed::check` validated
    // every shape, length and zero point the kernels rely on.
    unsafe {
        if shortcut.is_none() && !conv.c_in.is_multiple_of(4) && taps <= STEM_TAPS {
            conv_stem(x, conv, zp_out, relu, out, (oh, ow));
        } else {
            conv_u8(x, conv, shortcut, zp_out, relu, out, (oh, ow));
        }
    }
    Ok(())
}

/// One pixel's 16 channels as pair sums: register `q` holds channels
/// `4q..4q + 4`, two i32 each.
type Acc = [__m256i; 4];

/// Requantization constants of 8 channels, split into the even and the odd
/// channels (each in the low half of a 64-bit lane): `m`, `2^(n-1)`, `n`
/// and `2^(63-n)`; and, when every channel shifts by `n >= 32` (`high`),
/// `n - 32` as 8 i32 in channel order (see [`output8`]).
#[derive(Clone, Copy)]
struct Quant8 {
    m: [__m256i; 2],
    round: [__m256i; 2],
    n: [__m256i; 2],
    offset: [__m256i; 2],
    high: bool,
    shift_high: __m256i,
}

#[target_feature(enable = "avx2")]
fn quant8(rq: &[Requant], co0: usize, c_out: usize) -> Quant8 {
    let mut v = [[0i64; 4]; 8]; // m, round, n, offset for even, then odd
    let mut shift_high = [0i32; 8];
    let mut high = true;
    for (lane, shift) in shift_high.iter_mut().enumerate() {
        let (m, n) = match rq.get(co0 + lane).filter(|_| co0 + lane < c_out) {
            Some(r) => (r.m as i64, r.n.clamp(1, 62) as i64), // as `Requant::rescale` does
            None => (0, 32),
        };
        high &= n >= 32;
        *shift = (n - 32).max(0) as i32;
        let (parity, i) = (lane % 2, lane / 2);
        v[parity][i] = m;
        v[2 + parity][i] = 1 << (n - 1);
        v[4 + parity][i] = n;
        v[6 + parity][i] = 1 << (63 - n);
    }
    // SAFETY: each load reads 32 bytes from a 32-byte array.
    let load = |a: &[i64; 4]| unsafe { _mm256_loadu_si256(a.as_ptr().cast()) };
    Quant8 {
        m: [load(&v[0]), load(&v[1])],
        round: [load(&v[2]), load(&v[3])],
        n: [load(&v[4]), load(&v[5])],
        offset: [load(&v[6]), load(&v[7])],
        high,
        // SAFETY: reads 32 bytes from a 32-byte array.
        shift_high: unsafe { _mm256_loadu_si256(shift_high.as_ptr().cast()) },
    }
}

/// The even (`parity` 0) or odd i32 lanes of `a`, sign-extended to i64.
#[target_feature(enable = "avx2")]
fn lanes64(a: __m256i, parity: usize) -> __m256i {
    let a = if parity == 0 { a } else { _mm256_srli_epi64::<32>(a) };
    _mm256_mul_epi32(a, _mm256_set1_epi64x(1))
}

/// `(a * m + 2^(n-1)) >> n` on four i64 lanes whose low halves hold the i32
/// values (the contract's rescale before its saturation).
#[target_feature(enable = "avx2")]
fn rescale(a: __m256i, q: &Quant8, parity: usize) -> __m256i {
    let p = _mm256_add_epi64(_mm256_mul_epi32(a, q.m[parity]), q.round[parity]);
    let biased = _mm256_xor_si256(p, _mm256_set1_epi64x(i64::MIN));
    _mm256_sub_epi64(_mm256_srlv_epi64(biased, q.n[parity]), q.offset[parity])
}

#[target_feature(enable = "avx2")]
fn clamp(v: __m256i, lo: i64, hi: i64) -> __m256i {
    let (lo, hi) = (_mm256_set1_epi64x(lo), _mm256_set1_epi64x(hi));
    let v = _mm256_blendv_epi8(v, lo, _mm256_cmpgt_epi64(lo, v));
    _mm256_blendv_epi8(v, hi, _mm256_cmpgt_epi64(v, hi))
}

/// Output values `0..=255` (u8 form) of 8 channels: the contract's
/// `clamp(zp_out + rescale(acc + rescale_sc(acc_sc)), lo, 127)`, the
/// shortcut's term and the sum saturated to i32 as `i32::saturating_add`
/// does; as 8 i32 lanes in channel order.
///
/// Without a shortcut and with every shift `n >= 32` (`q.high`, the usual
/// case: the multipliers are normalised to 2^30..2^31 and the scale ratios
/// are below 2^-1), the i64 products are only needed for their high
/// halves: `(p + 2^(n-1)) >> n = ((p + 2^(n-1)) >> 32) >> (n - 32)`, both
/// floors, and the first is the high half exactly, an i32. So both
/// parities' high halves are blended into one register and shifted,
/// clamped and offset as i32, 8 lanes at a time.
#[target_feature(enable = "avx2")]
fn output8(acc: __m256i, sc: Option<(__m256i, &Quant8)>, q: &Quant8, zp_out: i32, lo: i32) -> __m256i {
    if sc.is_none() && q.high {
        let even = _mm256_add_epi64(_mm256_mul_epi32(acc, q.m[0]), q.round[0]);
        let odd = _mm256_add_epi64(_mm256_mul_epi32(_mm256_srli_epi64::<32>(acc), q.m[1]), q.round[1]);
        let high = _mm256_blend_epi32::<0b1010_1010>(_mm256_srli_epi64::<32>(even), odd);
        let v = _mm256_srav_epi32(high, q.shift_high);
        let v = _mm256_min_epi32(_mm256_max_epi32(v, _mm256_set1_epi32(lo - zp_out)), _mm256_set1_epi32(127 - zp_out));
        return _mm256_add_epi32(v, _mm256_set1_epi32(zp_out + 128));
    }
    let (i32_lo, i32_hi) = (i32::MIN as i64, i32::MAX as i64);
    let mut half = [acc; 2];
    for (parity, h) in half.iter_mut().enumerate() {
        let v = match sc {
            Some((s, sq)) => {
                let s = if parity == 0 { s } else { _mm256_srli_epi64::<32>(s) };
                let add = clamp(rescale(s, sq, parity), i32_lo, i32_hi);
                clamp(_mm256_add_epi64(lanes64(acc, parity), add), i32_lo, i32_hi)
            }
            // `rescale` reads only the low halves: no need to widen.
            None if parity == 0 => acc,
            None => _mm256_srli_epi64::<32>(acc),
        };
        // rescale saturates to i32 and then adds zp_out saturating; clamping
        // the i64 result to [lo, 127] - zp_out first is the same.
        let v = clamp(rescale(v, q, parity), (lo - zp_out) as i64, (127 - zp_out) as i64);
        *h = _mm256_add_epi64(v, _mm256_set1_epi64x(zp_out as i64 + 128));
    }
    _mm256_blend_epi32::<0b1010_1010>(half[0], _mm256_slli_epi64::<32>(half[1]))
}

/// Sixteen channels' i32 sums in order (two registers) from a pixel's pair
/// sums, plus the starting accumulators `init`.
#[target_feature(enable = "avx2")]
fn reduce(acc: &Acc, init: &[__m256i; 2]) -> [__m256i; 2] {
    // hadd gives [c0 c1 c4 c5 | c2 c3 c6 c7]; the 64-bit permute restores the order.
    let lo = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_hadd_epi32(acc[0], acc[1]));
    let hi = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_hadd_epi32(acc[2], acc[3]));
    [_mm256_add_epi32(lo, init[0]), _mm256_add_epi32(hi, init[1])]
}

/// The pair sums of up to [`PIXELS`] pixels of one channel block whose
/// first `lanes` channels are real (a block of at most 8, the tail of a
/// 24-channel layer, skips the four registers of zero weights: exact, they
/// would add nothing).
#[target_feature(enable = "avx2")]
fn accumulate(src: &Source, packed: &[u8], lanes: usize) -> [Acc; PIXELS] {
    let zero = [_mm256_setzero_si256(); 4];
    match (src.bases.len(), lanes <= 8) {
        (1, false) => [accumulate_n::<1, 4>(src, packed)[0], zero],
        (1, true) => [accumulate_n::<1, 2>(src, packed)[0], zero],
        (2, false) => accumulate_n::<2, 4>(src, packed),
        (2, true) => accumulate_n::<2, 2>(src, packed),
        _ => [zero; PIXELS],
    }
}

/// The first `Q` 4-channel quarters of the 64-byte weight group at `wp`
/// (quarter q is its bytes 16q..16q + 16), widened to i16.
///
/// # Safety
/// `wp..wp + 16 * Q` must be readable.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn widen_group<const Q: usize>(wp: *const u8) -> [__m256i; 4] {
    let mut w = [_mm256_setzero_si256(); 4];
    for (q, w) in w.iter_mut().enumerate().take(Q) {
        // SAFETY: inside what the caller vouches for.
        *w = unsafe { _mm256_cvtepi8_epi16(_mm_loadu_si128(wp.add(16 * q).cast())) };
    }
    w
}

/// One pixel's 4 taps `a` (i16, repeated in every 64-bit lane) times the
/// group's widened weights, added to its pair sums, quarters `0..Q`.
#[inline]
#[target_feature(enable = "avx2")]
fn multiply_add<const Q: usize>(acc: &mut Acc, a: __m256i, w: &[__m256i; 4]) {
    for q in 0..Q {
        acc[q] = _mm256_add_epi32(acc[q], _mm256_madd_epi16(a, w[q]));
    }
}

/// `P` pixels, the first `Q` of the four 4-channel quarters.
#[target_feature(enable = "avx2")]
fn accumulate_n<const P: usize, const Q: usize>(src: &Source, packed: &[u8]) -> [Acc; P] {
    let mut acc = [[_mm256_setzero_si256(); 4]; P];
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
            // SAFETY: `wp` advances one 64-byte group per step,
            // offsets.len() * g steps in all, within `packed` (checked above).
            let w = unsafe { widen_group::<Q>(wp) };
            wp = wp.wrapping_add(GROUP);
            for (j, acc) in acc.iter_mut().enumerate() {
                // SAFETY: bases[j] + off + 4 * gi + 4 <= bases[j] + last <=
                // bytes.len() (offsets ascend; checked above).
                let a = unsafe { x.add(bases[j] + off + 4 * gi).cast::<i32>().read_unaligned() };
                multiply_add::<Q>(acc, _mm256_broadcastq_epi64(_mm_cvtepu8_epi16(_mm_cvtsi32_si128(a))), &w);
            }
        }
    }
    acc
}

/// Pair sums of the pixels `xs` of row `oy` for one convolution.
#[target_feature(enable = "avx2")]
fn accumulate_pixels(
    input: (&[u8], i32),
    g: &Geometry,
    row: (usize, &[usize]),
    (packed, lanes): (&[u8], usize),
    patches: &mut [u8],
) -> [Acc; PIXELS] {
    let (mut bases, mut offsets) = ([0usize; PIXELS], [0usize; 9]);
    accumulate(&g.source(input, row, patches, &mut bases, &mut offsets), packed, lanes)
}

#[target_feature(enable = "avx2")]
fn load_init(v: &[i32]) -> [__m256i; 2] {
    let mut a = [0i32; LANES];
    let n = v.len().min(LANES);
    a[..n].copy_from_slice(&v[..n]);
    // SAFETY: each load reads 32 bytes from the 64-byte array.
    unsafe { [_mm256_loadu_si256(a.as_ptr().cast()), _mm256_loadu_si256(a.as_ptr().add(8).cast())] }
}

/// The 16 output bytes of one pixel's channel block, in order.
#[target_feature(enable = "avx2")]
fn pack_bytes(lo: __m256i, hi: __m256i) -> __m128i {
    // i32 -> i16: [lo0-3 hi0-3 | lo4-7 hi4-7], reordered to [lo | hi].
    let w = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(lo, hi));
    // i16 -> u8 (all in 0..=255): both 128-bit halves' 8 bytes, side by side.
    _mm256_castsi256_si128(_mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi16(w, w)))
}

/// The output bytes of one pixel's channel block from its pair sums (and
/// its shortcut's), written at `dst` (its `lanes` bytes: a whole block is
/// one store; a block of at most 8 skips the second half).
#[target_feature(enable = "avx2")]
fn store_pixel(
    acc: &Acc,
    init: &[__m256i; 2],
    q: &[Quant8; 2],
    sc: Option<(&Acc, &[__m256i; 2], &[Quant8; 2])>,
    (zp_out, lo): (i32, i32),
    dst: &mut [i8],
) {
    let sums = reduce(acc, init);
    let sc_sums = sc.map(|(a, init, sq)| (reduce(a, init), sq));
    let mut halves = [_mm256_setzero_si256(); 2];
    let used = if dst.len() <= 8 { 1 } else { 2 };
    for (h, v) in halves.iter_mut().enumerate().take(used) {
        let sc_h = sc_sums.as_ref().map(|(s, sq)| (s[h], &sq[h]));
        *v = output8(sums[h], sc_h, &q[h], zp_out, lo);
    }
    let b = pack_bytes(halves[0], halves[1]);
    if dst.len() == LANES {
        // SAFETY: writes the 16 bytes of `dst`.
        unsafe { _mm_storeu_si128(dst.as_mut_ptr().cast(), b) };
        return;
    }
    let mut bytes = [0u8; LANES];
    // SAFETY: writes 16 bytes into a 16-byte array.
    unsafe { _mm_storeu_si128(bytes.as_mut_ptr().cast(), b) };
    for (d, &v) in dst.iter_mut().zip(&bytes) {
        *d = v as i8;
    }
}

/// Taps of a convolution small enough for [`conv_stem`] (the stem's 27,
/// in whole groups: 28).
const STEM_TAPS: usize = 32;
/// Pixels [`conv_stem`] widens at once.
const STEM_PIXELS: usize = 64;
/// i16 slots of one widened patch: [`STEM_TAPS`] and room for the last
/// kernel row's 16-value store (the stem's third row starts at tap 18).
const STEM_STRIDE: usize = 40;

/// The patch of output pixel (`oy`, `ox`) as i16 (u8 form widened) in
/// `dst` ([`STEM_STRIDE`] values), padding taps holding `zp + 128`; taps
/// past the patch hold whatever is there (they meet zero weights).
#[target_feature(enable = "avx2")]
fn gather16(bytes: &[u8], g: &Geometry, zp: i32, (oy, ox): (usize, usize), dst: &mut [i16; STEM_STRIDE]) {
    let pad = (zp + 128) as i16;
    let (k, c) = (g.k, g.c_in);
    let ix0 = (ox * g.stride) as isize - g.pad as isize;
    for ky in 0..k {
        let iy = (oy * g.stride + ky) as isize - g.pad as isize;
        let at = ky * k * c;
        if iy >= 0 && (iy as usize) < g.h && ix0 >= 0 && ix0 as usize + k <= g.w {
            let from = (iy as usize * g.w + ix0 as usize) * c;
            if k * c <= 16 && from + 16 <= bytes.len() && at + 16 <= STEM_STRIDE {
                // The row's k * c bytes and the next few, widened in one go;
                // the next row's store overwrites the extra values (rows go
                // in order) and past the last row they meet zero weights.
                // SAFETY: reads bytes[from..from + 16] and writes
                // dst[at..at + 16], both in bounds (checked just above).
                unsafe {
                    let v = _mm256_cvtepu8_epi16(_mm_loadu_si128(bytes.as_ptr().add(from).cast()));
                    _mm256_storeu_si256(dst.as_mut_ptr().add(at).cast(), v);
                }
            } else {
                for (d, &b) in dst[at..][..k * c].iter_mut().zip(&bytes[from..][..k * c]) {
                    *d = b as i16;
                }
            }
            continue;
        }
        let row = &mut dst[at..][..k * c];
        for kx in 0..k {
            let ix = ix0 + kx as isize;
            let d = &mut row[kx * c..][..c];
            if iy < 0 || ix < 0 || iy as usize >= g.h || ix as usize >= g.w {
                d.fill(pad);
            } else {
                for (d, &b) in d.iter_mut().zip(&bytes[(iy as usize * g.w + ix as usize) * c..][..c]) {
                    *d = b as i16;
                }
            }
        }
    }
}

/// A convolution of a few input channels (not a multiple of 4) and at
/// most [`STEM_TAPS`] taps, without a shortcut: the stem. Every pixel's
/// patch is gathered, so [`STEM_PIXELS`] of them are gathered ahead and
/// widened to i16 once, and each block's weights widened once: the inner
/// loop is then one broadcast from memory and the multiply-adds.
#[target_feature(enable = "avx2")]
fn conv_stem(x: &Tensor, conv: &PackedConv, zp_out: i32, relu: bool, out: &mut [i8], (oh, ow): (usize, usize)) {
    let lo = if relu { zp_out } else { -128 };
    let g = Geometry::of(x, conv);
    let groups = g.taps / 4;
    let bytes = as_u8(x.data);
    let mut patches = [[0i16; STEM_STRIDE]; STEM_PIXELS];
    let c_out = conv.c_out;
    for co0 in (0..c_out).step_by(LANES) {
        let lanes = LANES.min(c_out - co0);
        let block = &conv.weights[(co0 / LANES) * g.block_len()..][..g.block_len()];
        let mut w16 = [[_mm256_setzero_si256(); 4]; STEM_TAPS / 4];
        for (w, group) in w16.iter_mut().zip(block.chunks_exact(GROUP)) {
            // SAFETY: reads the 64 bytes of `group`.
            *w = unsafe { widen_group::<4>(group.as_ptr()) };
        }
        let init = load_init(&conv.init[co0..c_out]);
        let q = [quant8(conv.requant, co0, c_out), quant8(conv.requant, co0 + 8, c_out)];
        for oy in 0..oh {
            for x0 in (0..ow).step_by(STEM_PIXELS) {
                let n = STEM_PIXELS.min(ow - x0);
                for (j, patch) in patches.iter_mut().take(n).enumerate() {
                    gather16(bytes, &g, x.zero_point, (oy, x0 + j), patch);
                }
                for (j, patch) in patches.iter().take(n).enumerate() {
                    let mut acc: Acc = [_mm256_setzero_si256(); 4];
                    for (gi, w) in w16.iter().enumerate().take(groups) {
                        // SAFETY: gi < groups <= STEM_TAPS / 4: the 8 bytes of
                        // taps 4gi..4gi + 4 of the patch.
                        let a =
                            unsafe { _mm256_set1_epi64x(patch.as_ptr().add(4 * gi).cast::<i64>().read_unaligned()) };
                        if lanes <= 8 {
                            multiply_add::<2>(&mut acc, a, w);
                        } else {
                            multiply_add::<4>(&mut acc, a, w);
                        }
                    }
                    let dst = (oy * ow + x0 + j) * c_out + co0;
                    store_pixel(&acc, &init, &q, None, (zp_out, lo), &mut out[dst..][..lanes]);
                }
            }
        }
    }
}

/// i16 values of the input rows one output row of [`conv_u8`] reads,
/// widened once: `k` rows of `w + 2 * pad` pixels (padding columns
/// included) of `c_in` values. 6.25 KiB, sized to the inference's stack
/// budget (16 KiB): every layer of the shipped network at 64-pixel views
/// (the widest, the first block's 3 x 66 x 16 = 3,168); a wider layer
/// takes the per-pixel path.
const ROWS16: usize = 3200;

/// The `k` input rows of output row `oy`, widened to i16 (u8 form) with
/// their padding columns, into `rows` (`[ky][w + 2 pad][c_in]`); rows and
/// columns outside the input hold `zp + 128`, the real value 0.
#[target_feature(enable = "avx2")]
fn widen_rows(bytes: &[u8], g: &Geometry, zp: i32, oy: usize, rows: &mut [i16; ROWS16]) {
    let pad = (zp + 128) as i16;
    let (c, width) = (g.c_in, g.w + 2 * g.pad);
    for ky in 0..g.k {
        let row = &mut rows[ky * width * c..][..width * c];
        let iy = (oy * g.stride + ky) as isize - g.pad as isize;
        if iy < 0 || iy as usize >= g.h {
            row.fill(pad);
            continue;
        }
        let (left, rest) = row.split_at_mut(g.pad * c);
        let (inside, right) = rest.split_at_mut(g.w * c);
        left.fill(pad);
        right.fill(pad);
        let src = &bytes[iy as usize * g.w * c..][..g.w * c];
        let mut chunks = inside.chunks_exact_mut(16);
        let mut from = src.chunks_exact(16);
        for (d, s) in (&mut chunks).zip(&mut from) {
            // SAFETY: 16 bytes read from `s`, 16 i16 written to `d`.
            unsafe {
                let v = _mm256_cvtepu8_epi16(_mm_loadu_si128(s.as_ptr().cast()));
                _mm256_storeu_si256(d.as_mut_ptr().cast(), v);
            }
        }
        for (d, &b) in chunks.into_remainder().iter_mut().zip(from.remainder()) {
            *d = b as i16;
        }
    }
}

/// The pair sums of the pixels `xs` (at most [`PIXELS`]) of the current
/// output row from the widened rows: each 4-tap group one broadcast of
/// 8 bytes from memory.
#[target_feature(enable = "avx2")]
fn accumulate_rows(rows: &[i16; ROWS16], g: &Geometry, xs: &[usize], (packed, lanes): (&[u8], usize)) -> [Acc; PIXELS] {
    let zero = [_mm256_setzero_si256(); 4];
    let bases: [usize; PIXELS] = core::array::from_fn(|j| xs.get(j).map_or(0, |&ox| ox * g.stride * g.c_in));
    match (xs.len(), lanes <= 8) {
        (1, false) => [accumulate_rows_n::<1, 4>(rows, g, [bases[0]], packed)[0], zero],
        (1, true) => [accumulate_rows_n::<1, 2>(rows, g, [bases[0]], packed)[0], zero],
        (2, false) => accumulate_rows_n::<2, 4>(rows, g, bases, packed),
        (2, true) => accumulate_rows_n::<2, 2>(rows, g, bases, packed),
        _ => [zero; PIXELS],
    }
}

/// `P` pixels, the first `Q` of the four 4-channel quarters.
#[target_feature(enable = "avx2")]
fn accumulate_rows_n<const P: usize, const Q: usize>(
    rows: &[i16; ROWS16],
    g: &Geometry,
    bases: [usize; P],
    packed: &[u8],
) -> [Acc; P] {
    let mut acc = [[_mm256_setzero_si256(); 4]; P];
    let (k, c, width) = (g.k, g.c_in, g.w + 2 * g.pad);
    let groups = c / 4;
    // Every read below is inside `rows` and `packed`: checked here once.
    let last = ((k - 1) * width + k - 1) * c + c; // one past the last tap's values
    if bases.iter().any(|&b| b + last > ROWS16) || k * k * groups * GROUP > packed.len() {
        return acc;
    }
    let x = rows.as_ptr();
    let mut wp = packed.as_ptr();
    for ky in 0..k {
        for kx in 0..k {
            let off = (ky * width + kx) * c;
            for gi in 0..groups {
                // SAFETY: `wp` advances one 64-byte group per step, k * k *
                // groups steps in all, within `packed` (checked above).
                let w = unsafe { widen_group::<Q>(wp) };
                wp = wp.wrapping_add(GROUP);
                for (j, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: bases[j] + off + 4 gi + 4 <= bases[j] + last <=
                    // ROWS16 (checked above).
                    let a = unsafe { x.add(bases[j] + off + 4 * gi).cast::<i64>().read_unaligned() };
                    multiply_add::<Q>(acc, _mm256_set1_epi64x(a), &w);
                }
            }
        }
    }
    acc
}

#[target_feature(enable = "avx2")]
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
    let width = g.w + 2 * g.pad; // a widened row, padding columns included
    let widened = g.c_in.is_multiple_of(4) && g.k * width * g.c_in <= ROWS16;
    let mut rows = [0i16; ROWS16];
    let c_out = conv.c_out;
    for co0 in (0..c_out).step_by(LANES) {
        let lanes = LANES.min(c_out - co0);
        let block = co0 / LANES;
        let weights = &conv.weights[block * g.block_len()..][..g.block_len()];
        let init = load_init(&conv.init[co0..c_out]);
        let q = [quant8(conv.requant, co0, c_out), quant8(conv.requant, co0 + 8, c_out)];
        let sc_block = sc.map(|(s, sg, sb)| {
            let w = &s.conv.weights[block * sg.block_len()..][..sg.block_len()];
            let sq = [quant8(s.to_main, co0, c_out), quant8(s.to_main, co0 + 8, c_out)];
            (s, sg, sb, w, load_init(&s.conv.init[co0..c_out]), sq)
        });
        let dst = |oy: usize, px: usize| (oy * ow + px) * c_out + co0;
        for oy in 0..oh {
            if widened {
                widen_rows(bytes, &g, x.zero_point, oy, &mut rows);
            }
            // Widened rows hold the padding too: the border pixels need no
            // runs of their own.
            let mut runs = g.runs::<PIXELS>(oy, ow);
            let mut x0 = 0;
            let mut next_run = || {
                if !widened {
                    return runs.next();
                }
                let n = PIXELS.min(ow.saturating_sub(x0));
                let xs: [usize; PIXELS] = core::array::from_fn(|j| x0 + j);
                x0 += n;
                (n > 0).then_some((xs, n))
            };
            while let Some((xs, n)) = next_run() {
                let xs = &xs[..n];
                let acc = if widened {
                    accumulate_rows(&rows, &g, xs, (weights, lanes))
                } else {
                    accumulate_pixels((bytes, x.zero_point), &g, (oy, xs), (weights, lanes), &mut patches)
                };
                let mut acc_sc = None;
                if let Some((s, sg, sb, w, init, sq)) = &sc_block {
                    let a = accumulate_pixels((sb, s.input.zero_point), sg, (oy, xs), (w, lanes), &mut patches);
                    acc_sc = Some((a, init, sq));
                }
                for (j, &px) in xs.iter().enumerate() {
                    let sc_j = acc_sc.as_ref().map(|(a, init, sq)| (&a[j], *init, *sq));
                    store_pixel(&acc[j], &init, &q, sc_j, (zp_out, lo), &mut out[dst(oy, px)..][..lanes]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_avx2_kernel_matches_the_portable_one_bit_for_bit() {
        if !available() {
            // Nothing to compare on this CPU: said, not passed silently.
            extern crate std;
            std::eprintln!("skipped: this CPU has no AVX2 (the kernel is compared wherever it has)");
            return;
        }
        assert_eq!(super::super::testing::random_convolutions_agree(conv2d), 445);
    }

    #[test]
    fn bad_arguments_are_the_portable_kernels_errors() {
        super::super::testing::bad_arguments_are_refused(conv2d);
    }
}
