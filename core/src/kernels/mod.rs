//! The int8 kernels, following the contract in [`crate::quant`]. Each takes
//! its tensors as slices with their shapes and returns [`KernelError`] instead
//! of indexing out of bounds, so a malformed model can never panic the core.

use crate::quant::{Requant, requantize, rescale_exact};
use wide::{i8x16, i16x8, i16x16, i32x4, i32x8};

pub mod packed;

#[cfg(handcount_dsp)]
pub mod dsp;

#[cfg(any(test, handcount_dsp))]
mod rand;

#[cfg(target_arch = "x86_64")]
pub mod avx2;
#[cfg(target_arch = "x86_64")]
pub mod avx512;

/// XCR0: which register states the OS saves (for the SIMD kernels' checks).
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[target_feature(enable = "xsave")]
unsafe fn xcr0() -> u64 {
    // SAFETY: the caller checked XSAVE support.
    unsafe { core::arch::x86_64::_xgetbv(0) }
}

/// Output side of a `k x k` convolution with "same" padding `k / 2` over an
/// input side `s` (stride at least 1): the one formula the parser, the plan
/// and the kernels use.
pub const fn out_side(s: usize, k: usize, stride: usize) -> usize {
    (s + 2 * (k / 2) - k) / if stride == 0 { 1 } else { stride } + 1
}

/// Widest layer the kernels hold accumulators for (channels).
pub const MAX_CHANNELS: usize = 128;

/// Longest vector a dense layer reads: a flattened last map (8 x 8 cells of
/// 8 channels for the spatial head at 64 px views).
pub const MAX_VECTOR: usize = 512;

/// What a kernel refuses to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum KernelError {
    /// A slice is shorter than its shape says.
    BufferTooSmall,
    /// More channels than [`MAX_CHANNELS`], a zero dimension, or a kernel
    /// larger than the input.
    BadShape,
    /// A zero point outside `-128..=127`.
    BadZeroPoint,
    /// A target-specific kernel asked for on a CPU without its instructions.
    Unsupported,
}

impl core::fmt::Display for KernelError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            KernelError::BufferTooSmall => "a buffer is shorter than its shape",
            KernelError::BadShape => "a shape the kernels do not run (channels, zero size or kernel)",
            KernelError::BadZeroPoint => "a zero point outside -128..=127",
            KernelError::Unsupported => "these kernels need instructions this CPU lacks",
        })
    }
}

impl core::error::Error for KernelError {}

/// One int8 tensor view: `h * w * c` values, channels innermost.
#[derive(Clone, Copy, Debug)]
pub struct Tensor<'a> {
    pub data: &'a [i8],
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub zero_point: i32,
}

impl Tensor<'_> {
    fn check(&self) -> Result<(), KernelError> {
        if !(-128..=127).contains(&self.zero_point) {
            return Err(KernelError::BadZeroPoint);
        }
        if self.h == 0 || self.w == 0 || self.c == 0 || self.c > MAX_CHANNELS {
            return Err(KernelError::BadShape);
        }
        let len = self.h.checked_mul(self.w).and_then(|n| n.checked_mul(self.c)).ok_or(KernelError::BadShape)?;
        if self.data.len() < len { Err(KernelError::BufferTooSmall) } else { Ok(()) }
    }
}

/// A convolution's parameters: square kernel `k` (odd), stride, "same"
/// padding `k / 2`; weights `[c_out][k][k][c_in]` as stored in the blob (each
/// byte an i8 in two's complement), or in the packed layout when `packed`
/// (a blob stored packed, [`packed`]), one bias and one multiplier per
/// output channel.
#[derive(Clone, Copy, Debug)]
pub struct Conv<'a> {
    pub k: usize,
    pub stride: usize,
    pub c_out: usize,
    pub weights: &'a [u8],
    pub packed: bool,
    pub bias: &'a [i32],
    pub requant: &'a [Requant],
}

impl Conv<'_> {
    /// Output side for an input side `s`.
    pub fn out_side(&self, s: usize) -> usize {
        out_side(s, self.k, self.stride)
    }

    fn check(&self, c_in: usize) -> Result<(), KernelError> {
        if self.k == 0 || self.k.is_multiple_of(2) || self.stride == 0 || self.c_out == 0 || self.c_out > MAX_CHANNELS {
            return Err(KernelError::BadShape);
        }
        let taps = self.k * self.k * c_in;
        let weights = if self.packed { packed::packed_len(self.k, c_in, self.c_out) } else { taps * self.c_out };
        if self.weights.len() < weights || self.bias.len() < self.c_out || self.requant.len() < self.c_out {
            return Err(KernelError::BufferTooSmall);
        }
        Ok(())
    }

    /// The input pixels under the kernel at output pixel (`oy`, `ox`), zero
    /// point removed, into `patch[..k * k * c_in]` (`[ky][kx][c_in]`, the
    /// weights' order).
    #[inline(always)]
    fn gather(&self, x: &Tensor, oy: usize, ox: usize, patch: &mut [i16]) {
        let (k, c_in, pad) = (self.k, x.c, self.k / 2);
        let ix0 = (ox * self.stride) as isize - pad as isize;
        for ky in 0..k {
            let iy = (oy * self.stride + ky) as isize - pad as isize;
            if iy >= 0 && (iy as usize) < x.h && ix0 >= 0 && ix0 as usize + k <= x.w {
                // The kernel row lies inside the input: one contiguous run
                // of k * c_in values (the stem's 9), one loop.
                let src = &x.data[(iy as usize * x.w + ix0 as usize) * c_in..][..k * c_in];
                for (d, &s) in patch[ky * k * c_in..][..k * c_in].iter_mut().zip(src) {
                    *d = s as i16 - x.zero_point as i16;
                }
                continue;
            }
            for kx in 0..k {
                let ix = ix0 + kx as isize;
                let dst = &mut patch[(ky * k + kx) * c_in..][..c_in];
                if iy < 0 || ix < 0 || iy as usize >= x.h || ix as usize >= x.w {
                    dst.fill(0); // padding holds the real value 0
                } else {
                    let src = &x.data[(iy as usize * x.w + ix as usize) * c_in..][..c_in];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d = s as i16 - x.zero_point as i16;
                    }
                }
            }
        }
    }

    /// Accumulators of the [`BLOCK`] output pixels `(oy, ox0 + p)`, added
    /// (saturating) to `acc[p][..c_out]`; pixels past the row's end
    /// (`ox0 + p >= ow`) repeat the last one. Each weight row is read once
    /// for the whole block.
    #[inline(always)]
    fn accumulate_block<D: Taps>(
        &self,
        x: &Tensor,
        oy: usize,
        (ox0, ow): (usize, usize),
        patches: &mut [[i16; MAX_TAPS]; BLOCK],
        acc: &mut [[i32; MAX_CHANNELS]; BLOCK],
        row: &mut [u8; ROW_CHUNK],
    ) {
        let taps = self.k * self.k * x.c;
        // Dot products over whole steps of DOT_STEP taps: the patch's tail
        // past `taps` is zero, so reading the next weight row there adds
        // nothing (the stem's 27 taps become 32, a 24-channel layer's 216
        // become 224), and the compiler's vector loop leaves no scalar
        // remainder to run. The last rows, whose padded span would leave the
        // weights, stay exact.
        let padded = taps.next_multiple_of(DOT_STEP).min(MAX_TAPS);
        D::gather_block(self, x, oy, (ox0, ow), (taps, padded), patches);
        let patches = &*patches;
        for (co, &bias) in self.bias[..self.c_out].iter().enumerate() {
            let s = if self.packed {
                // A packed row: copied out in the blob's order ROW_CHUNK taps
                // at a time (a small buffer on the stack), the dot products
                // summed over the pieces (wrapping, as exact as one).
                let mut s = [0i32; BLOCK];
                for from in (0..padded).step_by(ROW_CHUNK) {
                    let n = (padded - from).min(ROW_CHUNK);
                    packed::unpack_taps(self.weights, taps, co, from, &mut row[..n]);
                    let part = D::dot4(patches, from, &row[..n]);
                    for (s, p) in s.iter_mut().zip(part) {
                        *s = s.wrapping_add(p);
                    }
                }
                s
            } else {
                let start = co * taps;
                let w = match self.weights.get(start..start + padded) {
                    Some(w) => w,
                    None => &self.weights[start..start + taps],
                };
                D::dot4(patches, 0, w)
            };
            for (a, s) in acc.iter_mut().zip(s) {
                // Wrapping, as the SIMD kernels' lanes do: exact whenever the
                // true sum fits i32, which the blob's bias limit guarantees.
                a[co] = bias.wrapping_add(s).saturating_add(a[co]);
            }
        }
    }
}

