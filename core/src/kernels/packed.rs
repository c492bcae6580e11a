//! The weight layout of the x86 SIMD kernels ([`super::avx2`],
//! [`super::avx512`]), made once by the plan ([`crate::forward::Plan`]) and
//! read by both.
//!
//! Both kernels keep tensors in "u8 form" (each byte `u = q + 128`, the i8
//! value with its top bit flipped, [`to_u8_form`]) and multiply u8 activations
//! by i8 weights. With the tensor's zero point `zp`,
//! `sum (q - zp) * w = sum u * w - (zp + 128) * sum w`; the second term is
//! folded into each output channel's starting accumulator ([`pack`]'s
//! `init`), and padding taps hold `u = zp + 128`, which then contributes
//! nothing, as the contract's padding (the real value 0) must.
//!
//! Layout of one convolution: output channels in blocks of [`LANES`] (16),
//! and per block its patch (`[ky][kx][c_in]`, the blob's order) in groups of
//! 4 taps, each group `[lane][4]`: 64 bytes, one AVX-512 register, all 16
//! channels' weights for 4 taps. Taps past the patch and lanes past `c_out`
//! hold zero. So a block is `ceil(k * k * c_in / 4) * 64` bytes.

use super::{KernelError, MAX_CHANNELS, Tensor};
use crate::quant::Requant;

/// Output channels per block (i32 lanes of one AVX-512 register).
pub const LANES: usize = 16;
/// Bytes of one 4-tap group of a block.
pub const GROUP: usize = 4 * LANES;

/// Flip every byte between i8 form (`q`) and u8 form (`q + 128`); its own
/// inverse.
pub fn to_u8_form(bytes: &mut [i8]) {
    for b in bytes {
        *b ^= i8::MIN;
    }
}

/// 4-tap groups of a patch of `taps` values.
pub const fn groups(taps: usize) -> usize {
    taps.div_ceil(4)
}

/// Bytes a `k x k` convolution from `c_in` to `c_out` channels takes packed.
pub const fn packed_len(k: usize, c_in: usize, c_out: usize) -> usize {
    c_out.div_ceil(LANES) * groups(k * k * c_in) * GROUP
}

/// Where weight `t` of output channel `co`'s patch of `taps` lies packed.
#[inline(always)]
pub const fn weight_at(taps: usize, co: usize, t: usize) -> usize {
    (co / LANES) * groups(taps) * GROUP + (t / 4) * GROUP + (co % LANES) * 4 + t % 4
}

/// Whether every place of the layout past `c_out` channels or `taps` taps
/// holds zero (what [`pack`] writes; a blob stored packed must, so that the
/// SIMD kernels, which read those places, and the portable ones, which do
/// not, agree).
pub fn padding_is_zero(packed: &[u8], taps: usize, c_out: usize) -> bool {
    let blocks = c_out.div_ceil(LANES);
    packed.len() == blocks * groups(taps) * GROUP
        && packed.chunks_exact(GROUP).enumerate().all(|(i, group)| {
            let (block, g) = (i / groups(taps), i % groups(taps));
            group.chunks_exact(4).enumerate().all(|(lane, w)| {
                let co = block * LANES + lane;
                w.iter().enumerate().all(|(j, &b)| b == 0 || (co < c_out && 4 * g + j < taps))
            })
        })
}

/// Weights `from..from + out.len()` (`from` a multiple of 4) of output
/// channel `co`'s patch of `taps` in a packed convolution, in the blob's
/// order, into `out`. Places past the patch's last group are left as they
/// are (the portable kernel's patches are zero there); places past `taps` in
/// the last group hold the layout's padding. The portable kernels read a
/// packed blob so.
#[inline(always)]
pub fn unpack_taps(packed: &[u8], taps: usize, co: usize, from: usize, out: &mut [u8]) {
    let block = &packed[(co / LANES) * groups(taps) * GROUP..][..groups(taps) * GROUP];
    let lane = (co % LANES) * 4;
    for (dst, group) in out.chunks_exact_mut(4).zip(block.chunks_exact(GROUP).skip(from / 4)) {
        dst.copy_from_slice(&group[lane..lane + 4]);
    }
}

/// A convolution with its weights packed: the SIMD kernels' [`super::Conv`].
#[derive(Clone, Copy, Debug)]
pub struct PackedConv<'a> {
    pub k: usize,
    pub stride: usize,
    pub c_in: usize,
    pub c_out: usize,
    /// [`packed_len`] bytes in the layout above.
    pub weights: &'a [u8],
    /// Per output channel: `bias - (zp_in + 128) * sum w` (see the module text).
    pub init: &'a [i32],
    pub requant: &'a [Requant],
}

