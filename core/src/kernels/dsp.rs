//! The ARMv7E-M kernels (Cortex-M4, M7): the portable convolution's
//! blocking, weight rows and output stage, with its patches and dot
//! products on the DSP extension, the way CMSIS-NN's `arm_nn_mat_mult`
//! kernels do it: int8 widened to pairs of int16 and multiplied pairwise by
//! the dual multiply-accumulate `SMLAD`. CMSIS-NN reorders the weights
//! offline so that `SXTB16` (which sign-extends bytes 0 and 2 of a word, or
//! 1 and 3 after a rotation) yields pairs in the activations' order; here
//! the weights stay as the blob has them and the gathered patches are
//! interleaved instead ([`Smlad`]: taps `t0 t2 t1 t3`), so a word of four
//! weights is two `SXTB16`s and serves the four pixels of a block: 16
//! multiply-accumulates take one weight load, two widenings, four `LDRD`s
//! of taps and eight `SMLAD`s (17 instructions with the loop's compare and
//! branch, on the board: firmware/README.md, "The board").
//!
//! Bit-exact with the portable kernels: every product is at most 255 * 128
//! in size, and `SMLAD`'s sum wraps as the portable kernels' wrapping i32
//! sum does (the blob's bias limit keeps the true sum inside i32).
//!
//! Built for `thumbv7em-*` targets (every ARMv7E-M core has the DSP
//! extension): core/build.rs sets `cfg(handcount_dsp)` there, since stable
//! Rust does not expose the unstable `target_feature = "dsp"` to `cfg`.
#![allow(unsafe_code)]

use super::{BLOCK, Conv, InArena, KernelError, MAX_TAPS, Shortcut, Taps, Tensor, conv2d_with};
use crate::quant::Requant;
use core::arch::asm;

/// `(lo(a) - lo(b), hi(a) - hi(b))`, 16-bit lanes, wrapping.
#[inline(always)]
fn ssub16(a: u32, b: u32) -> u32 {
    let r: u32;
    // SAFETY: a register-only instruction of ARMv7E-M (it sets the GE flags,
    // which nothing reads).
    unsafe {
        asm!("ssub16 {r}, {a}, {b}", r = lateout(reg) r, a = in(reg) a, b = in(reg) b, options(pure, nomem, nostack))
    };
    r
}

/// Four i8 bytes `b0 b1 b2 b3` (one little-endian word) as the i16 pairs
/// `(b0, b2)` and `(b1, b3)`: the interleaved order, in two instructions.
#[inline(always)]
fn sxtb16_pairs(word: u32) -> (u32, u32) {
    let (even, odd): (u32, u32);
    // SAFETY: register-only instructions of ARMv7E-M.
    unsafe {
        asm!(
            "sxtb16 {e}, {w}",
            "sxtb16 {o}, {w}, ror #8",
            w = in(reg) word,
            // Written before `w` is read the second time: not `lateout`.
            e = out(reg) even,
            o = lateout(reg) odd,
            options(pure, nomem, nostack, preserves_flags),
        )
    };
    (even, odd)
}

/// The interleaved patches and the dot products on `SMLAD`.
///
/// Layout (the patch buffer seen as one run of `BLOCK * MAX_TAPS` i16):
/// taps go in groups of four, a group's 16 values at `16 * group`, pixel
/// `p`'s four at `16 * group + 4 * p` in the order `t0 t2 t1 t3`. Read as
/// two words, they are the pairs `(t0, t2)` and `(t1, t3)`, which are what
/// `SXTB16` makes of a word of four weights and of its rotation by 8 bits:
/// one group of one pixel is two `SMLAD`s with no repacking, and the inner
/// loop walks the buffer with one pointer (`LDRD` post-indexed).
pub(crate) struct Smlad;

/// Where tap `t` of pixel `p` goes in the interleaved layout.
#[inline(always)]
fn slot(t: usize, p: usize) -> usize {
    const ORDER: [usize; 4] = [0, 2, 1, 3];
    16 * (t / 4) + 4 * p + ORDER[t % 4]
}