/// One channel's [`Requant`] with its shift clamped once ([`Requant::shift`]). The portable convolution copies a layer's
/// into a local array before its loops: read through the `Conv` reference,
/// every output byte stored made the compiler reload the slice and check it
/// again (the store might have changed it, as far as it could tell), which
/// cost a fifth of the kernel's time.
#[derive(Clone, Copy, Debug)]
struct Scale {
    m: i32,
    n: u32,
}

impl Scale {
    const ZERO: Self = Self { m: 0, n: 1 };

    fn new(rq: Requant) -> Self {
        Self { m: rq.m, n: rq.shift() }
    }

    /// [`rescale_exact`]: `round(acc * M)`, exact in i64.
    #[inline(always)]
    fn rescale_wide(self, acc: i32) -> i64 {
        rescale_exact(acc, self.m, self.n)
    }

    /// [`Requant::rescale`]: the same, clamped to i32.
    #[inline(always)]
    fn rescale(self, acc: i32) -> i32 {
        self.rescale_wide(acc).clamp(i32::MIN as i64, i32::MAX as i64) as i32
    }
}

/// A layer's [`Scale`]s, copied out of the blob's slice.
fn scales(requant: &[Requant], c_out: usize) -> [Scale; MAX_CHANNELS] {
    let mut out = [Scale::ZERO; MAX_CHANNELS];
    for (o, &rq) in out.iter_mut().zip(&requant[..c_out]) {
        *o = Scale::new(rq);
    }
    out
}

/// [`requantize`] for a layer's output, its zero point and lower clamp
/// prepared once: with the zero point in -128..=127 (which [`check_conv`]
/// ensures) the contract's clamp to i32, saturating add and clamp to
/// `lo..=127` give the same byte as one clamp of the exact i64 sum
/// `rescaled + zp_out` (every value the i32 steps saturate lies far outside
/// -128..=127 on the same side), so the output stage is a multiply, a shift
/// and one clamp.
#[derive(Clone, Copy, Debug)]
struct OutputStage {
    zp_out: i64,
    lo: i64,
}

impl OutputStage {
    fn new(zp_out: i32, lo: i32) -> Self {
        Self { zp_out: zp_out as i64, lo: lo.clamp(-128, 127) as i64 }
    }

    #[inline(always)]
    fn apply(self, acc: i32, scale: Scale) -> i8 {
        (scale.rescale_wide(acc) + self.zp_out).clamp(self.lo, 127) as i8
    }

    /// [`Self::apply`] on four channels, the last clamp in vector lanes. A
    /// ReLU clamps about half of a layer's outputs, which a compare and
    /// branch per byte (what the compiler makes of the scalar clamp)
    /// mispredicts; the vector clamp has no branch. Same bytes: the first
    /// clamp (to i16's range, almost never reached) cannot change the second.
    #[inline(always)]
    fn apply4(self, acc: [i32; 4], scales: [Scale; 4]) -> [i8; 4] {
        let v = core::array::from_fn(|j| {
            (scales[j].rescale_wide(acc[j]) + self.zp_out).clamp(i16::MIN as i64, i16::MAX as i64) as i32
        });
        let v = i32x4::new(v).max(i32x4::splat(self.lo as i32)).min(i32x4::splat(127));
        v.to_array().map(|v| v as i8)
    }

    /// `dst[j] = apply(acc[j], scales[j])` over a pixel's channels, four at
    /// a time.
    #[inline(always)]
    fn apply_all(self, dst: &mut [i8], acc: &[i32], scales: &[Scale]) {
        let mut d4 = dst.chunks_exact_mut(4);
        let mut a4 = acc.chunks_exact(4);
        let mut s4 = scales.chunks_exact(4);
        for ((d, a), s) in (&mut d4).zip(&mut a4).zip(&mut s4) {
            // Chunks of exactly 4: the conversions cannot fail.
            let (Ok(a), Ok(s)) = (<[i32; 4]>::try_from(a), <[Scale; 4]>::try_from(s)) else { continue };
            d.copy_from_slice(&self.apply4(a, s));
        }
        for ((d, &a), &s) in d4.into_remainder().iter_mut().zip(a4.remainder()).zip(s4.remainder()) {
            *d = self.apply(a, s);
        }
    }
}

/// Output pixels the portable convolution computes together (along a row).
const BLOCK: usize = 4;

/// Most taps of a kernel (3x3 over [`MAX_CHANNELS`] channels).
const MAX_TAPS: usize = 9 * MAX_CHANNELS;

