//! The convolution on x86_64 CPUs with AVX-512 VNNI (`vpdpbusd`: 64 u8 x i8
//! products summed into 16 i32 lanes per instruction), bit-exact with the
//! portable [`super::conv2d`]: integer sums are exact in both, and the
//! requantization here is the contract's, lane by lane in i64.
//!
//! `vpdpbusd` multiplies *unsigned* by signed bytes, so this kernel keeps its
//! tensors in "u8 form": each byte is `q + 128` (the i8 value with its top bit
//! flipped, [`to_u8_form`]). With `u = q + 128` and the tensor's zero point
//! `zp`, `sum (q - zp) * w = sum u * w - (zp + 128) * sum w`; the second term
//! is folded into the accumulators' starting value once per channel, and
//! padding taps hold `u = zp + 128`, which then contributes nothing, as the
//! contract's padding (the real value 0) must.
//!
//! Layout: the accumulators of one pixel are one register of 16 output
//! channels (a channel block). Each 4-byte group of the pixel's patch is
//! broadcast to all lanes and multiplied with the weights of 16 channels for
//! those 4 taps, which are repacked per block into `[group][channel][4]`
//! (the blob keeps `[c_out][k][k][c_in]`). When `c_in` is a multiple of 4 the
//! groups are read straight from the input tensor for pixels whose kernel
//! window lies inside it; border pixels (and the stem, `c_in = 3`) have their
//! patch gathered first, padding included. Up to [`PIXELS`] pixels share each
//! weight load.
//!
//! Used only when [`available`] says the CPU and OS support it: compiled in on
//! every x86_64 target, chosen at run time by `cpuid` (or statically when the
//! build enables `avx512vnni`). The same tests run against both kernels.
#![allow(unsafe_code)]

use super::{Conv, KernelError, MAX_CHANNELS, Shortcut, Tensor, check_conv};
use crate::quant::Requant;
use core::arch::x86_64::*;
use core::sync::atomic::{AtomicU8, Ordering};

/// Pixels whose accumulators are computed together (one register each).
pub const PIXELS: usize = 8;
/// Lanes (output channels) per block.
const LANES: usize = 16;
/// Longest patch: a 3x3 kernel over [`MAX_CHANNELS`] channels (a multiple of 4).
const MAX_TAPS: usize = 9 * MAX_CHANNELS;

/// Flip every byte between i8 form (`q`) and u8 form (`q + 128`); its own
/// inverse.
pub fn to_u8_form(bytes: &mut [i8]) {
    for b in bytes {
        *b ^= i8::MIN;
    }
}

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
    let xcr0 = unsafe { xcr0() };
    // SSE, AVX, opmask, ZMM0-15 upper halves, ZMM16-31.
    xcr0 & 0b1110_0110 == 0b1110_0110
}

#[target_feature(enable = "xsave")]
unsafe fn xcr0() -> u64 {
    // SAFETY: the caller checked XSAVE support.
    unsafe { _xgetbv(0) }
}

/// [`super::conv2d`] over tensors in u8 form (`x`, the shortcut's input and
/// `out`; zero points stay those of the i8 values). Returns
/// [`KernelError::Unsupported`] when [`available`] is false.
pub fn conv2d(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let (oh, ow) = check_conv(x, conv, shortcut, zp_out, out)?;
    if !available() {
        return Err(KernelError::Unsupported);
    }
    // SAFETY: the CPU has the features (just checked) and `check_conv`
    // validated every shape, length and zero point the kernel relies on.
    unsafe { conv_u8(x, conv, shortcut, zp_out, relu, out, (oh, ow)) };
    Ok(())
}

/// One convolution's geometry as the accumulation loop sees it.
#[derive(Clone, Copy)]
struct Geometry {
    k: usize,
    stride: usize,
    pad: usize,
    h: usize,
    w: usize,
    c_in: usize,
    /// Patch length rounded up to whole 4-byte groups.
    taps: usize,
}

impl Geometry {
    fn of(x: &Tensor, conv: &Conv) -> Geometry {
        let taps = conv.k * conv.k * x.c;
        Geometry {
            k: conv.k,
            stride: conv.stride,
            pad: conv.k / 2,
            h: x.h,
            w: x.w,
            c_in: x.c,
            taps: taps.div_ceil(4) * 4,
        }
    }

