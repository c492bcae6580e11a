//! The Linux image's platform, shared by both images' binaries (each
//! includes this file as `mod linux`): raw system calls, the memory functions
//! the compiler calls, stack painting, and the process entry `_start`, which
//! calls the binary's `main_linux`. No libc, no C runtime.

pub mod sys {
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

    /// Monotonic clock, nanoseconds (clock_gettime(2), CLOCK_MONOTONIC):
    /// the float image's `time` runs.
    #[allow(dead_code)]
    pub fn now_ns() -> u64 {
        let mut ts = [0i64; 2];
        // SAFETY: clock_gettime writes one struct timespec (two i64) into `ts`.
        unsafe {
            asm!("syscall", inlateout("rax") 228isize => _, in("rdi") 1usize, in("rsi") ts.as_mut_ptr(),
                 lateout("rcx") _, lateout("r11") _, options(nostack));
        }
        (ts[0] as u64).wrapping_mul(1_000_000_000).wrapping_add(ts[1] as u64)
    }

    pub fn exit(code: i32) -> ! {
        // SAFETY: exit_group(2) does not return.
        unsafe {
            asm!("syscall", in("rax") 231, in("rdi") code as isize, options(noreturn, nostack));
        }
    }

    /// Standard input and output.
    pub struct Stdio;

    impl handcount_firmware::Console for Stdio {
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

pub mod stack {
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

/// The process entry: align the stack as the C ABI expects, then `main_linux`.
#[unsafe(naked)]
#[unsafe(no_mangle)]
pub extern "C" fn _start() -> ! {
    core::arch::naked_asm!("xor ebp, ebp", "mov rdi, rsp", "and rsp, -16", "call {main}", "ud2", main = sym crate::main_linux);
}

/// The process's arguments after its name (`sp`: the initial stack pointer
/// `_start` passes on: argc, then argc + 1 argv pointers, the last null,
/// each string NUL-terminated), each without its NUL.
///
/// # Safety
/// `sp` must be the process's initial stack pointer.
pub unsafe fn args(sp: *const usize) -> impl Iterator<Item = &'static [u8]> {
    // SAFETY: the kernel lays out argc and argv at `sp` as described, and
    // the strings live as long as the process.
    let argc = unsafe { *sp };
    (1..argc).map(move |i| unsafe {
        let arg = *sp.add(1 + i) as *const u8;
        let mut len = 0;
        // Volatile, so the loop is not made a call to `strlen`, which this
        // image (no libc) does not have.
        while core::ptr::read_volatile(arg.add(len)) != 0 {
            len += 1;
        }
        core::slice::from_raw_parts(arg, len)
    })
}

/// Whether the process's first argument is `want` (the float image's `time`;
/// this file is its too).
///
/// # Safety
/// `sp` must be the process's initial stack pointer.
#[allow(dead_code)] // used by the float image only
pub unsafe fn first_arg_is(sp: *const usize, want: &[u8]) -> bool {
    // SAFETY: the caller passes the initial stack pointer.
    unsafe { args(sp) }.next() == Some(want)
}

/// defmt's global logger on the Linux image: encoded frames to standard error
/// (decode with `defmt-print -e <image>`; firmware/README.md).
#[cfg(feature = "defmt")]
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

/// A panic (none is expected) says where on standard error and ends the
/// process with status 101.
#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    struct Stderr;
    impl core::fmt::Write for Stderr {
        fn write_str(&mut self, s: &str) -> core::fmt::Result {
            sys::write(2, s.as_bytes());
            Ok(())
        }
    }
    let _ = core::fmt::Write::write_fmt(&mut Stderr, format_args!("panic: {info}\n"));
    sys::exit(101)
}