/// Taps of a packed weight row the portable convolution copies out at a
/// time: a multiple of [`DOT_STEP`], small on the stack (the inference's
/// stack stays under 16 KiB; a whole row, [`MAX_TAPS`], put it over).
const ROW_CHUNK: usize = 128;

/// Taps a dot product's row is padded to: the compiler's vector loop in
/// [`dot4_wide`] takes 16 at a time on x86-64 (two 8-lane steps), so a row of a
/// multiple of 16 has no scalar tail (which cost 8 % of the time at 216 taps).
const DOT_STEP: usize = 16;

/// `sum a[i] * w[i]` in i32 (`w` bytes read as i8), written so the compiler
/// vectorises it.
#[inline(always)]
fn dot(a: &[i16], w: &[u8]) -> i32 {
    a.iter().zip(w).map(|(&a, &w)| a as i32 * w as i8 as i32).fold(0i32, |s, p| s.wrapping_add(p))
}

/// Four dot products of `w` (bytes read as i8) with `a[0..4]` in one pass
/// over `w`: each step of [`LANES`] weights is loaded and widened once for
/// four pixels and multiplied with each pixel's taps by [`wide`]'s
/// `i16x16::dot`, the pairwise multiply-add of the target's base vector set (SSE2's
/// `pmaddwd` on x86-64, NEON on AArch64, simd128 on wasm; plain Rust on a
/// target without one, such as a Cortex-M). Exact: every product is at most
/// 255 * 128 in size, so a pair's sum fits i32 by far.
#[inline(always)]
fn dot4_wide(a: [&[i16]; BLOCK], w: &[u8]) -> [i32; BLOCK] {
    let n = w.len();
    let [a0, a1, a2, a3] = a.map(|a| &a[..n.min(a.len())]);
    let n = a0.len().min(a1.len()).min(a2.len()).min(a3.len());
    let whole = n - n % LANES;
    let mut s = [i32x8::ZERO; BLOCK];
    let (wh, ah) = (&w[..whole], [&a0[..whole], &a1[..whole], &a2[..whole], &a3[..whole]]);
    let mut i = 0;
    while i + LANES <= whole {
        let wv = <[u8; LANES]>::try_from(&wh[i..i + LANES]).unwrap_or([0; LANES]);
        let wv = i16x16::from_i8x16(i8x16::new(wv.map(|b| b as i8)));
        for (s, a) in s.iter_mut().zip(ah) {
            let av = i16x16::new(<[i16; LANES]>::try_from(&a[i..i + LANES]).unwrap_or([0; LANES]));
            *s += av.dot(wv);
        }
        i += LANES;
    }
    let mut out = s.map(|s| s.reduce_add());
    for i in whole..n {
        let w = w[i] as i8 as i32;
        for (o, a) in out.iter_mut().zip([a0, a1, a2, a3]) {
            *o = o.wrapping_add(a[i] as i32 * w);
        }
    }
    out
}

/// The heart of the blocked convolution: how a block's [`BLOCK`] patches
/// (input values under the kernel, zero point removed, as i16) are laid out
/// in the patch buffer, and the four dot products of one weight row (bytes
/// read as i8) with them, exact in wrapping i32. The portable kernels
/// ([`Wide`]) keep one patch per pixel in the weights' order; the ARMv7E-M
/// kernels ([`dsp`]) interleave them for the DSP extension's dual
/// multiply-accumulate. The blocking, weight rows and output stage around
/// them are the same code.
pub(crate) trait Taps {
    /// Gather the patches of output pixels `(oy, ox0 + p)` (past the row's
    /// end, `ox0 + p >= ow`, the last one again), taps `taps..padded` zero.
    fn gather_block(
        conv: &Conv,
        x: &Tensor,
        oy: usize,
        cols: (usize, usize),
        taps: (usize, usize),
        patches: &mut [[i16; MAX_TAPS]; BLOCK],
    );
    /// The four dot products of taps `from..from + w.len()` with `w`.
    fn dot4(patches: &[[i16; MAX_TAPS]; BLOCK], from: usize, w: &[u8]) -> [i32; BLOCK];
}

/// A block's patch buffer, word-aligned: the ARMv7E-M kernels read it two
/// words at a time (`LDRD`, which faults on an address that is not).
#[repr(align(4))]
struct Patches([[i16; MAX_TAPS]; BLOCK]);

/// The portable layout and dot products ([`dot4_wide`], plain Rust with
/// [`wide`]'s vectors).
pub(crate) struct Wide;

impl Taps for Wide {
    #[inline(always)]
    fn gather_block(
        conv: &Conv,
        x: &Tensor,
        oy: usize,
        (ox0, ow): (usize, usize),
        (taps, padded): (usize, usize),
        patches: &mut [[i16; MAX_TAPS]; BLOCK],
    ) {
        for (p, patch) in patches.iter_mut().enumerate() {
            conv.gather(x, oy, (ox0 + p).min(ow - 1), patch);
            patch[taps..padded].fill(0);
        }
    }

    #[inline(always)]
    fn dot4(patches: &[[i16; MAX_TAPS]; BLOCK], from: usize, w: &[u8]) -> [i32; BLOCK] {
        let to = (from + w.len()).min(MAX_TAPS);
        dot4_wide(patches.each_ref().map(|p| &p[from..to]), w)
    }
}

/// Taps [`dot4_wide`] takes at a time: one 16-byte load of weights.
const LANES: usize = 16;

/// A fused shortcut: a convolution of another tensor whose accumulator is
/// rescaled to the main convolution's accumulator scale and added.
#[derive(Clone, Copy, Debug)]
pub struct Shortcut<'a> {
    pub input: Tensor<'a>,
    pub conv: Conv<'a>,
    /// Per output channel: shortcut accumulator scale -> main accumulator scale.
    pub to_main: &'a [Requant],
}

/// Check every argument of a convolution (and its fused shortcut) against
/// the others; returns the output side `(oh, ow)`. Both kernel sets run only
/// after this, so their indexing stays in bounds.
fn check_conv(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    out_len: usize,
) -> Result<(usize, usize), KernelError> {
    x.check()?;
    conv.check(x.c)?;
    if !(-128..=127).contains(&zp_out) {
        return Err(KernelError::BadZeroPoint);
    }
    if conv.k > 3 {
        return Err(KernelError::BadShape);
    }
    let (oh, ow) = (conv.out_side(x.h), conv.out_side(x.w));
    if let Some(s) = shortcut {
        s.input.check()?;
        s.conv.check(s.input.c)?;
        if s.conv.k > 3 {
            return Err(KernelError::BadShape);
        }
    }
    let sc =
        shortcut.map(|s| (s.conv.c_out, (s.conv.out_side(s.input.h), s.conv.out_side(s.input.w)), s.to_main.len()));
    check_fit(conv.c_out, (oh, ow), sc, out_len)?;
    Ok((oh, ow))
}

