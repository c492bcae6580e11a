//! The convolution on x86_64 CPUs with AVX-512 VNNI (`vpdpbusd`: 64 u8 x i8
//! products summed into 16 i32 lanes per instruction), bit-exact with the
//! portable [`super::conv2d`]: integer sums are exact in both, and the
//! requantization here is the contract's, lane by lane in i64.
//!
//! Tensors in u8 form and weights in the packed layout of [`super::packed`]
//! (made once by the plan). The output is computed in tiles: up to 16 pixels
//! (in row-major order, across rows) by up to four blocks of 16 output
//! channels, at most 24 accumulator registers, so that each 64-byte weight
//! group is loaded once for all the tile's pixels and each pixel's 4-byte
//! input group is broadcast once for all its blocks. The pixels read their
//! taps straight from the input tensor (taps outside it from a row of
//! padding bytes), with no patch copied, unless `c_in` is not a multiple of 4
//! (the stem's RGB), whose patches are gathered first. A fused shortcut is
//! accumulated over the same tile, and the requantization of both works on
//! the accumulator registers before the tile's bytes are stored.
//!
//! Used only when [`available`] says the CPU and OS support it: compiled in on
//! every x86_64 target, chosen at run time by `cpuid` (or statically when the
//! build enables the features). The same tests run against every kernel set.
#![allow(unsafe_code)]

use super::packed::{self, GROUP, Geometry, PackedConv, PackedShortcut, as_u8, as_u8_mut};
use super::{KernelError, MAX_CHANNELS, Tensor};
use crate::quant::Requant;
use core::arch::x86_64::*;
use core::sync::atomic::{AtomicU8, Ordering};

pub use super::packed::to_u8_form;

/// Lanes (output channels) per block.
const LANES: usize = packed::LANES;
/// Longest patch: a 3x3 kernel over [`MAX_CHANNELS`] channels (a multiple of 4).
const MAX_TAPS: usize = 9 * MAX_CHANNELS;

static DETECTED: AtomicU8 = AtomicU8::new(0);