impl Smlad {
    /// One pixel's taps placed one at a time: the general path (padding, and
    /// layers whose kernel rows are not whole words of taps, such as the
    /// 3-channel stem). Padding holds the real value 0.
    #[inline(always)]
    fn gather_placed(conv: &Conv, x: &Tensor, (oy, ox): (usize, usize), p: usize, flat: &mut [i16]) {
        let (k, c_in, pad) = (conv.k, x.c, conv.k / 2);
        let zp = x.zero_point as i16;
        for ky in 0..k {
            let iy = (oy * conv.stride + ky) as isize - pad as isize;
            for kx in 0..k {
                let ix = (ox * conv.stride + kx) as isize - pad as isize;
                let t0 = (ky * k + kx) * c_in;
                let inside = iy >= 0 && ix >= 0 && (iy as usize) < x.h && (ix as usize) < x.w;
                let src = if inside { x.data.get((iy as usize * x.w + ix as usize) * c_in..) } else { None };
                for c in 0..c_in {
                    let v = src.and_then(|s| s.get(c)).map_or(0, |&v| v as i16 - zp);
                    if let Some(d) = flat.get_mut(slot(t0 + c, p)) {
                        *d = v;
                    }
                }
            }
        }
    }
}

impl Taps for Smlad {
    #[inline(always)]
    fn gather_block(
        conv: &Conv,
        x: &Tensor,
        oy: usize,
        (ox0, ow): (usize, usize),
        (taps, padded): (usize, usize),
        patches: &mut [[i16; MAX_TAPS]; BLOCK],
    ) {
        let (k, c_in, pad) = (conv.k, x.c, conv.k / 2);
        let run = k * c_in;
        let zp = (x.zero_point as i16 as u16 as u32) * 0x0001_0001;
        let flat = patches.as_flattened_mut();
        for p in 0..BLOCK {
            let ox = (ox0 + p).min(ow - 1);
            let ix0 = (ox * conv.stride) as isize - pad as isize;
            let iy0 = (oy * conv.stride) as isize - pad as isize;
            // Inside the input with whole words of taps per kernel row: each
            // row's taps straight from the input, four at a time.
            let inside = iy0 >= 0 && iy0 as usize + k <= x.h && ix0 >= 0 && ix0 as usize + k <= x.w;
            if !inside {
                Self::gather_placed(conv, x, (oy, ox), p, flat);
                continue;
            }
            if !run.is_multiple_of(4) {
                // Inside, but kernel rows that are not whole words of taps
                // (the 3-channel stem's 9): each row's run straight in, a
                // value at a time.
                let zp = x.zero_point as i16;
                for ky in 0..k {
                    let at = ((iy0 as usize + ky) * x.w + ix0 as usize) * c_in;
                    let Some(src) = x.data.get(at..at + run) else { continue };
                    for (j, &v) in src.iter().enumerate() {
                        if let Some(d) = flat.get_mut(slot(ky * run + j, p)) {
                            *d = v as i16 - zp;
                        }
                    }
                }
                continue;
            }
            for ky in 0..k {
                let at = ((iy0 as usize + ky) * x.w + ix0 as usize) * c_in;
                let Some(src) = x.data.get(at..at + run) else { continue };
                for (j, word) in src.chunks_exact(4).enumerate() {
                    let word = u32::from_le_bytes([word[0] as u8, word[1] as u8, word[2] as u8, word[3] as u8]);
                    let (even, odd) = sxtb16_pairs(word);
                    let g = (ky * run) / 4 + j;
                    let d = 16 * g + 4 * p;
                    if let Some(d) = flat.get_mut(d..d + 4) {
                        let (even, odd) = (ssub16(even, zp), ssub16(odd, zp));
                        d.copy_from_slice(&[even as i16, (even >> 16) as i16, odd as i16, (odd >> 16) as i16]);
                    }
                }
            }
        }
        // The tail of the last group and the padded groups: zero.
        for t in taps..padded {
            for p in 0..BLOCK {
                if let Some(d) = flat.get_mut(slot(t, p)) {
                    *d = 0;
                }
            }
        }
    }

