//! The numeric contract of the int8 network. This text is the specification:
//! the host's reference kernels (`handcount::quantize::reference`) are written
//! from it, not from this module's code, and the two must agree bit for bit.
//! So must the core's kernel sets with each other (the portable ones,
//! `kernels::avx2` and `kernels::avx512`): every sum below is exact, so the order in which a
//! kernel adds its products cannot change a result.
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
//!
//! # Flatten
//! The spatial head's map read as one vector, with no arithmetic: element
//! `(y * side + x) * c + ch` is the map's value at row `y`, column `x`,
//! channel `ch` (the layout above), at the map's scale and zero point. The
//! dense layer after it reads all `side * side * c` values.
//!
//! # The projection, the Fourier term and the classifier input (f32)
//! The projection head's last dense layer gives int8 `q` (128 values, scale
//! `s`, zero point `zp`). Then, in f32, with every operation in this order and
//! no fused multiply-add (IEEE f32 is then the same on every target):
//!
//! 1. `v[i] = ((q[i] - zp) as f32) * s`
//! 2. `z = v / max(sqrt(sum v[i]^2), 1e-12)`: the sum runs over `i` upwards,
//!    `sqrt` is the correctly rounded IEEE square root.
//! 3. `X = rfft_128(z)` with microfft 0.6 (`microfft::real::rfft_128`): bin
//!    `k` for `k = 1..64` in `X[k]`, the DC term in `X[0].re`, the Nyquist term
//!    packed into `X[0].im`. The FFT is the one step whose reference is not an
//!    independent reading: bit equality needs the same butterflies, so the host
//!    calls the same function and checks it against an f64 DFT to a tolerance.
//! 4. `F[0] = |X[0].re|`, `F[64] = |X[0].im|`, `F[k] = sqrt(re^2 + im^2)` of
//!    `X[k]` for `k = 1..64`, `F[128 - k] = F[k]`; then every `F[k] /= sqrt(128)`
//!    (the f32 nearest to it, `11.313708`).
//! 5. `u[i] = z[i] + w1 * F[i]`, then `z' = u / max(sqrt(sum u[i]^2), 1e-12)`
//!    as in step 2.
//! 6. `q'[i] = clamp(round(z'[i] / s'), -127, 127)`, rounding half away from
//!    zero: the classifier input at scale `s'` (the blob header's classifier
//!    input scale, from calibration; the components of a unit vector of 128
//!    are small, so `1/127` would leave them a dozen levels), zero point 0.
//!
//! # Logits
//! The last dense layer's accumulators are rescaled with its multipliers to
//! i32 logits at the layer's output scale, `rescale(acc)` without the int8
//! clamp; these i32 values are what the bit-exactness checks compare.
//! Probabilities are a softmax in f32 (`libm::expf`) of `scale * (l - max l)`.
//!
//! # Familiarity (i32, beside the classifier)
//! A blob may carry statistics of the captures it was calibrated on, on one
//! layer (that layer's record points to them): a threshold `T` (i32, `>= 0`),
//! one centroid per count `c[k][i]` (i8) and one weight per count and value
//! `w[k][i]` (u16, at most `2 * 2^14`), over a vector `v` of `D` i8 values:
//!
//! - on the global average pool (how the export writes them): `v` is the
//!   pool's int8 output, `D` its channels, the centroids at its scale and
//!   zero point, the weights stored;
//! - on the projection (blobs made before the pool carried them): `v` is the
//!   classifier input `q'` of step 6 above, `D = 128`, the centroids at
//!   scale s', and every weight `2^14` (none stored).
//!
//! `distance = min over k of ((sum over i of (v[i] - c[k][i])^2 * w[k][i]) >> 14)`,
//! the sum exact in i64 (at most `128 * 255^2 * 2^15`), the shift arithmetic,
//! so the distance fits i32. The capture is unfamiliar when `distance > T`:
//! no count is acted on, whatever its probability.
//!
//! # The count prior (f32, after the network)
//! The logits are the model's own scores, as trained on balanced counts
//! (the blob header says so: `Scores::AsTrained`). The task's count prior,
//! weights `w[c]` (finite, `0..=1e6`, at least one above 0; given at run
//! time, not stored in the blob), enters the probabilities, in this order:
//! `e[c] = expf(scale * (l[c] - max l))` as f32 (`(l[c] - max l)` exact in
//! i64, then converted to f32, then the product); `e[c] = e[c] * w[c]`
//! (skipped for the uniform prior, which is the same as `w[c] = 1`);
//! `sum = e[0] + e[1] + ...` upwards; `p[c] = e[c] / sum`, or every `p[c] = 0`
//! when `sum` is 0. The most probable count is the first largest `p[c]`; the
//! count acted on is the first `k` of least expected cost
//! `sum over t of p[t] * (over_cost * (k - t) if k > t else t - k)`, summed
//! upwards in `t`. Every step is a correctly rounded IEEE f32 operation or
//! `libm::expf`, so the images and the host decide alike.
mod requant;

pub use requant::{Requant, requantize, rescale_exact};