/// Whether this CPU and its OS run the AVX-512 VNNI kernel (AVX-512 F, BW, VL
/// and VNNI, and the OS saving the ZMM registers). Detected once.
pub fn available() -> bool {
    if cfg!(all(
        target_feature = "avx512f",
        target_feature = "avx512bw",
        target_feature = "avx512vl",
        target_feature = "avx512vnni"
    )) {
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
    // AVX-512 F (ebx 16), BW (ebx 30), VL (ebx 31), VNNI (ecx 11).
    let cpu = leaf7.ebx & (1 << 16) != 0
        && leaf7.ebx & (1 << 30) != 0
        && leaf7.ebx & (1 << 31) != 0
        && leaf7.ecx & (1 << 11) != 0;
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
    // Reads hold offsets below 2^31 (no tensor of the core comes near).
    if x.data.len() >= IN_SCRATCH as usize || shortcut.is_some_and(|s| s.input.data.len() >= IN_SCRATCH as usize) {
        return Err(KernelError::BadShape);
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

/// One output pixel's channel block, stored in u8 form: the contract's
/// `clamp(zp_out + rescale(acc), lo, 127)` where `acc` is the 16 lanes
/// widened to i64 (`a`, the shortcut's term already added). `rescale`
/// saturates to i32 (`vpmovsqd`) and `zp_out` is then added saturating;
/// clamping to `[lo, 127] - zp_out` before adding it is the same.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn store_block(a: [__m512i; 2], rq: &Lanes64, zp_out: i32, lo: i32, dst: &mut [u8]) {
    let low = _mm512_cvtsepi64_epi32(rescale64(a[0], rq, 0));
    let high = _mm512_cvtsepi64_epi32(rescale64(a[1], rq, 1));
    let v = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(low), high);
    let v = _mm512_min_epi32(_mm512_max_epi32(v, _mm512_set1_epi32(lo - zp_out)), _mm512_set1_epi32(127 - zp_out));
    let bytes = _mm512_cvtepi32_epi8(_mm512_add_epi32(v, _mm512_set1_epi32(zp_out + 128)));
    let n = dst.len().min(LANES);
    // SAFETY: writes the first `n <= dst.len()` bytes of `dst` (the mask).
    unsafe { _mm_mask_storeu_epi8(dst.as_mut_ptr().cast(), ((1u32 << n) - 1) as u16, bytes) };
}

/// The shortcut's term of one pixel's channel block: `rescale_sc(acc_sc)`
/// saturated to i32.
#[target_feature(enable = "avx512f")]
fn shortcut_term(acc: __m512i, q: &Lanes64) -> __m512i {
    let a = widen(acc);
    let low = _mm512_cvtsepi64_epi32(rescale64(a[0], q, 0));
    let high = _mm512_cvtsepi64_epi32(rescale64(a[1], q, 1));
    _mm512_inserti64x4::<1>(_mm512_castsi256_si512(low), high)
}

/// Most output pixels of one tile (the width of [`Reads`]).
const TILE: usize = 16;
/// Bytes for the gathered patches of one tile (convolutions whose `c_in`
/// is not a multiple of 4: the stem's 28-byte patches, 16 of them).
const PATCH_BYTES: usize = MAX_TAPS;

/// Output pixels per tile when `blocks` channel blocks are accumulated at
/// once: as many as fit the 32 zmm registers beside the `blocks` weight
/// registers and the broadcast (`pixels * blocks <= 24`).
const fn tile_pixels(blocks: usize) -> usize {
    match blocks {
        0 | 1 => 16,
        2 => 12,
        3 => 8,
        _ => 6,
    }
}

/// Where each pixel of a tile reads each tap's 4-byte groups: straight from
/// the input tensor, from a row of padding bytes for taps outside it, or
/// (when `c_in` is not a multiple of 4) from the pixel's gathered patch, then
/// read as a single tap. Each place is an offset into the input or, with
/// [`IN_SCRATCH`] set, into the scratch (the padding row, then the patches):
/// half a pointer's size, for the stack. Every place has `4 * groups`
/// readable bytes.
struct Reads {
    at: [[u32; TILE]; 9],
    input: *const u8,
    scratch: *const u8,
    taps: usize,
    groups: usize,
}

/// The flag of an offset into the scratch.
const IN_SCRATCH: u32 = 1 << 31;
/// Scratch bytes of one input: a padding row, then the gathered patches.
const SCRATCH_BYTES: usize = MAX_CHANNELS + PATCH_BYTES;

impl Reads {
    /// The first `P` pixels' places of tap `t`.
    #[inline(always)]
    fn tap<const P: usize>(&self, t: usize) -> [*const u8; P] {
        let at = &self.at[t.min(8)];
        core::array::from_fn(|j| {
            let o = at[j.min(TILE - 1)];
            let base = if o & IN_SCRATCH != 0 { self.scratch } else { self.input };
            base.wrapping_add((o & !IN_SCRATCH) as usize)
        })
    }
}

/// What one tile's reads are built from: the input in u8 form, its zero
/// point's padding row, and each tap's offset from a pixel's first byte.
struct Input<'a> {
    bytes: &'a [u8],
    g: Geometry,
    /// The padding byte: the zero point in u8 form.
    pad: u8,
    offsets: [usize; 9],
}