/// A fused shortcut of the packed kernels (see [`super::Shortcut`]).
#[derive(Clone, Copy, Debug)]
pub struct PackedShortcut<'a> {
    /// In u8 form.
    pub input: Tensor<'a>,
    pub conv: PackedConv<'a>,
    /// Per output channel: shortcut accumulator scale -> main accumulator scale.
    pub to_main: &'a [Requant],
}

impl PackedConv<'_> {
    /// Output side for an input side `s` ("same" padding `k / 2`).
    pub fn out_side(&self, s: usize) -> usize {
        super::out_side(s, self.k, self.stride)
    }

    fn check(&self, x: &Tensor) -> Result<(), KernelError> {
        x.check()?;
        if !matches!(self.k, 1 | 3)
            || self.stride == 0
            || self.c_out == 0
            || self.c_out > MAX_CHANNELS
            || self.c_in != x.c
        {
            return Err(KernelError::BadShape);
        }
        if self.weights.len() < packed_len(self.k, self.c_in, self.c_out)
            || self.init.len() < self.c_out
            || self.requant.len() < self.c_out
        {
            return Err(KernelError::BufferTooSmall);
        }
        Ok(())
    }
}

/// Check every argument of a packed convolution (and its fused shortcut);
/// returns the output side `(oh, ow)`. The SIMD kernels run only after this.
pub fn check(
    x: &Tensor,
    conv: &PackedConv,
    shortcut: Option<&PackedShortcut>,
    zp_out: i32,
    out: &[i8],
) -> Result<(usize, usize), KernelError> {
    conv.check(x)?;
    if !(-128..=127).contains(&zp_out) {
        return Err(KernelError::BadZeroPoint);
    }
    let (oh, ow) = (conv.out_side(x.h), conv.out_side(x.w));
    if let Some(s) = shortcut {
        s.conv.check(&s.input)?;
    }
    let sc =
        shortcut.map(|s| (s.conv.c_out, (s.conv.out_side(s.input.h), s.conv.out_side(s.input.w)), s.to_main.len()));
    super::check_fit(conv.c_out, (oh, ow), sc, out.len())?;
    Ok((oh, ow))
}

/// Pack the blob's weights `[c_out][k][k][c_in]` of one convolution into
/// `packed` ([`packed_len`] bytes, the layout above).
pub fn pack(weights: &[u8], (k, c_in, c_out): (usize, usize, usize), packed: &mut [u8]) -> Result<(), KernelError> {
    let taps = k * k * c_in;
    let len = packed_len(k, c_in, c_out);
    if c_out == 0 || taps == 0 {
        return Err(KernelError::BadShape);
    }
    if weights.len() < taps * c_out || packed.len() < len {
        return Err(KernelError::BufferTooSmall);
    }
    let block_len = groups(taps) * GROUP;
    packed[..len].fill(0);
    for (co, row) in weights.chunks_exact(taps).take(c_out).enumerate() {
        let dst = &mut packed[(co / LANES) * block_len..][..block_len];
        let lane = co % LANES;
        for (t, &w) in row.iter().enumerate() {
            dst[weight_at(taps, lane, t)] = w;
        }
    }
    Ok(())
}

