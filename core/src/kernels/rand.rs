//! Pseudo-random convolution arguments for the checks that two kernel sets
//! give the same bytes: the x86 SIMD kernels' tests and the ARMv7E-M
//! kernels' check on the board ([`super::dsp::agree_with_portable`]).
use crate::quant::Requant;

/// xorshift: the same pseudo-random bytes on every run.
pub(crate) struct Rand(pub u32);

impl Rand {
    pub fn next(&mut self) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 17;
        self.0 ^= self.0 << 5;
        self.0
    }

    pub fn i8s<const N: usize>(&mut self) -> [i8; N] {
        core::array::from_fn(|_| self.next() as i8)
    }

    /// Weight bytes as a blob holds them (never -128).
    pub fn weights<const N: usize>(&mut self) -> [u8; N] {
        core::array::from_fn(|_| match self.next() as u8 {
            0x80 => 0,
            b => b,
        })
    }

    /// A zero point in -128..=127.
    pub fn zero_point(&mut self) -> i32 {
        (self.next() % 256) as i32 - 128
    }

    /// `high`: every shift at least 32 (the SIMD kernels' i32 output path).
    pub fn requant(&mut self, high: bool) -> Requant {
        let low_n = if high { 32 } else { 1 };
        match self.next() % 8 {
            0 => Requant { m: 0, n: low_n },
            1 => Requant { m: i32::MAX, n: low_n + (self.next() % 8) as u8 }, // saturates
            _ if high => Requant { m: (1 << 30) + (self.next() >> 2) as i32, n: 32 + (self.next() % 24) as u8 },
            _ => Requant { m: (1 << 30) + (self.next() >> 2) as i32, n: 8 + (self.next() % 16) as u8 },
        }
    }
}