    /// Whether the kernel window of output pixel (`oy`, `ox`) lies inside
    /// the input and its groups can be read from the tensor directly.
    fn direct(&self, oy: usize, ox: usize) -> bool {
        let inside = |o: usize, n: usize| o * self.stride >= self.pad && o * self.stride - self.pad + self.k <= n;
        self.c_in.is_multiple_of(4) && inside(oy, self.h) && inside(ox, self.w)
    }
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

/// The weights of channels `co0..co0 + 16` repacked to `[group][lane][4]`
/// (zero past the patch and past `c_out`), and each lane's starting
/// accumulator `bias - (zp + 128) * sum w`.
fn pack(conv: &Conv, g: &Geometry, co0: usize, zp: i32, packed: &mut [u8], init: &mut [i32; LANES]) {
    let real_taps = g.k * g.k * g.c_in;
    let groups = g.taps / 4;
    packed[..groups * LANES * 4].fill(0);
    *init = [0; LANES];
    for lane in 0..LANES.min(conv.c_out - co0) {
        let co = co0 + lane;
        let row = &conv.weights[co * real_taps..][..real_taps];
        let sum: i32 = row.iter().map(|&w| w as i8 as i32).sum();
        // Whole 4-byte groups as words, then the last partial group.
        let whole = real_taps / 4;
        for (gi, word) in row.chunks_exact(4).enumerate() {
            packed[(gi * LANES + lane) * 4..][..4].copy_from_slice(word);
        }
        for t in whole * 4..real_taps {
            packed[((t / 4) * LANES + lane) * 4 + t % 4] = row[t];
        }
        // Wrapping, like the accumulators: exact whenever the true sum fits.
        init[lane] = conv.bias[co].wrapping_sub((zp + 128).wrapping_mul(sum));
    }
}

/// Where the accumulation reads a group of pixels: the bytes, each pixel's
/// first byte, each tap's offset from it, and 4-byte groups per tap.
struct Source<'a, 'b> {
    bytes: &'a [u8],
    bases: &'b [usize],
    offsets: &'b [usize],
    groups_per_tap: usize,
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
    let g = src.groups_per_tap;
    // Every read below is inside `src.bytes` and `packed`: checked here once.
    let last = src.offsets.last().copied().unwrap_or(0) + 4 * g;
    let ok = src.bases.len() == P
        && src.bases.iter().all(|&b| b + last <= src.bytes.len())
        && src.offsets.windows(2).all(|o| o[0] <= o[1])
        && src.offsets.len() * g * LANES * 4 <= packed.len();
    if !ok {
        return acc;
    }
    let bases: [usize; P] = core::array::from_fn(|j| src.bases[j]);
    let x = src.bytes.as_ptr();
    let mut wp = packed.as_ptr();
    for &off in src.offsets {
        for gi in 0..g {
            // SAFETY: `wp` advances one 64-byte group per step, offsets.len()
            // * g steps in all, within `packed` (checked above).
            let w = unsafe { _mm512_loadu_si512(wp.cast()) };
            wp = wp.wrapping_add(LANES * 4);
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

/// Copy the patch of output pixel (`oy`, `ox`) into `dst` as `[tap][c_in]`,
/// padding taps holding `zp + 128`.
fn gather(bytes: &[u8], g: &Geometry, zp: i32, oy: usize, ox: usize, dst: &mut [u8]) {
    let pad_byte = (zp + 128) as u8;
    let c = g.c_in;
    let ix0 = (ox * g.stride) as isize - g.pad as isize;
    for ky in 0..g.k {
        let iy = (oy * g.stride + ky) as isize - g.pad as isize;
        let row = &mut dst[ky * g.k * c..][..g.k * c];
        if iy >= 0 && (iy as usize) < g.h && ix0 >= 0 && ix0 as usize + g.k <= g.w {
            // The kernel row lies inside the input: one contiguous run (the
            // stem's 3 x 3 RGB row is 9 bytes: a fixed-size copy, not a call).
            let src = &bytes[(iy as usize * g.w + ix0 as usize) * c..][..g.k * c];
            if row.len() == 9 {
                row[..9].copy_from_slice(&src[..9]);
            } else {
                row.copy_from_slice(src);
            }
            continue;
        }
        for kx in 0..g.k {
            let ix = ix0 + kx as isize;
            let d = &mut row[kx * c..][..c];
            if iy < 0 || ix < 0 || iy as usize >= g.h || ix as usize >= g.w {
                d.fill(pad_byte);
            } else {
                d.copy_from_slice(&bytes[(iy as usize * g.w + ix as usize) * c..][..c]);
            }
        }
    }
    // The bytes past the patch (up to a whole group) meet zero weights: no
    // need to clear them.
}

/// Accumulators of the pixels `xs` of row `oy` for one convolution: read
/// directly when every window is inside the input, else gathered.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn accumulate_pixels(
    bytes: &[u8],
    g: &Geometry,
    zp: i32,
    oy: usize,
    xs: &[usize],
    packed: &[u8],
    init: __m512i,
    patches: &mut [u8; PIXELS * MAX_TAPS],
) -> [__m512i; PIXELS] {
    let mut bases = [0usize; PIXELS];
    let mut offsets = [0usize; 9];
    let n = xs.len().min(PIXELS);
    if xs.iter().all(|&ox| g.direct(oy, ox)) {
        for (b, &ox) in bases.iter_mut().zip(xs) {
            *b = ((oy * g.stride - g.pad) * g.w + ox * g.stride - g.pad) * g.c_in;
        }
        for ky in 0..g.k {
            for kx in 0..g.k {
                offsets[ky * g.k + kx] = (ky * g.w + kx) * g.c_in;
            }
        }
        let src = Source { bytes, bases: &bases[..n], offsets: &offsets[..g.k * g.k], groups_per_tap: g.c_in / 4 };
        return accumulate(&src, packed, init);
    }
    for (j, &ox) in xs.iter().take(n).enumerate() {
        gather(bytes, g, zp, oy, ox, &mut patches[j * g.taps..(j + 1) * g.taps]);
        bases[j] = j * g.taps;
    }
    // A gathered patch is one contiguous run of groups.
    let src = Source { bytes: &patches[..], bases: &bases[..n], offsets: &[0], groups_per_tap: g.taps / 4 };
    accumulate(&src, packed, init)
}

#[target_feature(enable = "avx512f")]
fn load_i32x16(v: &[i32; LANES]) -> __m512i {
    // SAFETY: reads 64 bytes from a 64-byte array.
    unsafe { _mm512_loadu_si512(v.as_ptr().cast()) }
}

fn as_u8(x: &[i8]) -> &[u8] {
    // SAFETY: i8 and u8 have the same size, alignment and validity.
    unsafe { core::slice::from_raw_parts(x.as_ptr().cast(), x.len()) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn conv_u8(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
    (oh, ow): (usize, usize),
) {
    let lo = if relu { zp_out } else { -128 };
    let g = Geometry::of(x, conv);
    let bytes = as_u8(x.data);
    let sc = shortcut.map(|s| (s, Geometry::of(&s.input, &s.conv), as_u8(s.input.data)));
    let mut packed = [0u8; MAX_TAPS * LANES];
    let mut packed_sc = [0u8; MAX_TAPS * LANES];
    let mut patches = [0u8; PIXELS * MAX_TAPS];
    let mut init = [0i32; LANES];
    let mut init_sc = [0i32; LANES];
    let c_out = conv.c_out;
    for co0 in (0..c_out).step_by(LANES) {
        let lanes = LANES.min(c_out - co0);
        pack(conv, &g, co0, x.zero_point, &mut packed, &mut init);
        let init_v = load_i32x16(&init);
        let rq = lanes64(conv.requant, co0, c_out);
        let mut sc_block = None;
        if let Some((s, sg, sb)) = sc {
            pack(&s.conv, &sg, co0, s.input.zero_point, &mut packed_sc, &mut init_sc);
            sc_block = Some((s, sg, sb, load_i32x16(&init_sc), lanes64(s.to_main, co0, c_out)));
        }
        for oy in 0..oh {
            // Runs of pixels with the same way of reading: border, inside, border.
            let mut ox = 0;
            while ox < ow {
                let direct = g.direct(oy, ox);
                let mut xs = [0usize; PIXELS];
                let mut n = 0;
                while n < PIXELS && ox < ow && g.direct(oy, ox) == direct {
                    xs[n] = ox;
                    n += 1;
                    ox += 1;
                }
                let xs = &xs[..n];
                let acc = accumulate_pixels(bytes, &g, x.zero_point, oy, xs, &packed, init_v, &mut patches);
                let mut acc_sc = None;
                if let Some((s, sg, sb, init, q)) = &sc_block {
                    let a = accumulate_pixels(sb, sg, s.input.zero_point, oy, xs, &packed_sc, *init, &mut patches);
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

    /// xorshift: the same pseudo-random bytes on every run.
    struct Rand(u32);
    impl Rand {
        fn next(&mut self) -> u32 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 17;
            self.0 ^= self.0 << 5;
            self.0
        }
        fn i8s<const N: usize>(&mut self) -> [i8; N] {
            core::array::from_fn(|_| self.next() as i8)
        }
        fn requant(&mut self) -> Requant {
            match self.next() % 8 {
                0 => Requant::ZERO,
                1 => Requant { m: i32::MAX, n: 1 + (self.next() % 8) as u8 }, // saturates
                _ => Requant { m: (1 << 30) + (self.next() >> 2) as i32, n: 8 + (self.next() % 16) as u8 },
            }
        }
    }

    /// One random convolution (with or without a shortcut) through both
    /// kernels; returns whether they agree.
    fn both_agree(r: &mut Rand, side: usize, c_in: usize, c_out: usize, k: usize, stride: usize, fused: bool) -> bool {
        let x_data: [i8; 16 * 16 * 24] = r.i8s();
        let sc_data: [i8; 16 * 16 * 24] = r.i8s();
        let mut w: [u8; 9 * 24 * 40] = core::array::from_fn(|_| r.next() as u8);
        for b in &mut w {
            if *b == 0x80 {
                *b = 0; // the blob never holds -128
            }
        }
        let bias: [i32; 40] = core::array::from_fn(|_| (r.next() as i32) >> 12);
        let bias_sc: [i32; 40] = core::array::from_fn(|_| (r.next() as i32) >> 12);
        let rq: [Requant; 40] = core::array::from_fn(|_| r.requant());
        let to_main: [Requant; 40] = core::array::from_fn(|_| r.requant());
        let zp = |r: &mut Rand| (r.next() % 256) as i32 - 128;
        let x = Tensor { data: &x_data[..side * side * c_in], h: side, w: side, c: c_in, zero_point: zp(r) };
        let conv = Conv { k, stride, c_out, weights: &w, bias: &bias, requant: &rq };
        let (sc_side, sc_c) = (side, 16);
        let sc_input =
            Tensor { data: &sc_data[..sc_side * sc_side * sc_c], h: sc_side, w: sc_side, c: sc_c, zero_point: zp(r) };
        let sc_conv = Conv { k: 1, stride, c_out, weights: &w, bias: &bias_sc, requant: &rq };
        let shortcut = Shortcut { input: sc_input, conv: sc_conv, to_main: &to_main };
        let shortcut = fused.then_some(&shortcut);
        let (zp_out, relu) = (zp(r), r.next().is_multiple_of(2));
        let n = conv.out_side(side) * conv.out_side(side) * c_out;
        let mut want = [0i8; 16 * 16 * 40];
        super::super::conv2d(&x, &conv, shortcut, zp_out, relu, &mut want[..n]).unwrap();

        let mut xu = x_data;
        to_u8_form(&mut xu);
        let mut su = sc_data;
        to_u8_form(&mut su);
        let xu_t = Tensor { data: &xu[..side * side * c_in], ..x };
        let su_t = Shortcut {
            input: Tensor { data: &su[..sc_side * sc_side * sc_c], ..sc_input },
            ..Shortcut { input: sc_input, conv: sc_conv, to_main: &to_main }
        };
        let mut got = [0i8; 16 * 16 * 40];
        conv2d(&xu_t, &conv, fused.then_some(&su_t), zp_out, relu, &mut got[..n]).unwrap();
        to_u8_form(&mut got[..n]);
        got[..n] == want[..n]
    }

    #[test]
    fn the_vnni_kernel_matches_the_portable_one_bit_for_bit() {
        if !available() {
            // Nothing to compare on this CPU; the portable kernel is tested elsewhere.
            return;
        }
        let mut r = Rand(0x9e37_79b9);
        let mut cases = 0;
        for &(c_in, c_out) in &[(3, 16), (16, 24), (24, 24), (24, 40), (8, 3), (1, 17)] {
            for &(k, stride) in &[(3, 1), (3, 2), (1, 2), (1, 1)] {
                for &side in &[1, 2, 5, 8, 16] {
                    for fused in [false, true] {
                        assert!(
                            both_agree(&mut r, side, c_in, c_out, k, stride, fused),
                            "c_in {c_in} c_out {c_out} k {k} stride {stride} side {side} shortcut {fused}"
                        );
                        cases += 1;
                    }
                }
            }
        }
        assert_eq!(cases, 240);
    }

    #[test]
    fn bad_arguments_are_the_portable_kernels_errors() {
        let x = Tensor { data: &[0; 8], h: 3, w: 3, c: 1, zero_point: 0 };
        let conv = Conv { k: 3, stride: 1, c_out: 1, weights: &[1; 9], bias: &[0], requant: &[Requant::ZERO] };
        assert_eq!(conv2d(&x, &conv, None, 0, false, &mut [0; 9]), Err(KernelError::BufferTooSmall));
        let x = Tensor { data: &[0; 9], ..x };
        assert_eq!(conv2d(&x, &conv, None, 0, false, &mut [0; 8]), Err(KernelError::BufferTooSmall));
        assert_eq!(conv2d(&x, &conv, None, 300, false, &mut [0; 9]), Err(KernelError::BadZeroPoint));
    }
}