/// What every convolution kernel checks once its convolutions are: a fused
/// shortcut (`c_out`, output sides, multipliers) lands exactly on the main
/// output, and `out` holds it.
pub(crate) fn check_fit(
    c_out: usize,
    (oh, ow): (usize, usize),
    shortcut: Option<(usize, (usize, usize), usize)>,
    out_len: usize,
) -> Result<(), KernelError> {
    if let Some((sc_c_out, sides, to_main)) = shortcut
        && (sc_c_out != c_out || sides != (oh, ow) || to_main < c_out)
    {
        return Err(KernelError::BadShape);
    }
    if out_len < oh * ow * c_out {
        return Err(KernelError::BufferTooSmall);
    }
    Ok(())
}

/// Run `conv` over `x` into `out` (`out_side^2 * c_out`), with an optional
/// fused shortcut, requantized to `zp_out` and clamped (ReLU fused when `relu`).
/// The portable kernels: plain Rust with [`wide`]'s vectors, any target. A
/// convolution with few taps and no shortcut (the 3-channel stem) goes to
/// `conv_narrow`, every other to `conv_blocked`.
pub fn conv2d(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let mut mem = Separate { input: x.data, shortcut_input: shortcut.map_or(&[], |s| s.input.data), out };
    conv2d_with::<Wide, _>(x, conv, shortcut, zp_out, relu, &mut mem, true)
}

/// Where a convolution reads its inputs and writes its output: separate
/// slices ([`conv2d`]), or one buffer ([`InArena`]) in which the output may
/// share bytes with an input it writes over once read. The kernels borrow
/// each afresh around every block of pixels (read, then write), which is
/// what lets both live in one buffer in safe Rust.
pub(crate) trait Memory {
    fn input(&self) -> &[i8];
    fn shortcut_input(&self) -> &[i8];
    fn out(&mut self) -> &mut [i8];
}

struct Separate<'a> {
    input: &'a [i8],
    shortcut_input: &'a [i8],
    out: &'a mut [i8],
}

impl Memory for Separate<'_> {
    fn input(&self) -> &[i8] {
        self.input
    }
    fn shortcut_input(&self) -> &[i8] {
        self.shortcut_input
    }
    fn out(&mut self) -> &mut [i8] {
        self.out
    }
}

/// A convolution's tensors in one buffer, the arena, as byte ranges; the
/// output may overlap an input it reads for the last time if it starts far
/// enough below it ([`crate::planner::overlap_gap`]): the portable and DSP
/// kernels write output row `r` only after reading the input rows under
/// it, never rows above those they still need. A range outside the buffer
/// reads as empty (the kernels' checks then refuse it).
pub struct InArena<'a> {
    pub buf: &'a mut [i8],
    pub input: core::ops::Range<usize>,
    pub shortcut_input: core::ops::Range<usize>,
    pub out: core::ops::Range<usize>,
}

impl Memory for InArena<'_> {
    fn input(&self) -> &[i8] {
        self.buf.get(self.input.clone()).unwrap_or(&[])
    }
    fn shortcut_input(&self) -> &[i8] {
        self.buf.get(self.shortcut_input.clone()).unwrap_or(&[])
    }
    fn out(&mut self) -> &mut [i8] {
        self.buf.get_mut(self.out.clone()).unwrap_or(&mut [])
    }
}

/// [`conv2d`] over tensors in the arena (`x`'s and the shortcut input's
/// `data` are not read: `mem` says where they are).
pub fn conv2d_in(
    mem: &mut InArena,
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
) -> Result<(), KernelError> {
    conv2d_with::<Wide, _>(x, conv, shortcut, zp_out, relu, mem, true)
}

/// [`conv2d`] with the patches and dot products of `D`, over `mem`;
/// `narrow`: whether the few-taps layers (the stem) go to [`conv_narrow`].
#[inline(always)]
pub(crate) fn conv2d_with<D: Taps, M: Memory>(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
    mem: &mut M,
    narrow: bool,
) -> Result<(), KernelError> {
    let out_len = mem.out().len();
    let x = Tensor { data: mem.input(), ..*x };
    let sc = shortcut.map(|s| Shortcut { input: Tensor { data: mem.shortcut_input(), ..s.input }, ..*s });
    // The checks see the real slices; the output's length is all they read of it.
    let sides = check_conv(&x, conv, sc.as_ref(), zp_out, out_len)?;
    // The shapes only, from here on (the kernels read the data through `mem`).
    let x = Tensor { data: &[], ..x };
    let sc = shortcut.map(|s| Shortcut { input: Tensor { data: &[], ..s.input }, ..*s });
    if narrow && is_narrow(conv, x.c, sc.is_some()) {
        conv_narrow(&x, conv, zp_out, relu, mem, sides);
    } else {
        conv_blocked::<D, M>(&x, conv, sc.as_ref(), zp_out, relu, mem, sides);
    }
    Ok(())
}

/// Whether [`conv2d`] runs `conv` over `c_in` channels with [`conv_narrow`].
fn is_narrow(conv: &Conv, c_in: usize, shortcut: bool) -> bool {
    !shortcut && conv.k * conv.k * c_in <= NARROW_TAPS && conv.c_out.is_multiple_of(4) && conv.c_out <= NARROW_CHANNELS
}

/// Most taps of a convolution [`conv_narrow`] takes (the stem's 27, padded
/// to pairs).
const NARROW_TAPS: usize = 32;

/// Most output channels [`conv_narrow`] takes.
const NARROW_CHANNELS: usize = 32;

/// Output pixels whose patches [`conv_narrow`] gathers before it reads any.
const NARROW_PIXELS: usize = 32;