    #[inline(always)]
    fn dot4(patches: &[[i16; MAX_TAPS]; BLOCK], from: usize, w: &[u8]) -> [i32; BLOCK] {
        let flat = patches.as_flattened();
        let n = w.len().min(MAX_TAPS.saturating_sub(from));
        let (first, whole) = (from.div_ceil(4), (from + n) / 4);
        let mut s = [0i32; BLOCK];
        // Taps before the first whole group and after the last (a row's
        // tail when the weights end before the padding): one at a time.
        let mut single = |t: usize| {
            let wt = w[t - from] as i8 as i32;
            for (p, s) in s.iter_mut().enumerate() {
                *s = s.wrapping_add(flat[slot(t, p)] as i32 * wt);
            }
        };
        for t in from..(4 * first).min(from + n) {
            single(t);
        }
        for t in (4 * whole).max(from)..from + n {
            single(t);
        }
        if whole > first {
            let [mut s0, mut s1, mut s2, mut s3] = s;
            // SAFETY: reads groups `first..whole` of the buffer (16 i16 each,
            // inside `BLOCK * MAX_TAPS` since `4 * whole <= MAX_TAPS`) and
            // the weights of taps `4 * first..4 * whole`, inside `w`; the
            // buffer is 4-byte aligned (`[[i16; _]; _]` at a group's start:
            // 32-byte steps from its base) for LDRD, and unaligned word
            // loads of the weights are allowed on ARMv7E-M.
            unsafe {
                asm!(
                    "2:",
                    "ldr {w}, [{wp}], #4",
                    "sxtb16 {o}, {w}, ror #8",
                    "sxtb16 {w}, {w}",
                    "ldrd {t0}, {t1}, [{ap}], #8",
                    "smlad {s0}, {t0}, {w}, {s0}",
                    "smlad {s0}, {t1}, {o}, {s0}",
                    "ldrd {t0}, {t1}, [{ap}], #8",
                    "smlad {s1}, {t0}, {w}, {s1}",
                    "smlad {s1}, {t1}, {o}, {s1}",
                    "ldrd {t0}, {t1}, [{ap}], #8",
                    "smlad {s2}, {t0}, {w}, {s2}",
                    "smlad {s2}, {t1}, {o}, {s2}",
                    "ldrd {t0}, {t1}, [{ap}], #8",
                    "smlad {s3}, {t0}, {w}, {s3}",
                    "smlad {s3}, {t1}, {o}, {s3}",
                    "cmp {wp}, {end}",
                    "bne 2b",
                    wp = inout(reg) w.as_ptr().add(4 * first - from) => _,
                    end = in(reg) w.as_ptr().add(4 * whole - from),
                    ap = inout(reg) flat.as_ptr().add(16 * first) => _,
                    s0 = inout(reg) s0,
                    s1 = inout(reg) s1,
                    s2 = inout(reg) s2,
                    s3 = inout(reg) s3,
                    w = out(reg) _,
                    o = out(reg) _,
                    t0 = out(reg) _,
                    t1 = out(reg) _,
                    options(nostack, readonly),
                )
            };
            s = [s0, s1, s2, s3];
        }
        s
    }
}

/// [`super::conv2d_in`] on the DSP extension: the same arguments, checks
/// and bytes.
pub fn conv2d_in(
    mem: &mut InArena,
    x: &Tensor,
    conv: &Conv,
    shortcut: Option<&Shortcut>,
    zp_out: i32,
    relu: bool,
) -> Result<(), KernelError> {
    conv2d_with::<Smlad, _>(x, conv, shortcut, zp_out, relu, mem, false)
}

/// One convolution that [`agree_with_portable`] found the two kernel sets
/// disagree on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Disagreement {
    pub c_in: usize,
    pub c_out: usize,
    pub k: usize,
    pub stride: usize,
    pub side: usize,
    pub shortcut: bool,
    /// The weights stored packed (the portable kernels' row-chunk path).
    pub packed: bool,
}

