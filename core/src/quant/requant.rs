//! Fixed-point requantization, as the module text specifies.

/// A real multiplier `M = m * 2^-n` in fixed point (see the module text).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Requant {
    /// `0`, or in `2^30..2^31`.
    pub m: i32,
    /// Right shift, `1..=62`.
    pub n: u8,
}

impl Requant {
    /// The multiplier that maps everything to zero.
    pub const ZERO: Requant = Requant { m: 0, n: 1 };

    /// Whether `m` and `n` are in the ranges the contract allows.
    pub const fn is_valid(self) -> bool {
        (self.m == 0 || self.m >= 1 << 30) && self.n >= 1 && self.n <= 62
    }

    /// `(a * m + 2^(n-1)) >> n`, saturated to i32. Out-of-range parameters
    /// (which the blob parser rejects) are clamped rather than allowed to panic.
    #[inline(always)]
    pub fn rescale(self, a: i32) -> i32 {
        rescale_exact(a, self.m, self.shift()).clamp(i32::MIN as i64, i32::MAX as i64) as i32
    }

    /// The shift [`Requant::rescale`] uses: `n` clamped to `1..=62`.
    #[inline(always)]
    pub fn shift(self) -> u32 {
        self.n.clamp(1, 62) as u32
    }
}

/// `(a * m + 2^(n-1)) >> n` in i64, before any saturation: exact, since
/// `|a * m| <= 2^62` and `n` is in `1..=62` ([`Requant::shift`]).
#[inline(always)]
pub fn rescale_exact(a: i32, m: i32, n: u32) -> i64 {
    (a as i64 * m as i64 + (1i64 << (n - 1))) >> n
}

/// The int8 output of an accumulator: `clamp(zp_out + rescale(acc), lo, hi)`.
#[inline(always)]
pub fn requantize(acc: i32, rq: Requant, zp_out: i32, lo: i32, hi: i32) -> i8 {
    (rq.rescale(acc).saturating_add(zp_out)).clamp(lo.max(-128), hi.min(127)) as i8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_half_rounds_up_and_minus_one_half_rounds_up_too() {
        let half = Requant { m: 1 << 30, n: 31 }; // M = 0.5
        assert_eq!(half.rescale(3), 2); // 1.5 -> 2
        assert_eq!(half.rescale(-3), -1); // -1.5 -> -1 (towards +infinity)
        assert_eq!(half.rescale(4), 2);
        assert_eq!(half.rescale(-4), -2);
    }

    #[test]
    fn extremes_saturate_instead_of_overflowing() {
        let big = Requant { m: i32::MAX, n: 1 }; // M ~ 2^30
        assert_eq!(big.rescale(i32::MAX), i32::MAX);
        assert_eq!(big.rescale(i32::MIN), i32::MIN);
        let bad = Requant { m: i32::MIN, n: 0 }; // invalid, still no panic
        assert!(!bad.is_valid());
        let _ = bad.rescale(i32::MIN);
        assert_eq!(requantize(1_000_000, Requant { m: 1 << 30, n: 31 }, 0, -128, 127), 127);
        assert_eq!(requantize(-1_000_000, Requant { m: 1 << 30, n: 31 }, 5, 5, 127), 5);
    }
}