/// A convolution with at most [`NARROW_TAPS`] taps (the 3-channel stem: 27)
/// vectorised over output channels rather than taps: for each pair of taps,
/// the pixel's two values broadcast and multiplied with the two weights of 4
/// channels at once (`i16x8::dot`), so a pixel's channels come out of the
/// lanes with no horizontal sum (a dot product over the taps, as
/// [`conv_blocked`] takes, ends in one for every 27 taps). The weights are
/// laid out so once per call (2 KiB on the stack), and the patches of
/// [`NARROW_PIXELS`] pixels are gathered before the first is read: a vector
/// load right behind the small stores that wrote it cannot be forwarded and
/// waits for them.
///
/// Never inlined, as [`conv_blocked`].
#[inline(never)]
fn conv_narrow<M: Memory>(x: &Tensor, conv: &Conv, zp_out: i32, relu: bool, mem: &mut M, (oh, ow): (usize, usize)) {
    const PAIRS: usize = NARROW_TAPS / 2;
    const GROUPS: usize = NARROW_CHANNELS / 4;
    let (taps, c_out) = (conv.k * conv.k * x.c, conv.c_out);
    let (pairs, groups) = (taps.div_ceil(2), c_out / 4);
    // `w[p][g]`: lanes `2j, 2j + 1` hold taps `2p, 2p + 1` of channel `4g + j`.
    let mut w = [[i16x8::ZERO; GROUPS]; PAIRS];
    for (p, row) in w.iter_mut().enumerate().take(pairs) {
        for (g, v) in row.iter_mut().enumerate().take(groups) {
            let mut lanes = [0i16; 8];
            for (l, lane) in lanes.iter_mut().enumerate() {
                let (co, t) = (4 * g + l / 2, 2 * p + l % 2);
                if t < taps {
                    let at = if conv.packed { packed::weight_at(taps, co, t) } else { co * taps + t };
                    *lane = conv.weights[at] as i8 as i16;
                }
            }
            *v = i16x8::new(lanes);
        }
    }
    let stage = OutputStage::new(zp_out, if relu { zp_out } else { -128 });
    let out_scales = scales(conv.requant, c_out);
    let mut bias = [0i32; NARROW_CHANNELS];
    bias[..c_out].copy_from_slice(&conv.bias[..c_out]);
    let mut patches = [[0i16; NARROW_TAPS]; NARROW_PIXELS];
    for oy in 0..oh {
        for ox0 in (0..ow).step_by(NARROW_PIXELS) {
            let n = (ow - ox0).min(NARROW_PIXELS);
            let x = Tensor { data: mem.input(), ..*x };
            for (i, patch) in patches[..n].iter_mut().enumerate() {
                conv.gather(&x, oy, ox0 + i, patch); // the tail past `taps` stays 0
            }
            let out = mem.out();
            for (i, patch) in patches[..n].iter().enumerate() {
                let mut acc = [i32x4::ZERO; GROUPS];
                for (pair, wp) in patch.chunks_exact(2).zip(&w).take(pairs) {
                    let (a, b) = (pair[0], pair[1]);
                    let v = i16x8::new([a, b, a, b, a, b, a, b]);
                    for (acc, &wv) in acc.iter_mut().zip(wp).take(groups) {
                        *acc += v.dot(wv);
                    }
                }
                let mut sums = [0i32; NARROW_CHANNELS];
                for ((s4, acc), b4) in sums.chunks_exact_mut(4).zip(&acc).zip(bias.chunks_exact(4)).take(groups) {
                    for ((s, a), &b) in s4.iter_mut().zip(acc.to_array()).zip(b4) {
                        *s = b.wrapping_add(a);
                    }
                }
                let dst = &mut out[(oy * ow + ox0 + i) * c_out..][..c_out];
                stage.apply_all(dst, &sums[..c_out], &out_scales[..c_out]);
            }
        }
    }
}

/// The portable convolution for every other layer. Output pixels go in
/// blocks of `BLOCK` along a row: their patches are gathered (zero point
/// removed, as i16) and each weight row is read once for the block, four
/// dot products of 16 taps a step ([`dot4_wide`]).
///
/// Never inlined: its ~13 KiB of patches and accumulators then sit on the
/// stack only while it runs, not in the frame of a caller that runs the
/// SIMD kernels or [`conv_narrow`] instead.
#[inline(never)]
fn conv_blocked<D: Taps, M: Memory>(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
    mem: &mut M,
    (oh, ow): (usize, usize),
) {
    let lo = if relu { zp_out } else { -128 };
    let stage = OutputStage::new(zp_out, lo);
    let out_scales = scales(conv.requant, conv.c_out);
    let to_main = shortcut.map(|s| scales(s.to_main, conv.c_out));
    let mut buffer = Patches([[0i16; MAX_TAPS]; BLOCK]);
    let patches = &mut buffer.0;
    let mut acc = [[0i32; MAX_CHANNELS]; BLOCK];
    // A piece of one channel's weights of a packed convolution, in the
    // blob's order.
    let mut row = [0u8; ROW_CHUNK];
    let c_out = conv.c_out;
    for oy in 0..oh {
        for ox0 in (0..ow).step_by(BLOCK) {
            // The shortcut first, rescaled to the main accumulator's scale;
            // the main convolution then adds to it (saturating, as the
            // contract adds the two, in either order).
            for a in &mut acc {
                a[..c_out].fill(0);
            }
            if let (Some(s), Some(to_main)) = (shortcut, &to_main) {
                let input = Tensor { data: mem.shortcut_input(), ..s.input };
                s.conv.accumulate_block::<D>(&input, oy, (ox0, ow), patches, &mut acc, &mut row);
                for a in &mut acc {
                    for (a, &scale) in a[..c_out].iter_mut().zip(&to_main[..c_out]) {
                        *a = scale.rescale(*a);
                    }
                }
            }
            conv.accumulate_block::<D>(&Tensor { data: mem.input(), ..*x }, oy, (ox0, ow), patches, &mut acc, &mut row);
            let out = mem.out();
            for (p, a) in acc.iter().enumerate().take(ow - ox0) {
                let dst = &mut out[(oy * ow + ox0 + p) * c_out..][..c_out];
                stage.apply_all(dst, &a[..c_out], &out_scales[..c_out]);
            }
        }
    }
}

/// Global average pool of `x` into `out[..c]`, requantized with `requant[c]`
/// (`M = s_in / (s_out * h * w)`).
pub fn global_average_pool(x: &Tensor, requant: &[Requant], zp_out: i32, out: &mut [i8]) -> Result<(), KernelError> {
    x.check()?;
    if requant.len() < x.c || out.len() < x.c {
        return Err(KernelError::BufferTooSmall);
    }
    let mut acc = [0i32; MAX_CHANNELS];
    for px in x.data[..x.h * x.w * x.c].chunks_exact(x.c) {
        for (a, &v) in acc.iter_mut().zip(px) {
            *a = a.saturating_add(v as i32 - x.zero_point);
        }
    }
    for c in 0..x.c {
        out[c] = requantize(acc[c], requant[c], zp_out, -128, 127);
    }
    Ok(())
}

