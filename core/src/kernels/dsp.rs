//! The ARMv7E-M kernels (Cortex-M4, M7): the portable convolution's gather,
//! blocking and output stage, with its dot products on the DSP extension's
//! dual 16-bit multiply-accumulate, as CMSIS-NN's `arm_nn_mat_mult` kernels
//! do it: four weights are loaded as one word and sign-extended into two
//! pairs of i16 (`SXTB16`, `PKHBT`/`PKHTB`), each pair multiplied with a
//! pixel's two i16 taps and both products added to the accumulator by one
//! `SMLAD`. A weight word serves the four pixels of a block, so 16
//! multiply-accumulates take one weight load, four widening instructions,
//! eight activation loads and eight `SMLAD`s.
//!
//! Bit-exact with the portable kernels: every product is at most 255 * 128
//! in size, and `SMLAD`'s sum wraps as the portable kernels' wrapping i32
//! sum does (the blob's bias limit keeps the true sum inside i32).
//!
//! Built for `thumbv7em-*` targets (every ARMv7E-M core has the DSP
//! extension): core/build.rs sets `cfg(handcount_dsp)` there, since stable
//! Rust does not expose the unstable `target_feature = "dsp"` to `cfg`.
#![allow(unsafe_code)]

use super::{BLOCK, Conv, Dot4, KernelError, MAX_TAPS, Shortcut, Tensor, conv2d_with};
use core::arch::asm;

/// `acc + lo(a) * lo(b) + hi(a) * hi(b)`, the halves signed 16-bit, the sum
/// wrapping.
#[inline(always)]
fn smlad(a: u32, b: u32, acc: i32) -> i32 {
    let r: i32;
    // SAFETY: a register-only instruction of ARMv7E-M (it may set the sticky
    // Q flag, which nothing reads).
    unsafe {
        asm!("smlad {r}, {a}, {b}, {c}", r = lateout(reg) r, a = in(reg) a, b = in(reg) b, c = in(reg) acc, options(pure, nomem, nostack))
    };
    r
}

/// Four i8 weights `w0 w1 w2 w3` (one little-endian word) as the i16 pairs
/// `(w0, w1)` and `(w2, w3)`, low half first: the order of two pixel taps
/// read as one word.
#[inline(always)]
fn widen(word: u32) -> (u32, u32) {
    let (lo, hi): (u32, u32);
    // SAFETY: register-only instructions of ARMv7E-M.
    unsafe {
        asm!(
            "sxtb16 {e}, {w}",
            "sxtb16 {o}, {w}, ror #8",
            "pkhbt {lo}, {e}, {o}, lsl #16",
            "pkhtb {hi}, {o}, {e}, asr #16",
            w = in(reg) word,
            e = out(reg) _,
            o = out(reg) _,
            lo = lateout(reg) lo,
            hi = lateout(reg) hi,
            options(pure, nomem, nostack, preserves_flags),
        )
    };
    (lo, hi)
}

/// The dot products on `SMLAD`.
pub(crate) struct Smlad;

/// Bytes from one pixel's patch to the next in the portable convolution's
/// patch buffer (`[[i16; MAX_TAPS]; BLOCK]`): the fixed offsets the inner
/// loop reads the other pixels at.
const PATCH_STRIDE: usize = 2 * MAX_TAPS;

impl Dot4 for Smlad {
    #[inline(always)]
    fn dot4(a: [&[i16]; BLOCK], w: &[u8]) -> [i32; BLOCK] {
        let n = a.iter().fold(w.len(), |n, a| n.min(a.len()));
        let whole = n - n % 4;
        let mut s = [0i32; BLOCK];
        let at = |p: usize| a[p].as_ptr() as usize;
        let strided =
            at(1) == at(0) + PATCH_STRIDE && at(2) == at(0) + 2 * PATCH_STRIDE && at(3) == at(2) + PATCH_STRIDE;
        if strided && whole > 0 {
            let [mut s0, mut s1, mut s2, mut s3] = s;
            // Per four taps: one weight word widened to two i16 pairs, and for
            // each pixel two words of taps, each into an `SMLAD`.
            // SAFETY: reads taps `0..whole` of the four patches (at `a0`,
            // `a0 + PATCH_STRIDE`, `a2`, `a2 + PATCH_STRIDE`, as checked above)
            // and weights `0..whole`, all within `n`; unaligned word loads are
            // allowed on ARMv7E-M.
            unsafe {
                asm!(
                    "2:",
                    "ldr {w}, [{wp}], #4",
                    "sxtb16 {e}, {w}",
                    "sxtb16 {o}, {w}, ror #8",
                    "pkhbt {w}, {e}, {o}, lsl #16",
                    "pkhtb {e}, {o}, {e}, asr #16",
                    "ldr {o}, [{a0}]",
                    "smlad {s0}, {o}, {w}, {s0}",
                    "ldr {o}, [{a0}, #4]",
                    "smlad {s0}, {o}, {e}, {s0}",
                    "ldr {o}, [{a0}, #{stride}]",
                    "smlad {s1}, {o}, {w}, {s1}",
                    "ldr {o}, [{a0}, #{stride} + 4]",
                    "smlad {s1}, {o}, {e}, {s1}",
                    "ldr {o}, [{a2}]",
                    "smlad {s2}, {o}, {w}, {s2}",
                    "ldr {o}, [{a2}, #4]",
                    "smlad {s2}, {o}, {e}, {s2}",
                    "ldr {o}, [{a2}, #{stride}]",
                    "smlad {s3}, {o}, {w}, {s3}",
                    "ldr {o}, [{a2}, #{stride} + 4]",
                    "smlad {s3}, {o}, {e}, {s3}",
                    "adds {a0}, #8",
                    "adds {a2}, #8",
                    "cmp {wp}, {end}",
                    "bne 2b",
                    wp = inout(reg) w.as_ptr() => _,
                    end = in(reg) w.as_ptr().add(whole),
                    a0 = inout(reg) a[0].as_ptr() => _,
                    a2 = inout(reg) a[2].as_ptr() => _,
                    s0 = inout(reg) s0,
                    s1 = inout(reg) s1,
                    s2 = inout(reg) s2,
                    s3 = inout(reg) s3,
                    w = out(reg) _,
                    e = out(reg) _,
                    o = out(reg) _,
                    stride = const PATCH_STRIDE,
                    options(nostack, readonly),
                )
            };
            s = [s0, s1, s2, s3];
        } else {
            for i in (0..whole).step_by(4) {
                // SAFETY: `i + 4 <= whole <= n`, which every slice holds.
                let (w01, w23) = widen(unsafe { core::ptr::read_unaligned(w.as_ptr().add(i).cast::<u32>()) });
                for (s, a) in s.iter_mut().zip(a) {
                    // SAFETY: as above, taps `i..i + 4` of this pixel.
                    let (a01, a23) = unsafe {
                        let p = a.as_ptr().add(i);
                        (core::ptr::read_unaligned(p.cast::<u32>()), core::ptr::read_unaligned(p.add(2).cast::<u32>()))
                    };
                    *s = smlad(a23, w23, smlad(a01, w01, *s));
                }
            }
        }
        for i in whole..n {
            let w = w[i] as i8 as i32;
            for (s, a) in s.iter_mut().zip(a) {
                *s = s.wrapping_add(a[i] as i32 * w);
            }
        }
        s
    }
}

/// [`super::conv2d`] on the DSP extension: the same arguments, checks and bytes.
pub fn conv2d(
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
    out: &mut [i8],
) -> Result<(), KernelError> {
    conv2d_with::<Smlad>(x, conv, shortcut, zp_out, relu, out)
}
