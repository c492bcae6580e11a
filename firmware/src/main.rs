//! The freestanding firmware image: `#![no_std]`, `#![no_main]`, no
//! allocator, no libc. On x86_64 Linux (the only target installed here) it is
//! a static executable with its own `_start` that talks to the kernel through
//! raw system calls ([`sys`]); on an Arm board the same `run` sits behind
//! `cortex-m-rt`'s entry ([`board`], not built here). See firmware/README.md.
#![no_std]
#![no_main]

use handcount_core::forward::{Arena, Kernels, MAX_VIEW_SIDE, Plan};
use handcount_firmware::{Console, event, run, say_failure};

/// The model blob, embedded at build time (build.rs picks the file).
static MODEL: &[u8] = include_bytes!(env!("HANDCOUNT_FIRMWARE_MODEL_PATH"));
/// Its weights packed for the x86 SIMD kernels, made at build time (empty on
/// other targets): flash, not RAM.
static PACKED: &[u8] = include_bytes!(env!("HANDCOUNT_FIRMWARE_PACKED_PATH"));

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod sys {
    //! Raw Linux system calls, the image's whole operating-system interface.
    use core::arch::asm;

    pub fn write(fd: usize, bytes: &[u8]) -> isize {
        let ret: isize;
        // SAFETY: write(2) reads `len` bytes from a valid slice.
        unsafe {
            asm!("syscall", inlateout("rax") 1isize => ret, in("rdi") fd, in("rsi") bytes.as_ptr(),
                 in("rdx") bytes.len(), lateout("rcx") _, lateout("r11") _, options(nostack));
        }
        ret
    }

    pub fn read(fd: usize, buf: &mut [u8]) -> isize {
        let ret: isize;
        // SAFETY: read(2) writes at most `len` bytes into a valid slice.
        unsafe {
            asm!("syscall", inlateout("rax") 0isize => ret, in("rdi") fd, in("rsi") buf.as_mut_ptr(),
                 in("rdx") buf.len(), lateout("rcx") _, lateout("r11") _, options(nostack));
        }
        ret
    }

    pub fn exit(code: i32) -> ! {
        // SAFETY: exit_group(2) does not return.
        unsafe {
            asm!("syscall", in("rax") 231, in("rdi") code as isize, options(noreturn, nostack));
        }
    }

    /// Standard input and output.
    pub struct Stdio;

    impl super::Console for Stdio {
        fn paint_stack(&mut self) -> usize {
            super::stack::paint()
        }
        fn stack_used(&mut self, mark: usize) -> usize {
            super::stack::used(mark)
        }
        fn write(&mut self, mut bytes: &[u8]) {
            while !bytes.is_empty() {
                let n = write(1, bytes);
                if n <= 0 {
                    return;
                }
                bytes = &bytes[n as usize..];
            }
        }
        fn read_exact(&mut self, mut buf: &mut [u8]) -> bool {
            while !buf.is_empty() {
                let n = read(0, buf);
                if n <= 0 {
                    return false;
                }
                buf = &mut buf[n as usize..];
            }
            true
        }
        fn at_end(&mut self) -> bool {
            read(0, &mut [0u8; 1]) <= 0
        }
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod mem {
    //! The memory functions the compiler calls (libc's, which the image does
    //! not link), as `rep movsb` / `rep stosb`: written in assembly so the
    //! compiler cannot turn them back into calls to themselves.
    use core::arch::asm;

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn memcpy(dst: *mut u8, src: *const u8, n: usize) -> *mut u8 {
        // SAFETY: the caller passes valid, non-overlapping regions of `n` bytes.
        unsafe {
            asm!("rep movsb", inout("rcx") n => _, inout("rdi") dst => _, inout("rsi") src => _, options(nostack, preserves_flags));
        }
        dst
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn memmove(dst: *mut u8, src: *const u8, n: usize) -> *mut u8 {
        if (dst as usize) <= (src as usize) || (dst as usize) >= (src as usize) + n {
            // SAFETY: copying forwards is right when dst is below src or apart.
            return unsafe { memcpy(dst, src, n) };
        }
        // SAFETY: overlapping with dst above src: copy backwards (direction
        // flag set for the copy and cleared again, as the ABI requires).
        unsafe {
            asm!("std", "rep movsb", "cld", inout("rcx") n => _, inout("rdi") dst.add(n - 1) => _,
                 inout("rsi") src.add(n - 1) => _, options(nostack));
        }
        dst
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn memset(dst: *mut u8, value: i32, n: usize) -> *mut u8 {
        // SAFETY: the caller passes a valid region of `n` bytes.
        unsafe {
            asm!("rep stosb", inout("rcx") n => _, inout("rdi") dst => _, in("al") value as u8, options(nostack, preserves_flags));
        }
        dst
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn memcmp(a: *const u8, b: *const u8, n: usize) -> i32 {
        for i in 0..n {
            // SAFETY: the caller passes two valid regions of `n` bytes.
            let (x, y) = unsafe { (*a.add(i), *b.add(i)) };
            if x != y {
                return x as i32 - y as i32;
            }
        }
        0
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn bcmp(a: *const u8, b: *const u8, n: usize) -> i32 {
        // SAFETY: as memcmp.
        unsafe { memcmp(a, b, n) }
    }
}

mod stack {
    //! Stack painting: fill the stack below the caller with a pattern, run,
    //! and find the deepest byte that changed.
    const PATTERN: u8 = 0xA5;
    /// How far below the painting frame to paint (more than the inference can use).
    pub const DEPTH: usize = 256 * 1024;

    /// Paint `DEPTH` bytes below the current frame; returns the top of the
    /// painted region.
    #[inline(never)]
    pub fn paint() -> usize {
        let marker = 0u8;
        let top = core::ptr::addr_of!(marker) as usize - 512;
        for a in (top - DEPTH..top).rev() {
            // SAFETY: the main thread's stack is 8 MiB (Linux default) and
            // grows on demand; this region below the live frames is unused.
            unsafe { core::ptr::write_volatile(a as *mut u8, PATTERN) };
        }
        top
    }

    /// Bytes below `top` that no longer hold the pattern (the deepest one found).
    pub fn used(top: usize) -> usize {
        for a in top - DEPTH..top {
            // SAFETY: the region was painted by `paint` and is still mapped.
            if unsafe { core::ptr::read_volatile(a as *const u8) } != PATTERN {
                return top - a;
            }
        }
        0
    }
}

static mut ARENA: Arena = Arena::new();
static mut PLAN: Plan<'static> = Plan::EMPTY;
static mut FRAME: [u8; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3] = [0; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3];

/// The entry point after `_start` (`sp`: the process's initial stack, argc
/// then argv): one capture from standard input. `handcount-firmware portable`
/// runs the portable kernels (what a board without AVX-512 runs), otherwise
/// the fastest this CPU has.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
extern "C" fn main_linux(sp: *const usize) -> ! {
    // SAFETY: the kernel puts argc and argc + 1 argv pointers (the last null)
    // at the initial stack pointer; argv strings are NUL-terminated.
    let portable = unsafe {
        let argc = *sp;
        argc > 1 && {
            let arg = *sp.add(2) as *const u8;
            let want = b"portable\0";
            (0..want.len()).all(|i| *arg.add(i) == want[i])
        }
    };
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
    match run(&mut out, (MODEL, PACKED), kernels, plan, arena, frame) {
        Ok(()) => sys::exit(0),
        Err(e) => {
            event!(&mut out, "failed: {:?}", e);
            say_failure(&mut out, e);
            sys::exit(e.status())
        }
    }
}

/// The process entry: align the stack as the C ABI expects, then `main_linux`.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[unsafe(naked)]
#[unsafe(no_mangle)]
pub extern "C" fn _start() -> ! {
    core::arch::naked_asm!("xor ebp, ebp", "mov rdi, rsp", "and rsp, -16", "call {main}", "ud2", main = sym main_linux);
}

/// defmt's global logger on the Linux image: encoded frames to standard error
/// (decode with `defmt-print -e <image>`; firmware/README.md).
#[cfg(all(feature = "defmt", target_arch = "x86_64", target_os = "linux"))]
mod defmt_stderr {
    static mut ENCODER: defmt::Encoder = defmt::Encoder::new();

    fn emit(bytes: &[u8]) {
        super::sys::write(2, bytes);
    }

    #[defmt::global_logger]
    struct Logger;

    // SAFETY: the image is single-threaded and never logs from an interrupt,
    // so acquire/release can never nest or race.
    unsafe impl defmt::Logger for Logger {
        fn acquire() {
            // SAFETY: see the impl.
            unsafe { (*core::ptr::addr_of_mut!(ENCODER)).start_frame(emit) }
        }
        unsafe fn flush() {}
        unsafe fn release() {
            // SAFETY: see the impl.
            unsafe { (*core::ptr::addr_of_mut!(ENCODER)).end_frame(emit) }
        }
        unsafe fn write(bytes: &[u8]) {
            // SAFETY: see the impl.
            unsafe { (*core::ptr::addr_of_mut!(ENCODER)).write(bytes, emit) }
        }
    }
}

#[cfg(target_arch = "arm")]
mod board {
    //! The wrist board (Cortex-M4F/M7, `thumbv7em-none-eabihf`): cortex-m-rt's
    //! entry, defmt over RTT, the views from the board's camera link, one at a
    //! time as the arm turns the hand. NOT BUILT HERE: this machine has only
    //! the x86_64 target and none can be downloaded (firmware/README.md has
    //! the build command). The board support package provides the two
    //! functions below.
    use super::{ARENA, Console, FRAME, Kernels, PLAN};
    use cortex_m_rt::entry;
    use defmt_rtt as _;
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
        let model = match prepare(&mut Link, super::MODEL, &[], Kernels::Portable, plan) {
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

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        sys::write(2, b"panic\n");
        sys::exit(101)
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    loop {
        core::hint::spin_loop();
    }
}