/// A dense layer's accumulators: `acc[c] = bias[c] + sum (x - zp) * w[c]`
/// (weights `[c_out][c_in]`, bytes read as i8).
pub fn dense_accumulate(
    x: &[i8],
    zp_in: i32,
    weights: &[u8],
    bias: &[i32],
    acc: &mut [i32],
) -> Result<(), KernelError> {
    let (c_in, c_out) = (x.len(), acc.len());
    if !(-128..=127).contains(&zp_in) {
        return Err(KernelError::BadZeroPoint);
    }
    if c_in == 0 || c_in > MAX_VECTOR || c_out == 0 {
        return Err(KernelError::BadShape);
    }
    if weights.len() < c_in * c_out || bias.len() < c_out {
        return Err(KernelError::BufferTooSmall);
    }
    acc.copy_from_slice(&bias[..c_out]);
    // A flattened map is read MAX_CHANNELS values at a time, so the centred
    // copy stays small on the stack; the sums are exact, so the split
    // changes nothing (the contract bounds them well inside i32).
    let mut centred = [0i16; MAX_CHANNELS];
    for (k, chunk) in x.chunks(MAX_CHANNELS).enumerate() {
        let at = k * MAX_CHANNELS;
        for (d, &s) in centred.iter_mut().zip(chunk) {
            *d = s as i16 - zp_in as i16;
        }
        for (co, a) in acc.iter_mut().enumerate() {
            *a = a.saturating_add(dot(&centred[..chunk.len()], &weights[co * c_in + at..][..chunk.len()]));
        }
    }
    Ok(())
}

/// The SIMD kernels' shared tests: random convolutions through the portable
/// kernel and through one packed kernel must give the same bytes.
#[cfg(all(test, target_arch = "x86_64"))]
pub(crate) mod testing {
    use super::packed::{self, PackedConv, PackedShortcut, to_u8_form};
    use super::*;

    /// A packed kernel's signature (`avx2::conv2d`, `avx512::conv2d`).
    pub type PackedKernel =
        fn(&Tensor, &PackedConv, Option<&PackedShortcut>, i32, bool, &mut [i8]) -> Result<(), KernelError>;

    use super::rand::Rand;

    /// Room for every tensor of the cases below (the largest: 16 x 16 x 128).
    const BYTES: usize = 16 * 16 * 128;
    /// Most input and output channels of the cases below.
    const C_IN: usize = 64;
    const C_OUT: usize = 128;

    /// One random convolution (with or without a shortcut) through both
    /// kernels; returns whether they agree.
    #[allow(clippy::too_many_arguments)]
    fn both_agree(
        simd: PackedKernel,
        r: &mut Rand,
        (h, w_side): (usize, usize),
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        fused: bool,
    ) -> bool {
        let x_data: [i8; BYTES] = r.i8s();
        let sc_data: [i8; BYTES] = r.i8s();
        let w: [u8; 9 * C_IN * C_OUT] = r.weights();
        let bias: [i32; C_OUT] = core::array::from_fn(|_| (r.next() as i32) >> 12);
        let bias_sc: [i32; C_OUT] = core::array::from_fn(|_| (r.next() as i32) >> 12);
        let high = r.next().is_multiple_of(2);
        let rq: [Requant; C_OUT] = core::array::from_fn(|_| r.requant(high));
        let to_main: [Requant; C_OUT] = core::array::from_fn(|_| r.requant(false));
        let x = Tensor { data: &x_data[..h * w_side * c_in], h, w: w_side, c: c_in, zero_point: r.zero_point() };
        let conv = Conv { k, stride, c_out, weights: &w, packed: false, bias: &bias, requant: &rq };
        let sc_c = 16;
        let sc_input =
            Tensor { data: &sc_data[..h * w_side * sc_c], h, w: w_side, c: sc_c, zero_point: r.zero_point() };
        let sc_conv = Conv { k: 1, stride, c_out, weights: &w, packed: false, bias: &bias_sc, requant: &rq };
        let shortcut = Shortcut { input: sc_input, conv: sc_conv, to_main: &to_main };
        let (zp_out, relu) = (r.zero_point(), r.next().is_multiple_of(2));
        let n = conv.out_side(h) * conv.out_side(w_side) * c_out;
        let mut want = [0i8; BYTES];
        conv2d(&x, &conv, fused.then_some(&shortcut), zp_out, relu, &mut want[..n]).unwrap();

        let mut pw = [0u8; packed::packed_len(3, C_IN, C_OUT)];
        let mut init = [0i32; C_OUT];
        packed::pack(&w, (k, c_in, c_out), &mut pw).unwrap();
        init[..c_out].copy_from_slice(&bias[..c_out]);
        packed::start_values(&w, false, k * k * c_in, x.zero_point, &mut init[..c_out]).unwrap();
        let mut pw_sc = [0u8; packed::packed_len(1, 16, C_OUT)];
        let mut init_sc = [0i32; C_OUT];
        packed::pack(&w, (1, sc_c, c_out), &mut pw_sc).unwrap();
        init_sc[..c_out].copy_from_slice(&bias_sc[..c_out]);
        packed::start_values(&w, false, sc_c, sc_input.zero_point, &mut init_sc[..c_out]).unwrap();
        // The portable kernel on the same weights stored packed (a packed blob).
        let from_packed = Conv { weights: &pw, packed: true, ..conv };
        let sc_from_packed = Shortcut { conv: Conv { weights: &pw_sc, packed: true, ..sc_conv }, ..shortcut };
        let mut portable_packed = [0i8; BYTES];
        conv2d(&x, &from_packed, fused.then_some(&sc_from_packed), zp_out, relu, &mut portable_packed[..n]).unwrap();
        if portable_packed[..n] != want[..n] {
            return false;
        }
        let mut xu = x_data;
        to_u8_form(&mut xu);
        let mut su = sc_data;
        to_u8_form(&mut su);
        let xu_t = Tensor { data: &xu[..h * w_side * c_in], ..x };
        let pconv = PackedConv { k, stride, c_in, c_out, weights: &pw, init: &init, requant: &rq };
        let psc = PackedShortcut {
            input: Tensor { data: &su[..h * w_side * sc_c], ..sc_input },
            conv: PackedConv { k: 1, stride, c_in: sc_c, c_out, weights: &pw_sc, init: &init_sc, requant: &rq },
            to_main: &to_main,
        };
        let mut got = [0i8; BYTES];
        simd(&xu_t, &pconv, fused.then_some(&psc), zp_out, relu, &mut got[..n]).unwrap();
        to_u8_form(&mut got[..n]);
        got[..n] == want[..n]
    }

