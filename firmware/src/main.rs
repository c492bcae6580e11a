//! The freestanding firmware image: `#![no_std]`, `#![no_main]`, no
//! allocator, no libc. On x86_64 Linux it is a static executable with its own
//! `_start` that talks to the kernel through raw system calls (`linux::sys`);
//! on an Arm board the same protocol sits behind `cortex-m-rt`'s entry
//! ([`board`]: QEMU's MPS2 boards, the stream through semihosting). See
//! firmware/README.md.
#![no_std]
#![no_main]

use handcount_core::forward::{Arena, Plan};
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
use handcount_core::{decide::Prior, forward::Kernels};
use handcount_firmware::RECEIVE_CHUNK;
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
use handcount_firmware::{Failure, Setting, event, run, say_failure};

/// The model blob, embedded at build time (build.rs picks the file; on
/// x86_64 it embeds the blob stored packed for the SIMD kernels, which the
/// portable ones read too): flash, not RAM.
static MODEL: &[u8] = include_bytes!(env!("HANDCOUNT_FIRMWARE_BLOB_PATH"));

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[path = "linux.rs"]
mod linux;
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
use linux::sys;

// The arena the embedded blob's plan needs (build.rs plans it; on x86 the
// SIMD kernels' plans, which share no bytes between tensors, take the
// core's full `ARENA_LEN`).
include!(concat!(env!("OUT_DIR"), "/arena.rs"));
static mut ARENA: Arena<ARENA_BYTES> = Arena::sized();
static mut PLAN: Plan<'static> = Plan::EMPTY;
static mut CHUNK: [u8; RECEIVE_CHUNK] = [0; RECEIVE_CHUNK];

/// The entry point after `linux::_start` (`sp`: the process's initial stack, argc
/// then argv): one capture from standard input. `handcount-firmware portable`
/// runs the portable kernels (what a board without AVX-512 runs), otherwise
/// the fastest this CPU has; `prior=W0,W1,...` is the task's count prior
/// (uniform when not given).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
extern "C" fn main_linux(sp: *const usize) -> ! {
    let mut out = sys::Stdio;
    let mut setting = Setting { kernels: Kernels::best(), prior: Prior::UNIFORM };
    // SAFETY: `_start` passes the initial stack pointer.
    for word in unsafe { linux::args(sp) } {
        match setting.word(word) {
            Ok(true) => {}
            Ok(false) => fail(&mut out, Failure::Usage),
            Err(e) => fail(&mut out, e),
        }
    }
    // SAFETY: single-threaded image, and these are the only references made.
    let (arena, frame, plan) = unsafe {
        (
            &mut *core::ptr::addr_of_mut!(ARENA),
            &mut *core::ptr::addr_of_mut!(CHUNK),
            &mut *core::ptr::addr_of_mut!(PLAN),
        )
    };
    event!(&mut out, "kernels {:?}", setting.kernels);
    match run(&mut out, MODEL, &setting, plan, arena, frame) {
        Ok(()) => sys::exit(0),
        Err(e) => fail(&mut out, e),
    }
}

/// Log the failure, say its `error:` line, exit with its status.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn fail(out: &mut sys::Stdio, e: Failure) -> ! {
    event!(out, "failed: {:?}", e);
    say_failure(out, e);
    sys::exit(e.status())
}

#[cfg(target_arch = "arm")]
#[path = "board.rs"]
mod board;

/// Any other target stops where it panicked (the Linux image's handler is in
/// `linux`, the board's in `board`).
#[cfg(not(any(all(target_arch = "x86_64", target_os = "linux"), target_arch = "arm")))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
