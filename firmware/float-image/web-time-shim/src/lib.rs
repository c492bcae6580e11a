//! `web_time::{Duration, Instant}` without std: see Cargo.toml for why.
#![no_std]

pub use core::time::Duration;

/// A reading of the monotonic clock.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Instant(Duration);

impl Instant {
    /// Now, from clock_gettime(2) with CLOCK_MONOTONIC.
    pub fn now() -> Instant {
        let mut ts = [0i64; 2];
        // SAFETY: clock_gettime writes one struct timespec (two i64) into `ts`.
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        unsafe {
            core::arch::asm!("syscall", inlateout("rax") 228isize => _, in("rdi") 1usize, in("rsi") ts.as_mut_ptr(),
                 lateout("rcx") _, lateout("r11") _, options(nostack));
        }
        Instant(Duration::new(ts[0] as u64, ts[1] as u32))
    }

    pub fn duration_since(&self, earlier: Instant) -> Duration {
        self.0.saturating_sub(earlier.0)
    }

    pub fn saturating_duration_since(&self, earlier: Instant) -> Duration {
        self.duration_since(earlier)
    }

    pub fn checked_duration_since(&self, earlier: Instant) -> Option<Duration> {
        self.0.checked_sub(earlier.0)
    }

    pub fn elapsed(&self) -> Duration {
        Instant::now().duration_since(*self)
    }

    pub fn checked_add(&self, d: Duration) -> Option<Instant> {
        self.0.checked_add(d).map(Instant)
    }

    pub fn checked_sub(&self, d: Duration) -> Option<Instant> {
        self.0.checked_sub(d).map(Instant)
    }
}

impl core::ops::Add<Duration> for Instant {
    type Output = Instant;
    fn add(self, d: Duration) -> Instant {
        Instant(self.0 + d)
    }
}

impl core::ops::Sub<Duration> for Instant {
    type Output = Instant;
    fn sub(self, d: Duration) -> Instant {
        Instant(self.0 - d)
    }
}

impl core::ops::Sub<Instant> for Instant {
    type Output = Duration;
    fn sub(self, other: Instant) -> Duration {
        self.duration_since(other)
    }
}
