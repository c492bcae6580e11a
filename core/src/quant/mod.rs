//! The numeric contract of the int8 network. This text is the specification:
//! the host's reference kernels (`handcount::reference`) are written from it,
//! not from this module's code, and the two must agree bit for bit.
//!
//! # Tensors
//! An activation tensor is int8 with one scale `s > 0` (f32) and one zero
//! point `zp` in `-128..=127` for the whole tensor: `real = s * (q - zp)`.
//! Layout is height, width, channel (channels innermost).
//!
//! # Weights and biases
//! Weights are int8, symmetric, one scale per output channel:
//! `real = s_w[c] * q`, `q` in `-127..=127` (never -128, so `-q` fits).
//! Convolution weights are laid out `[c_out][ky][kx][c_in]`, dense weights
//! `[c_out][c_in]`: the inner loop walks `c_in`, contiguous in both the
//! weights and the channels-innermost input. Batch norm is folded into the
//! weights and bias before quantization. A bias is int32 at scale
//! `s_in * s_w[c]` with zero point 0.
//!
//! # Accumulation
//! `acc[c] = bias[c] + sum over taps of (x - zp_in) * w`, exactly, in i32.
//! Taps that fall in the zero padding of a convolution contribute nothing
//! (they hold the real value 0, i.e. `x = zp_in`). A shipped layer has at most
//! `64 * 3 * 3 = 576` taps per output, so `|acc| < 576 * 255 * 127 + |bias|`
//! and i32 cannot overflow for biases under 2^30, which the parser checks.
//!
//! # Requantization (single rounding)
//! A real multiplier `M = s_in * s_w[c] / s_out` is stored as an i32
//! `m` in `2^30..2^31` and a right shift `n` in `1..=62` with
//! `M = m * 2^-n` (`m = 0` for `M = 0`). Applying it to an i32 `a`:
//!
//! ```text
//! rescale(a) = (a as i64 * m as i64 + 2^(n-1)) >> n      (arithmetic shift)
//! ```
//!
//! one rounding step, half-way cases rounded towards +infinity. (TensorFlow
//! Lite's older path rounds twice, once in a doubling high multiply and once in
//! the shift; one rounding is simpler to state and to make bit-exact.) The
//! int8 output is `clamp(zp_out + rescale(acc), lo, hi)` where `lo..=hi` is
//! `-128..=127`, or `zp_out..=127` when a ReLU follows (fused).
//!
//! # Residual blocks
//! A down block's second convolution and its 1x1 shortcut read different
//! tensors with different scales. The shortcut's accumulator is brought to the
//! second convolution's accumulator scale with its own per-channel multiplier,
//! `acc = acc_conv2 + rescale_sc(acc_shortcut)` (saturating to i32), and
//! `acc` is then requantized with the second convolution's multiplier and a
//! fused ReLU. There is no int8 tensor between the two.
//!
//! # Global average pool
//! `acc[c] = sum over all positions of (x - zp_in)` in i32, requantized with
//! `M = s_in / (s_out * positions)`.
mod requant;

pub use requant::{Requant, requantize};