    /// Every shape the network uses and awkward ones (3 and 17 channels, one
    /// pixel); returns the number of cases (each asserted).
    pub fn random_convolutions_agree(simd: PackedKernel) -> usize {
        let mut r = Rand(0x9e37_79b9);
        let mut cases = 0;
        // The tiles of the AVX-512 kernel: one to four channel blocks, a
        // last block of 8 or 3 channels, two passes (128; 80 in passes of
        // two and three blocks, the stem's gathered patches among them).
        let channels =
            [(3, 16), (16, 24), (24, 24), (24, 40), (8, 3), (1, 17), (48, 48), (64, 64), (20, 72), (12, 128), (3, 80)];
        for &(c_in, c_out) in &channels {
            for &(k, stride) in &[(3, 1), (3, 2), (1, 2), (1, 1)] {
                for &side in &[1, 2, 5, 8, 16] {
                    for fused in [false, true] {
                        assert!(
                            both_agree(simd, &mut r, (side, side), c_in, c_out, k, stride, fused),
                            "c_in {c_in} c_out {c_out} k {k} stride {stride} side {side} shortcut {fused}"
                        );
                        cases += 1;
                    }
                }
            }
        }
        // Rows wider than what a kernel widens ahead at once (the AVX2
        // kernel's 64 stem pixels, its 3,200 values of input rows), ending
        // in an odd pixel.
        for (c_in, k, stride) in [(3, 3, 1), (1, 3, 1), (3, 3, 2), (16, 3, 1), (16, 3, 2)] {
            assert!(both_agree(simd, &mut r, (3, 301), c_in, 16, k, stride, false), "wide row, c_in {c_in}");
            cases += 1;
        }
        cases
    }