/// Pseudo-random convolutions (every shape the network uses and awkward
/// ones: 3, 5 and 17 input channels, one pixel, shortcuts, packed weights)
/// through [`conv2d_in`] and the portable [`super::conv2d_in`]: the number of
/// cases, all of which gave the same bytes, or the first that did not. What
/// the board image's `kernels-agree` runs, on the board (tests/tests/board.rs).
pub fn agree_with_portable() -> Result<usize, Disagreement> {
    use super::packed;
    use super::rand::Rand;
    const BYTES: usize = 16 * 16 * 48;
    const C_OUT: usize = 48;
    let mut r = Rand(0x2545_f491);
    let mut cases = 0;
    for &(c_in, c_out) in &[(3, 16), (16, 24), (24, 24), (24, 48), (48, 48), (5, 8), (17, 4), (1, 3)] {
        for &(k, stride) in &[(3, 1), (3, 2), (1, 1), (1, 2)] {
            for &side in &[1, 3, 8, 16] {
                for (shortcut, packed_weights) in [(false, false), (true, false), (false, true), (true, true)] {
                    let x_data: [i8; BYTES] = r.i8s();
                    let sc_data: [i8; BYTES] = r.i8s();
                    let w: [u8; 9 * 48 * C_OUT] = r.weights();
                    let bias: [i32; C_OUT] = core::array::from_fn(|_| (r.next() as i32) >> 12);
                    let bias_sc: [i32; C_OUT] = core::array::from_fn(|_| (r.next() as i32) >> 12);
                    let high = r.next().is_multiple_of(2);
                    let rq: [Requant; C_OUT] = core::array::from_fn(|_| r.requant(high));
                    let to_main: [Requant; C_OUT] = core::array::from_fn(|_| r.requant(false));
                    let x = Tensor {
                        data: &x_data[..side * side * c_in],
                        h: side,
                        w: side,
                        c: c_in,
                        zero_point: r.zero_point(),
                    };
                    let sc_c = 24;
                    let sc_x = Tensor {
                        data: &sc_data[..side * side * sc_c],
                        h: side,
                        w: side,
                        c: sc_c,
                        zero_point: r.zero_point(),
                    };
                    let mut pw = [0u8; packed::packed_len(3, 48, C_OUT)];
                    let mut pw_sc = [0u8; packed::packed_len(1, 24, C_OUT)];
                    let (weights, weights_sc) = if packed_weights {
                        let _ = packed::pack(&w, (k, c_in, c_out), &mut pw);
                        let _ = packed::pack(&w, (1, sc_c, c_out), &mut pw_sc);
                        (&pw[..], &pw_sc[..])
                    } else {
                        (&w[..], &w[..])
                    };
                    let conv = Conv { k, stride, c_out, weights, packed: packed_weights, bias: &bias, requant: &rq };
                    let sc_conv = Conv {
                        k: 1,
                        stride,
                        c_out,
                        weights: weights_sc,
                        packed: packed_weights,
                        bias: &bias_sc,
                        requant: &rq,
                    };
                    let sc = Shortcut { input: sc_x, conv: sc_conv, to_main: &to_main };
                    let (zp_out, relu) = (r.zero_point(), r.next().is_multiple_of(2));
                    let n = conv.out_side(side) * conv.out_side(side) * c_out;
                    // Both kernel sets as the inference runs them: the tensors
                    // in one buffer (inputs, then the output).
                    let run = |dsp: bool| {
                        let mut buf = [0i8; 3 * BYTES];
                        buf[..BYTES].copy_from_slice(&x_data);
                        buf[BYTES..2 * BYTES].copy_from_slice(&sc_data);
                        let mut mem = InArena {
                            buf: &mut buf,
                            input: 0..side * side * c_in,
                            shortcut_input: BYTES..BYTES + side * side * sc_c,
                            out: 2 * BYTES..2 * BYTES + n,
                        };
                        let sc = shortcut.then_some(&sc);
                        let r = if dsp {
                            conv2d_in(&mut mem, &x, &conv, sc, zp_out, relu)
                        } else {
                            super::conv2d_in(&mut mem, &x, &conv, sc, zp_out, relu)
                        };
                        (r, buf)
                    };
                    let ((a, want), (b, got)) = (run(false), run(true));
                    if a != b || want[2 * BYTES..2 * BYTES + n] != got[2 * BYTES..2 * BYTES + n] {
                        return Err(Disagreement { c_in, c_out, k, stride, side, shortcut, packed: packed_weights });
                    }
                    cases += 1;
                }
            }
        }
    }
    Ok(cases)
}