impl<'a> Input<'a> {
    fn new(bytes: &'a [u8], zp: i32, g: Geometry) -> Input<'a> {
        let mut offsets = [0; 9];
        g.direct_offsets(0, &[], &mut [], &mut offsets);
        Input { bytes, g, pad: (zp + 128) as u8, offsets }
    }

    /// A scratch for [`Input::reads`]: the padding row filled.
    fn scratch(&self) -> [u8; SCRATCH_BYTES] {
        [self.pad; SCRATCH_BYTES]
    }

    fn gathered(&self) -> bool {
        !self.g.c_in.is_multiple_of(4)
    }

    /// Most pixels a tile gathers for (at least one): the patches, and the
    /// 16 bytes a kernel row's copy may write past the last.
    fn gathered_pixels(&self) -> usize {
        if self.gathered() { ((PATCH_BYTES - 16) / self.g.taps).clamp(1, TILE) } else { TILE }
    }

    /// The reads of the output pixels `first..first + n` (of `ow` a row),
    /// the columns from `n` on repeating pixel `n - 1`; `1 <= n <= TILE` and
    /// `n <= gathered_pixels()`.
    /// The input is shorter than 2^31 bytes (`conv2d` checks), so every
    /// offset fits below [`IN_SCRATCH`].
    fn reads(&self, (first, n, ow): (usize, usize, usize), scratch: &mut [u8; SCRATCH_BYTES]) -> Reads {
        let g = &self.g;
        let mut r = Reads {
            at: [[IN_SCRATCH; TILE]; 9], // the padding row
            input: self.bytes.as_ptr(),
            scratch: scratch.as_ptr(),
            taps: g.k * g.k,
            groups: g.c_in / 4,
        };
        let n = n.clamp(1, TILE);
        if self.gathered() {
            (r.taps, r.groups) = (1, g.taps / 4);
        }
        let (mut oy, mut ox) = (first / ow.max(1), first % ow.max(1));
        for j in 0..n {
            if self.gathered() {
                let at = MAX_CHANNELS + j * g.taps;
                self.gather(oy, ox, &mut scratch[at..]);
                r.at[0][j] = IN_SCRATCH | at as u32;
            } else if g.direct(oy, ox) {
                // The window lies inside the tensor: base + offset + c_in
                // <= h * w * c_in <= bytes.len() (`packed::check`).
                let base = g.window_start(oy, ox);
                for (at, off) in r.at.iter_mut().zip(&self.offsets[..g.k * g.k]) {
                    at[j] = (base + off) as u32;
                }
            } else {
                for ky in 0..g.k {
                    let iy = (oy * g.stride + ky).wrapping_sub(g.pad);
                    for kx in 0..g.k {
                        let ix = (ox * g.stride + kx).wrapping_sub(g.pad);
                        if iy < g.h && ix < g.w {
                            r.at[ky * g.k + kx][j] = ((iy * g.w + ix) * g.c_in) as u32;
                        }
                    }
                }
            }
            ox += 1;
            if ox == ow {
                (oy, ox) = (oy + 1, 0);
            }
        }
        for at in &mut r.at[..r.taps.min(9)] {
            let last = at[n - 1];
            at[n..].fill(last);
        }
        r
    }

    /// The patch of output pixel (`oy`, `ox`) into `dst` (`[tap][c_in]`,
    /// padding taps holding the padding byte). A window inside the tensor
    /// whose kernel rows are at most 16 bytes (the stem's 9) is copied 16
    /// bytes a row, each row's excess overwritten by the next row or lying
    /// past the patch, where the weights are zero.
    fn gather(&self, oy: usize, ox: usize, dst: &mut [u8]) {
        let g = &self.g;
        let row = g.k * g.c_in;
        if row <= 16 && g.direct_rows(oy, ox) && dst.len() >= (g.k - 1) * row + 16 {
            let base = g.window_start(oy, ox);
            for ky in 0..g.k {
                let from = base + ky * g.w * g.c_in;
                if let (Some(src), Some(d)) = (self.bytes.get(from..from + 16), dst.get_mut(ky * row..ky * row + 16)) {
                    d.copy_from_slice(src);
                    continue;
                }
                return packed::gather(self.bytes, g, self.pad as i32 - 128, oy, ox, dst);
            }
            return;
        }
        packed::gather(self.bytes, g, self.pad as i32 - 128, oy, ox, dst)
    }
}

/// The accumulators of `P` pixels by `B` channel blocks, each block's
/// starting values `init`: for every tap and 4-byte group, the `B` weight
/// registers are loaded once for the `P` pixels, and each pixel's group is
/// broadcast once for the `B` blocks.
///
/// # Safety
/// `reads` holds places as [`Reads`] says, `P <= TILE`, and `weights` has
/// `B` blocks of `block_len >= reads.taps * reads.groups * GROUP` bytes.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn accumulate<const B: usize, const P: usize>(
    reads: &Reads,
    weights: *const u8,
    block_len: usize,
    init: &[__m512i; B],
) -> [[__m512i; B]; P] {
    let mut acc = [*init; P];
    let groups = reads.groups;
    for t in 0..reads.taps.min(9) {
        let px: [*const u8; P] = reads.tap::<P>(t);
        // SAFETY (every read below): weights of tap t, group gi, block b lie
        // at b * block_len + (t * groups + gi) * GROUP < B * block_len; each
        // pointer has 4 * groups bytes (the function's contract).
        let wt = unsafe { weights.add(t * groups * GROUP) };
        for gi in 0..groups {
            let w: [__m512i; B] =
                core::array::from_fn(|b| unsafe { _mm512_loadu_si512(wt.add(b * block_len + gi * GROUP).cast()) });
            for j in 0..P {
                let a = _mm512_set1_epi32(unsafe { px[j].add(4 * gi).cast::<i32>().read_unaligned() });
                for b in 0..B {
                    acc[j][b] = _mm512_dpbusd_epi32(acc[j][b], a, w[b]);
                }
            }
        }
    }
    acc
}