    /// Short buffers, bad zero points, mismatched channels: the portable
    /// kernel's errors, never a panic.
    pub fn bad_arguments_are_refused(simd: PackedKernel) {
        let x = Tensor { data: &[0; 8], h: 3, w: 3, c: 1, zero_point: 0 };
        let w = [0u8; packed::packed_len(3, 1, 1)];
        let conv =
            PackedConv { k: 3, stride: 1, c_in: 1, c_out: 1, weights: &w, init: &[0], requant: &[Requant::ZERO] };
        assert_eq!(simd(&x, &conv, None, 0, false, &mut [0; 9]), Err(KernelError::BufferTooSmall));
        let x = Tensor { data: &[0; 9], ..x };
        assert_eq!(simd(&x, &conv, None, 0, false, &mut [0; 8]), Err(KernelError::BufferTooSmall));
        assert_eq!(simd(&x, &conv, None, 300, false, &mut [0; 9]), Err(KernelError::BadZeroPoint));
        let short = PackedConv { weights: &w[..10], ..conv };
        assert_eq!(simd(&x, &short, None, 0, false, &mut [0; 9]), Err(KernelError::BufferTooSmall));
        let other = PackedConv { c_in: 2, ..conv };
        assert_eq!(simd(&x, &other, None, 0, false, &mut [0; 9]), Err(KernelError::BadShape));
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::{vec, vec::Vec};

    const ONE: Requant = Requant { m: 1 << 30, n: 30 }; // M = 1

    #[test]
    fn a_centre_tap_kernel_copies_its_input_minus_the_zero_point() {
        let data: [i8; 9] = [1, 2, 3, 4, 5, 6, 7, 8, 9];
        let x = Tensor { data: &data, h: 3, w: 3, c: 1, zero_point: 1 };
        let w = [0u8, 0, 0, 0, 1, 0, 0, 0, 0];
        let conv = Conv { k: 3, stride: 1, c_out: 1, weights: &w, packed: false, bias: &[0], requant: &[ONE] };
        let mut out = [0i8; 9];
        conv2d(&x, &conv, None, 0, false, &mut out).unwrap();
        assert_eq!(out, [0, 1, 2, 3, 4, 5, 6, 7, 8]);
    }

    #[test]
    fn the_prepared_output_stage_gives_the_contract_bytes() {
        // Extremes of every argument, where the contract's i32 steps saturate.
        let accs = [i32::MIN, i32::MIN + 1, -1 << 24, -70_000, -129, -1, 0, 1, 127, 70_000, 1 << 24, i32::MAX];
        let rqs = [
            Requant::ZERO,
            Requant { m: i32::MAX, n: 1 },
            Requant { m: i32::MAX, n: 62 },
            Requant { m: 1 << 30, n: 31 },
            Requant { m: 1_500_000_000, n: 38 },
            Requant { m: 1 << 30, n: 0 }, // invalid shift: both clamp it the same way
        ];
        for &acc in &accs {
            for &rq in &rqs {
                for zp in [-128, -5, 0, 127] {
                    for lo in [-128, zp] {
                        let want = requantize(acc, rq, zp, lo, 127);
                        assert_eq!(Scale::new(rq).rescale(acc), rq.rescale(acc));
                        assert_eq!(OutputStage::new(zp, lo).apply(acc, Scale::new(rq)), want, "{acc} {rq:?} {zp} {lo}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_four_channel_output_stage_gives_the_same_bytes() {
        let accs = [i32::MIN, -1 << 24, -70_000, -129, -1, 0, 1, 127, 70_000, 1 << 24, i32::MAX];
        let rqs = [Requant::ZERO, Requant { m: i32::MAX, n: 1 }, Requant { m: 1_500_000_000, n: 38 }];
        for zp in [-128, -5, 0, 127] {
            for lo in [-128, zp] {
                let stage = OutputStage::new(zp, lo);
                for &rq in &rqs {
                    let scales: [Scale; 4] = [Scale::new(rq); 4];
                    for a in accs.windows(4) {
                        let a: [i32; 4] = a.try_into().unwrap();
                        assert_eq!(stage.apply4(a, scales), a.map(|a| stage.apply(a, Scale::new(rq))));
                    }
                }
            }
        }
    }

    /// The contract written out, one output byte at a time.
    fn naive(x: &Tensor, conv: &Conv, shortcut: Option<&Shortcut>, zp_out: i32, relu: bool) -> Vec<i8> {
        fn sums(x: &Tensor, conv: &Conv, oy: usize, ox: usize, co: usize) -> i32 {
            let (k, pad) = (conv.k as isize, (conv.k / 2) as isize);
            let mut s = 0i32;
            for ky in 0..k {
                for kx in 0..k {
                    let (iy, ix) = ((oy * conv.stride) as isize + ky - pad, (ox * conv.stride) as isize + kx - pad);
                    if iy < 0 || ix < 0 || iy as usize >= x.h || ix as usize >= x.w {
                        continue;
                    }
                    for ci in 0..x.c {
                        let v = x.data[(iy as usize * x.w + ix as usize) * x.c + ci] as i32 - x.zero_point;
                        let w = conv.weights[((co * conv.k + ky as usize) * conv.k + kx as usize) * x.c + ci] as i8;
                        s += v * w as i32;
                    }
                }
            }
            conv.bias[co].wrapping_add(s)
        }
        let (oh, ow) = (conv.out_side(x.h), conv.out_side(x.w));
        let mut out = Vec::new();
        for oy in 0..oh {
            for ox in 0..ow {
                for co in 0..conv.c_out {
                    let mut acc = sums(x, conv, oy, ox, co);
                    if let Some(s) = shortcut {
                        acc = acc.saturating_add(s.to_main[co].rescale(sums(&s.input, &s.conv, oy, ox, co)));
                    }
                    out.push(requantize(acc, conv.requant[co], zp_out, if relu { zp_out } else { -128 }, 127));
                }
            }
        }
        out
    }

    #[test]
    fn both_portable_convolutions_give_the_contract_bytes_on_every_shape() {
        // A small generator (the core has no dev-dependencies).
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let bytes = |n: usize, next: &mut dyn FnMut() -> u64| (0..n).map(|_| next() as u8).collect::<Vec<u8>>();
        let mut runs = [0usize; 2];
        for c_in in [1, 3, 4, 5, 40] {
            for c_out in [1, 3, 4, 8, 12, 20, 32, 36] {
                for (k, stride) in [(1, 1), (1, 2), (3, 1), (3, 2)] {
                    let side = 5 + (next() % 5) as usize;
                    let data: Vec<i8> = bytes(side * side * c_in, &mut next).into_iter().map(|b| b as i8).collect();
                    let x = Tensor { data: &data, h: side, w: side, c: c_in, zero_point: (next() % 256) as i32 - 128 };
                    let weights = bytes(k * k * c_in * c_out, &mut next);
                    let bias: Vec<i32> = (0..c_out).map(|_| (next() % 20_001) as i32 - 10_000).collect();
                    let requant: Vec<Requant> =
                        (0..c_out).map(|_| Requant { m: (1 << 30) + (next() % (1 << 29)) as i32, n: 36 }).collect();
                    let conv =
                        Conv { k, stride, c_out, weights: &weights, packed: false, bias: &bias, requant: &requant };
                    let (sc_w, sc_b) = (bytes(c_in * c_out, &mut next), vec![7i32; c_out]);
                    let to_main: Vec<Requant> = (0..c_out).map(|_| Requant { m: 1 << 29, n: 30 }).collect();
                    let sc_conv =
                        Conv { k: 1, stride, c_out, weights: &sc_w, packed: false, bias: &sc_b, requant: &to_main };
                    let shortcut = Shortcut { input: x, conv: sc_conv, to_main: &to_main };
                    // The same weights stored packed, as a packed blob holds them.
                    let pack = |w: &[u8], k: usize| {
                        let mut p = vec![0u8; packed::packed_len(k, c_in, c_out)];
                        packed::pack(w, (k, c_in, c_out), &mut p).unwrap();
                        p
                    };
                    let (pw, psc_w) = (pack(&weights, k), pack(&sc_w, 1));
                    let conv_p = Conv { weights: &pw, packed: true, ..conv };
                    let shortcut_p = Shortcut { conv: Conv { weights: &psc_w, packed: true, ..sc_conv }, ..shortcut };
                    for (sc, sc_p) in [(None, None), (Some(&shortcut), Some(&shortcut_p))] {
                        for relu in [false, true] {
                            let zp_out = (next() % 256) as i32 - 128;
                            let want = naive(&x, &conv, sc, zp_out, relu);
                            let mut got = vec![0i8; want.len()];
                            conv2d(&x, &conv, sc, zp_out, relu, &mut got).unwrap();
                            assert_eq!(got, want, "c_in {c_in} c_out {c_out} k {k} stride {stride} {sc:?} relu {relu}");
                            conv2d(&x, &conv_p, sc_p, zp_out, relu, &mut got).unwrap();
                            assert_eq!(
                                got, want,
                                "packed: c_in {c_in} c_out {c_out} k {k} stride {stride} relu {relu}"
                            );
                            runs[is_narrow(&conv, c_in, sc.is_some()) as usize] += 1;
                        }
                    }
                }
            }
        }
        assert!(runs.iter().all(|&n| n > 20), "both kernels ran: {runs:?}");
    }

    #[test]
    fn padding_contributes_the_real_value_zero() {
        // All-ones 3x3 kernel over a constant tensor: corners see 4 taps, edges 6, centre 9.
        let data = [3i8; 9];
        let x = Tensor { data: &data, h: 3, w: 3, c: 1, zero_point: 1 };
        let conv = Conv { k: 3, stride: 1, c_out: 1, weights: &[1; 9], packed: false, bias: &[0], requant: &[ONE] };
        let mut out = [0i8; 9];
        conv2d(&x, &conv, None, 0, false, &mut out).unwrap();
        assert_eq!(out, [8, 12, 8, 12, 18, 12, 8, 12, 8]);
    }

    #[test]
    fn short_buffers_and_bad_shapes_are_errors_not_panics() {
        let data = [0i8; 8];
        let x = Tensor { data: &data, h: 3, w: 3, c: 1, zero_point: 0 };
        let conv = Conv { k: 3, stride: 1, c_out: 1, weights: &[1; 9], packed: false, bias: &[0], requant: &[ONE] };
        assert_eq!(conv2d(&x, &conv, None, 0, false, &mut [0; 9]), Err(KernelError::BufferTooSmall));
        let x = Tensor { data: &[0; 9], ..x };
        assert_eq!(conv2d(&x, &conv, None, 0, false, &mut [0; 8]), Err(KernelError::BufferTooSmall));
        let even = Conv { k: 2, ..conv };
        assert_eq!(conv2d(&x, &even, None, 0, false, &mut [0; 9]), Err(KernelError::BadShape));
        assert_eq!(dense_accumulate(&[], 0, &[], &[], &mut [0]), Err(KernelError::BadShape));
        let odd_zero = Tensor { zero_point: 300, ..x };
        assert_eq!(conv2d(&odd_zero, &conv, None, 0, false, &mut [0; 9]), Err(KernelError::BadZeroPoint));
        assert_eq!(dense_accumulate(&[1], 200, &[1], &[0], &mut [0]), Err(KernelError::BadZeroPoint));
    }
}
