//! The freestanding firmware image: `#![no_std]`, `#![no_main]`, no
//! allocator, no libc. On x86_64 Linux it is a static executable with its own
//! `_start` that talks to the kernel through raw system calls (`linux::sys`);
//! on an Arm board the same inference sits behind `cortex-m-rt`'s entry
//! ([`board`]: type-checked for `thumbv7em-none-eabihf`, not linked without
//! a board's memory map). See firmware/README.md.
#![no_std]
#![no_main]

use handcount_core::forward::{Arena, Kernels, MAX_VIEW_SIDE, Plan};
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
use handcount_firmware::{event, run, say_failure};

/// The model blob, embedded at build time (build.rs picks the file; on
/// x86_64 it embeds the blob stored packed for the SIMD kernels, which the
/// portable ones read too): flash, not RAM.
static MODEL: &[u8] = include_bytes!(env!("HANDCOUNT_FIRMWARE_BLOB_PATH"));

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[path = "linux.rs"]
mod linux;
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
use linux::sys;

static mut ARENA: Arena = Arena::new();
static mut PLAN: Plan<'static> = Plan::EMPTY;
static mut FRAME: [u8; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3] = [0; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3];

/// The entry point after `linux::_start` (`sp`: the process's initial stack, argc
/// then argv): one capture from standard input. `handcount-firmware portable`
/// runs the portable kernels (what a board without AVX-512 runs), otherwise
/// the fastest this CPU has.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
extern "C" fn main_linux(sp: *const usize) -> ! {
    // SAFETY: `_start` passes the initial stack pointer.
    let portable = unsafe { linux::first_arg_is(sp, b"portable") };
    let kernels = if portable { Kernels::Portable } else { Kernels::best() };
    // SAFETY: single-threaded image, and these are the only references made.
    let (arena, frame, plan) = unsafe {
        (
            &mut *core::ptr::addr_of_mut!(ARENA),
            &mut *core::ptr::addr_of_mut!(FRAME),
            &mut *core::ptr::addr_of_mut!(PLAN),
        )
    };
    let mut out = sys::Stdio;
    event!(&mut out, "kernels {:?}", kernels);
    match run(&mut out, MODEL, kernels, plan, arena, frame) {
        Ok(()) => sys::exit(0),
        Err(e) => {
            event!(&mut out, "failed: {:?}", e);
            say_failure(&mut out, e);
            sys::exit(e.status())
        }
    }
}

#[cfg(target_arch = "arm")]
mod board {
    //! The wrist board (Cortex-M4F/M7, `thumbv7em-none-eabihf`): cortex-m-rt's
    //! entry, defmt over RTT, the views from the board's camera link, one at a
    //! time as the arm turns the hand. Type-checked here (`cargo check
    //! --target thumbv7em-none-eabihf`, firmware/README.md), not linked: the
    //! board support package provides the memory map and the two functions
    //! below.
    use super::{ARENA, FRAME, Kernels, PLAN};
    use cortex_m_rt::entry;
    use defmt_rtt as _;
    use handcount_firmware::Console;
    use handcount_firmware::{count, prepare};

    unsafe extern "C" {
        /// Block until the capture stream's next `len` bytes (header, a view, the trailer)
        /// are in `buf`; false if the link failed.
        fn board_read_frame(buf: *mut u8, len: usize) -> bool;
        /// Send a result line to the robot controller.
        fn board_send(bytes: *const u8, len: usize);
    }

    struct Link;

    impl Console for Link {
        fn write(&mut self, bytes: &[u8]) {
            // SAFETY: the slice is valid for `len` bytes.
            unsafe { board_send(bytes.as_ptr(), bytes.len()) }
        }
        fn read_exact(&mut self, buf: &mut [u8]) -> bool {
            // SAFETY: the slice is valid and writable for `len` bytes.
            unsafe { board_read_frame(buf.as_mut_ptr(), buf.len()) }
        }
        fn at_end(&mut self) -> bool {
            // The link carries one capture after another: a capture ends at
            // its trailer, and the next header starts the next one.
            true
        }
    }

    #[entry]
    fn main() -> ! {
        // SAFETY: `main` runs once and is the only user of these statics.
        let (arena, frame, plan) = unsafe {
            (
                &mut *core::ptr::addr_of_mut!(ARENA),
                &mut *core::ptr::addr_of_mut!(FRAME),
                &mut *core::ptr::addr_of_mut!(PLAN),
            )
        };
        // Parsed and planned once; then one capture after another.
        let model = match prepare(&mut Link, super::MODEL, Kernels::Portable, plan) {
            Ok(model) => model,
            Err(e) => loop {
                defmt::error!("the embedded model cannot run: {}", e);
                cortex_m::asm::wfi();
            },
        };
        loop {
            if let Err(e) = count(&mut Link, &model, plan, arena, frame) {
                defmt::error!("capture failed: {}", e);
            }
        }
    }
}

/// A board stops where it panicked (the Linux image's handler is in `linux`).
#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