/// One layer's fixed parts as a tile sees them.
struct Layer<'a> {
    conv: &'a PackedConv<'a>,
    g: Geometry,
    /// The shortcut's conv and geometry.
    shortcut: Option<(&'a PackedShortcut<'a>, Geometry)>,
    zp_out: i32,
    lo: i32,
}

/// Starting values of `B` blocks from channel block `block0` on.
#[target_feature(enable = "avx512f")]
fn starts<const B: usize>(init: &[i32], block0: usize, c_out: usize) -> [__m512i; B] {
    core::array::from_fn(|b| load_i32x16(&init[((block0 + b) * LANES).min(c_out)..c_out]))
}

/// What every tile of one pass (channel blocks `block0..block0 + B`)
/// shares: starting values and requantization constants, made once.
struct Pass<const B: usize> {
    block0: usize,
    init: [__m512i; B],
    requant: [Lanes64; B],
    /// The shortcut's starting values and its to-main constants.
    shortcut: Option<([__m512i; B], [Lanes64; B])>,
}

impl<const B: usize> Pass<B> {
    #[target_feature(enable = "avx512f")]
    fn new(l: &Layer, block0: usize) -> Pass<B> {
        let c_out = l.conv.c_out;
        let consts = |rq: &[Requant]| core::array::from_fn(|b| lanes64(rq, (block0 + b) * LANES, c_out));
        Pass {
            block0,
            init: starts::<B>(l.conv.init, block0, c_out),
            requant: consts(l.conv.requant),
            shortcut: l.shortcut.map(|(s, _)| (starts::<B>(s.conv.init, block0, c_out), consts(s.to_main))),
        }
    }
}

/// Tile `(first, n)` of the output, the pass's channel blocks.
///
/// # Safety
/// As [`accumulate`] for both reads; `P` is at least the tile's width.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
unsafe fn tile<const B: usize, const P: usize>(
    l: &Layer,
    pass: &Pass<B>,
    (reads, sc_reads): (&Reads, Option<&Reads>),
    (first, n): (usize, usize),
    out: &mut [u8],
) {
    let (c_out, block0) = (l.conv.c_out, pass.block0);
    let block_len = l.g.block_len();
    let weights = l.conv.weights[block0 * block_len..].as_ptr();
    // SAFETY: the caller's contract; B blocks from block0 lie in `weights`
    // (`packed::check`: ceil(c_out / 16) blocks).
    let acc = unsafe { accumulate::<B, P>(reads, weights, block_len, &pass.init) };
    // The shortcut's accumulators, taken into the requantization below.
    let mut sc = [[_mm512_setzero_si512(); B]; P];
    let mut to_main = None;
    if let (Some((s, sg)), Some(sc_reads), Some((sc_init, q))) = (l.shortcut, sc_reads, &pass.shortcut) {
        let sc_len = sg.block_len();
        let sc_weights = s.conv.weights[block0 * sc_len..].as_ptr();
        // SAFETY: as above, for the shortcut's conv.
        sc = unsafe { accumulate::<B, P>(sc_reads, sc_weights, sc_len, sc_init) };
        to_main = Some(q);
    }
    let (i32_lo, i32_hi) = (i32::MIN as i64, i32::MAX as i64);
    for (b, rq) in pass.requant.iter().enumerate() {
        let co0 = (block0 + b) * LANES;
        for j in 0..P.min(n) {
            let mut a = widen(acc[j][b]);
            if let Some(q) = to_main {
                let t = widen(shortcut_term(sc[j][b], &q[b]));
                a = [0, 1].map(|h| clamp64(_mm512_add_epi64(a[h], t[h]), i32_lo, i32_hi));
            }
            let dst = &mut out[(first + j) * c_out + co0..][..LANES.min(c_out - co0)];
            store_block(a, rq, l.zp_out, l.lo, dst);
        }
    }
}