/// Each output channel's starting accumulator for tensors in u8 form, in
/// place: `values` holds the biases of its channels and becomes
/// `bias[c] - (zp_in + 128) * sum w[c]` over the `taps` weights of channel
/// `c` (bytes read as i8; in blob order, or packed when `is_packed`).
pub fn start_values(
    weights: &[u8],
    is_packed: bool,
    taps: usize,
    zp_in: i32,
    values: &mut [i32],
) -> Result<(), KernelError> {
    if taps == 0 {
        return Err(KernelError::BadShape);
    }
    let need = if is_packed { packed_len(1, taps, values.len()) } else { taps * values.len() };
    if weights.len() < need {
        return Err(KernelError::BufferTooSmall);
    }
    for (co, v) in values.iter_mut().enumerate() {
        let sum: i32 = if is_packed {
            (0..taps).map(|t| weights[weight_at(taps, co, t)] as i8 as i32).sum()
        } else {
            weights[co * taps..][..taps].iter().map(|&w| w as i8 as i32).sum()
        };
        // Wrapping, like the accumulators: exact whenever the true sum fits.
        *v = v.wrapping_sub((zp_in + 128).wrapping_mul(sum));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_weight_lands_at_its_block_group_lane_and_tap() {
        // 3x3 over 3 channels (27 taps, 7 groups), 17 outputs: two blocks.
        let (k, c_in, c_out) = (3, 3, 17);
        let w: [u8; 27 * 17] = core::array::from_fn(|i| (i % 127) as u8);
        let mut packed = [0xffu8; packed_len(3, 3, 17)];
        let mut init = [10i32; 17]; // the biases, made starting values in place
        pack(&w, (k, c_in, c_out), &mut packed).unwrap();
        start_values(&w, false, 27, -3, &mut init).unwrap();
        let mut from_packed = [10i32; 17];
        start_values(&packed, true, 27, -3, &mut from_packed).unwrap();
        assert_eq!(from_packed, init);
        assert!(padding_is_zero(&packed, 27, 17));
        let mut row = [0xffu8; 32];
        unpack_taps(&packed, 27, 16, 0, &mut row);
        assert_eq!(row[..27], w[16 * 27..][..27]);
        assert_eq!(row[27..], [0, 0xff, 0xff, 0xff, 0xff]); // padding, then past the last group
        unpack_taps(&packed, 27, 16, 8, &mut row[..8]);
        assert_eq!(row[..8], w[16 * 27 + 8..][..8]);
        assert_eq!(packed.len(), 2 * 7 * 64);
        for co in 0..c_out {
            for t in 0..27 {
                let at = (co / 16) * 7 * 64 + (t / 4) * 64 + (co % 16) * 4 + t % 4;
                assert_eq!(packed[at], w[co * 27 + t]);
            }
            let sum: i32 = w[co * 27..][..27].iter().map(|&w| w as i8 as i32).sum();
            assert_eq!(init[co], 10 - 125 * sum);
        }
        // Tap 27 (past the patch) and lane 1 of the second block (past c_out) are zero.
        assert_eq!(packed[6 * 64 + 3], 0);
        assert!(packed[7 * 64..].chunks(4).skip(1).step_by(16).all(|g| g == [0; 4]));
        assert_eq!(pack(&w, (k, c_in, c_out), &mut packed[..100]), Err(KernelError::BufferTooSmall));
        assert_eq!(start_values(&w, false, 28, 0, &mut init), Err(KernelError::BufferTooSmall));
        let mut stray = packed;
        stray[6 * 64 + 3] = 1; // tap 27 of channel 0
        assert!(!padding_is_zero(&stray, 27, 17));
        stray = packed;
        stray[7 * 64 + 4] = 1; // channel 17, past c_out
        assert!(!padding_is_zero(&stray, 27, 17));
        assert!(!padding_is_zero(&packed[..64], 27, 17));
    }
}

#[cfg(target_arch = "x86_64")]
/// One convolution's geometry as the SIMD kernels' accumulation loops see it.
#[derive(Clone, Copy)]
pub(crate) struct Geometry {
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub h: usize,
    pub w: usize,
    pub c_in: usize,
    /// Patch length rounded up to whole 4-byte groups.
    pub taps: usize,
}

#[cfg(target_arch = "x86_64")]
impl Geometry {
    pub fn of(x: &Tensor, conv: &PackedConv) -> Geometry {
        let taps = conv.k * conv.k * x.c;
        Geometry { k: conv.k, stride: conv.stride, pad: conv.k / 2, h: x.h, w: x.w, c_in: x.c, taps: groups(taps) * 4 }
    }

    /// Bytes of one packed block of 16 output channels.
    pub fn block_len(&self) -> usize {
        (self.taps / 4) * GROUP
    }

    /// Whether the kernel window of output pixel (`oy`, `ox`) lies inside
    /// the input and its groups can be read from the tensor directly.
    pub fn direct(&self, oy: usize, ox: usize) -> bool {
        self.c_in.is_multiple_of(4) && self.direct_rows(oy, ox)
    }

    /// The first byte of output pixel (`oy`, `ox`)'s kernel window, for a
    /// window inside the input ([`Geometry::direct_rows`]).
    pub fn window_start(&self, oy: usize, ox: usize) -> usize {
        ((oy * self.stride - self.pad) * self.w + ox * self.stride - self.pad) * self.c_in
    }

    /// Whether the kernel window of output pixel (`oy`, `ox`) lies inside
    /// the input (whatever `c_in`).
    pub fn direct_rows(&self, oy: usize, ox: usize) -> bool {
        let inside = |o: usize, n: usize| o * self.stride >= self.pad && o * self.stride - self.pad + self.k <= n;
        inside(oy, self.h) && inside(ox, self.w)
    }

    /// Each direct pixel's first byte (`bases`, for the pixels `xs` of row
    /// `oy`) and each tap's offset from it (`offsets[..k * k]`).
    pub fn direct_offsets(&self, oy: usize, xs: &[usize], bases: &mut [usize], offsets: &mut [usize; 9]) {
        for (b, &ox) in bases.iter_mut().zip(xs) {
            *b = self.window_start(oy, ox);
        }
        for ky in 0..self.k {
            for kx in 0..self.k {
                offsets[ky * self.k + kx] = (ky * self.w + kx) * self.c_in;
            }
        }
    }
}

/// Copy the patch of output pixel (`oy`, `ox`) into `dst` as `[tap][c_in]`,
/// padding taps holding `zp + 128` (u8 form).
#[cfg(target_arch = "x86_64")]
pub(crate) fn gather(bytes: &[u8], g: &Geometry, zp: i32, oy: usize, ox: usize, dst: &mut [u8]) {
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

/// Where an accumulation reads a group of pixels: the bytes, each pixel's
/// first byte, each tap's offset from it, and 4-byte groups per tap.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Source<'a, 'b> {
    pub bytes: &'a [u8],
    pub bases: &'b [usize],
    pub offsets: &'b [usize],
    pub groups_per_tap: usize,
}

#[cfg(target_arch = "x86_64")]
impl Source<'_, '_> {
    /// Every read of `P` pixels' groups and of `packed` (one 64-byte group
    /// per tap group) is in bounds.
    pub fn in_bounds<const P: usize>(&self, packed: &[u8]) -> bool {
        let g = self.groups_per_tap;
        let last = self.offsets.last().copied().unwrap_or(0) + 4 * g;
        self.bases.len() == P
            && self.bases.iter().all(|&b| b + last <= self.bytes.len())
            && self.offsets.windows(2).all(|o| o[0] <= o[1])
            && self.offsets.len() * g * GROUP <= packed.len()
    }
}

#[cfg(target_arch = "x86_64")]
impl Geometry {
    /// The output pixels of row `oy` (of `ow`) in runs of at most `P` that
    /// are read the same way (border, inside, border): each run's pixels
    /// and their number.
    pub fn runs<const P: usize>(&self, oy: usize, ow: usize) -> impl Iterator<Item = ([usize; P], usize)> + '_ {
        let mut ox = 0;
        core::iter::from_fn(move || {
            if ox >= ow {
                return None;
            }
            let direct = self.direct(oy, ox);
            let mut xs = [0usize; P];
            let mut n = 0;
            while n < P && ox < ow && self.direct(oy, ox) == direct {
                xs[n] = ox;
                n += 1;
                ox += 1;
            }
            Some((xs, n))
        })
    }

    /// Where the accumulation reads the pixels `xs` of row `oy`: straight
    /// from the tensor `bytes` when every window is inside it, else from
    /// their patches gathered into `patches` (one contiguous run of groups
    /// each). `bases` and `offsets` hold what the source points at.
    pub fn source<'a, 'b>(
        &self,
        (bytes, zp): (&'a [u8], i32),
        (oy, xs): (usize, &[usize]),
        patches: &'a mut [u8],
        bases: &'b mut [usize],
        offsets: &'b mut [usize; 9],
    ) -> Source<'a, 'b> {
        let n = xs.len().min(bases.len());
        if xs.iter().all(|&ox| self.direct(oy, ox)) {
            self.direct_offsets(oy, &xs[..n], bases, offsets);
            let taps = self.k * self.k;
            return Source { bytes, bases: &bases[..n], offsets: &offsets[..taps], groups_per_tap: self.c_in / 4 };
        }
        for (j, &ox) in xs.iter().take(n).enumerate() {
            gather(bytes, self, zp, oy, ox, &mut patches[j * self.taps..(j + 1) * self.taps]);
            bases[j] = j * self.taps;
        }
        offsets[0] = 0;
        Source { bytes: patches, bases: &bases[..n], offsets: &offsets[..1], groups_per_tap: self.taps / 4 }
    }
}

#[cfg(target_arch = "x86_64")]
/// `v` reinterpreted as bytes.
pub(crate) fn as_u8(x: &[i8]) -> &[u8] {
    // SAFETY: i8 and u8 have the same size, alignment and validity.
    #[allow(unsafe_code)]
    unsafe {
        core::slice::from_raw_parts(x.as_ptr().cast(), x.len())
    }
}

#[cfg(target_arch = "x86_64")]
/// `v` reinterpreted as bytes, writable.
pub(crate) fn as_u8_mut(x: &mut [i8]) -> &mut [u8] {
    // SAFETY: i8 and u8 have the same size, alignment and validity.
    #[allow(unsafe_code)]
    unsafe {
        core::slice::from_raw_parts_mut(x.as_mut_ptr().cast(), x.len())
    }
}