/// One pass over every tile of the output.
///
/// # Safety
/// As [`tile`]; `P` is at least `pixels`.
// Not inlined: the four instances' frames would otherwise add up in the
// caller's, though only one runs at a time.
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
unsafe fn pass<const B: usize, const P: usize>(
    l: &Layer,
    (input, sc_input): (&Input, Option<&Input>),
    (block0, pixels, total, ow): (usize, usize, usize, usize),
    out: &mut [u8],
) {
    let pass = Pass::<B>::new(l, block0);
    let mut scratch = input.scratch();
    let mut sc_scratch = sc_input.map_or([0; SCRATCH_BYTES], |s| s.scratch());
    for first in (0..total).step_by(pixels.max(1)) {
        let n = pixels.min(total - first);
        let reads = input.reads((first, n, ow), &mut scratch);
        let sc_reads = sc_input.map(|s| s.reads((first, n, ow), &mut sc_scratch));
        // SAFETY: the caller's contract.
        unsafe { tile::<B, P>(l, &pass, (&reads, sc_reads.as_ref()), (first, n), out) };
    }
}

#[target_feature(enable = "avx512f")]
fn load_i32x16(v: &[i32]) -> __m512i {
    let mut a = [0i32; LANES];
    let n = v.len().min(LANES);
    a[..n].copy_from_slice(&v[..n]);
    // SAFETY: reads 64 bytes from a 64-byte array.
    unsafe { _mm512_loadu_si512(a.as_ptr().cast()) }
}

/// The channel blocks of one tile pass: `blocks` split into passes of at
/// most 4, as even as they come (8 = 4 + 4, 7 = 4 + 3, 5 = 3 + 2).
fn passes(blocks: usize) -> impl Iterator<Item = (usize, usize)> {
    let n = blocks.div_ceil(4).max(1);
    (0..n).map(move |i| {
        let from = i * blocks / n;
        (from, (i + 1) * blocks / n - from)
    })
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
fn conv_u8(
    x: &Tensor,
    conv: &PackedConv,
    shortcut: Option<&PackedShortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
    (oh, ow): (usize, usize),
) {
    let g = Geometry::of(x, conv);
    let shortcut = shortcut.map(|s| (s, Geometry::of(&s.input, &s.conv)));
    let layer = Layer { conv, g, shortcut, zp_out, lo: if relu { zp_out } else { -128 } };
    let input = Input::new(as_u8(x.data), x.zero_point, g);
    let sc_input = shortcut.map(|(s, sg)| Input::new(as_u8(s.input.data), s.input.zero_point, sg));
    let blocks = conv.c_out.div_ceil(LANES);
    let widest = passes(blocks).map(|(_, b)| b).max().unwrap_or(1);
    let pixels =
        tile_pixels(widest).min(input.gathered_pixels()).min(sc_input.as_ref().map_or(TILE, |s| s.gathered_pixels()));
    let (inputs, out) = ((&input, sc_input.as_ref()), as_u8_mut(out));
    for (block0, b) in passes(blocks) {
        let at = (block0, pixels, oh * ow, ow);
        // SAFETY: `packed::check` validated every shape and length; the
        // reads are built as `Reads` says, every column; each arm's `P` is
        // at least `pixels` (a pass narrower than the widest computes
        // columns past them, repeats of the last pixel, and stores none).
        unsafe {
            match b {
                1 => pass::<1, 16>(&layer, inputs, at, out),
                2 => pass::<2, 12>(&layer, inputs, at, out),
                3 => pass::<3, 8>(&layer, inputs, at, out),
                _ => pass::<4, 6>(&layer, inputs, at, out),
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
        assert_eq!(super::super::testing::random_convolutions_agree(conv2d), 445);
    }

    #[test]
    fn bad_arguments_are_the_portable_kernels_errors() {
        super::super::testing::bad_arguments_are_refused(conv2d);
    }
}
