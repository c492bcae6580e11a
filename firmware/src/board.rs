//! The wrist board (Cortex-M4F/M7, `thumbv7em-none-eabihf`), as it runs on
//! QEMU's MPS2 boards (`mps2-an386`: Cortex-M4F, `mps2-an500`: Cortex-M7;
//! their memory maps are `firmware/boards/*/memory.x`): cortex-m-rt's entry,
//! the capture stream read through semihosting (the camera link's stand-in:
//! a host file, read header, view, trailer as they come), the result lines
//! written to the host's standard output and the exit status handed to it
//! (semihosting `SYS_EXIT_EXTENDED`), defmt's log on UART0 (QEMU's
//! `-serial file:LOG`; decode with `defmt-print -e IMAGE < LOG`).
//!
//! The image's command line (semihosting `SYS_GET_CMDLINE`, QEMU's
//! `-semihosting-config arg=...`): `handcount STREAM [portable|dsp]
//! [layers] [prior=uniform|W0,W1,...]`, `handcount calibrate` or `handcount kernels-agree
//! [FUZZ_INPUT...]` (firmware/boards/qemu-run says what each does). The
//! inference runs with the stack below it painted (the measured stack) and
//! the board's 32-bit timer running: under `qemu-system-arm -icount shift=0`
//! the emulated clock advances 1 ns per instruction and the timer counts at
//! 25 MHz, so `timer_ticks` x 40 is the inference's instruction count
//! (firmware/README.md, "The board").
use super::{ARENA, CHUNK, PLAN};
use cortex_m_rt::entry;
use cortex_m_semihosting::{nr, syscall, syscall1};
use handcount_core::blob::MAX_LAYERS;
use handcount_core::decide::Prior;
use handcount_core::forward::{Kernels, Plan};
use handcount_firmware::{BAD_COMMAND_LINE, Console, Failure, Setting, count, prepare, say, say_failure};

/// Prefix of the timer line: ticks of the 25 MHz timer over one inference.
const TIMER_TICKS: &str = "timer_ticks ";

/// The board's command line, for its usage line.
const USAGE: &str =
    "handcount STREAM [portable|dsp] [layers] [prior=uniform|W0,W1,...] | calibrate | kernels-agree [FUZZ_INPUT...]";

/// Ends the run with `status` as QEMU's own exit status (semihosting
/// `SYS_EXIT_EXTENDED`, reason `ADP_Stopped_ApplicationExit`).
fn exit(status: i32) -> ! {
    const APPLICATION_EXIT: usize = 0x20026;
    const SYS_EXIT_EXTENDED: usize = 0x20;
    let block = [APPLICATION_EXIT, status as u32 as usize];
    // SAFETY: a semihosting call with its parameter block.
    unsafe { cortex_m_semihosting::syscall(SYS_EXIT_EXTENDED, &block) };
    loop {
        cortex_m::asm::wfi();
    }
}

/// The board's first 32-bit down-counter (CMSDK APB timer 0 at 0x4000_0000,
/// clocked at the board's 25 MHz).
mod timer {
    const BASE: usize = 0x4000_0000;
    const CTRL: usize = BASE;
    const VALUE: usize = BASE + 0x4;
    const RELOAD: usize = BASE + 0x8;

    fn write(at: usize, v: u32) {
        // SAFETY: a register of the timer in the board's peripheral region.
        unsafe { core::ptr::write_volatile(at as *mut u32, v) }
    }

    /// Start counting down from `u32::MAX`.
    pub fn start() {
        write(CTRL, 0);
        write(RELOAD, u32::MAX);
        write(VALUE, u32::MAX);
        write(CTRL, 1);
    }

    /// Ticks since [`start`].
    pub fn elapsed() -> u32 {
        // SAFETY: as in `write`.
        u32::MAX - unsafe { core::ptr::read_volatile(VALUE as *const u32) }
    }
}

/// defmt's frames on UART0 (CMSDK APB UART at 0x4000_4000), polled.
mod uart_log {
    use core::sync::atomic::{AtomicBool, Ordering};

    const BASE: usize = 0x4000_4000;
    const DATA: usize = BASE;
    const STATE: usize = BASE + 0x4;
    const CTRL: usize = BASE + 0x8;
    const BAUDDIV: usize = BASE + 0x10;
    const TX_FULL: u32 = 1;
    const TX_ENABLE: u32 = 1;

    static TAKEN: AtomicBool = AtomicBool::new(false);
    static mut ENCODER: defmt::Encoder = defmt::Encoder::new();
    static mut RESTORE: critical_section::RestoreState = critical_section::RestoreState::invalid();

    /// Enable the transmitter (16: the smallest divisor the UART takes).
    pub fn init() {
        // SAFETY: registers of UART0 in the board's peripheral region.
        unsafe {
            core::ptr::write_volatile(BAUDDIV as *mut u32, 16);
            core::ptr::write_volatile(CTRL as *mut u32, TX_ENABLE);
        }
    }

    fn send(bytes: &[u8]) {
        for &b in bytes {
            // SAFETY: as in `init`.
            unsafe {
                while core::ptr::read_volatile(STATE as *const u32) & TX_FULL != 0 {}
                core::ptr::write_volatile(DATA as *mut u32, b as u32);
            }
        }
    }

    #[defmt::global_logger]
    struct UartLogger;

    // SAFETY: frames are written inside a critical section taken in
    // `acquire` and released in `release`, one at a time (`TAKEN`).
    unsafe impl defmt::Logger for UartLogger {
        fn acquire() {
            // SAFETY: released in `release`.
            let restore = unsafe { critical_section::acquire() };
            if TAKEN.swap(true, Ordering::Relaxed) {
                panic!("defmt logger taken reentrantly");
            }
            // SAFETY: inside the critical section, only this frame's user.
            unsafe {
                RESTORE = restore;
                (*core::ptr::addr_of_mut!(ENCODER)).start_frame(send);
            }
        }

        unsafe fn flush() {}

        unsafe fn release() {
            // SAFETY: acquired in `acquire`.
            unsafe {
                (*core::ptr::addr_of_mut!(ENCODER)).end_frame(send);
                TAKEN.store(false, Ordering::Relaxed);
                critical_section::release(RESTORE);
            }
        }

        unsafe fn write(bytes: &[u8]) {
            // SAFETY: between `acquire` and `release`.
            unsafe { (*core::ptr::addr_of_mut!(ENCODER)).write(bytes, send) }
        }
    }
}

/// The capture stream (a host file through semihosting) and the host's
/// standard output, with the stack painted and the timer read around the
/// inference.
struct Semihosted {
    stream: usize,
    stdout: usize,
    /// Timer ticks at the end of the inference.
    ticks: u32,
    /// Timer ticks at the end of each planned step.
    step_ticks: [u32; MAX_LAYERS],
}

impl Semihosted {
    fn new(stream: usize, stdout: usize) -> Self {
        Semihosted { stream, stdout, ticks: 0, step_ticks: [0; MAX_LAYERS] }
    }
}

unsafe extern "C" {
    /// cortex-m-rt: the lowest address the stack may grow to (the end of
    /// `.bss` and `.uninit`).
    static _stack_end: u32;
}

/// The byte pattern painted below the stack.
const PAINT: u32 = 0xA5A5_A5A5;
/// Bytes left unpainted right below [`Console::paint_stack`]'s own frame.
const PAINT_MARGIN: usize = 64;

impl Semihosted {
    fn open(path: &HostPath, mode: usize) -> Option<usize> {
        // SAFETY: a NUL-terminated path and its length (without the NUL).
        let fd = unsafe { syscall!(OPEN, path.bytes.as_ptr(), mode, path.len - 1) };
        (fd != usize::MAX).then_some(fd)
    }
}

impl Console for Semihosted {
    fn write(&mut self, bytes: &[u8]) {
        // SAFETY: the slice is valid for its length.
        unsafe { syscall!(WRITE, self.stdout, bytes.as_ptr(), bytes.len()) };
    }

    fn read_exact(&mut self, buf: &mut [u8]) -> bool {
        // SYS_READ returns how many bytes it did *not* read.
        // SAFETY: the slice is valid and writable for its length.
        let left = unsafe { syscall!(READ, self.stream, buf.as_mut_ptr(), buf.len()) };
        left == 0
    }

    fn at_end(&mut self) -> bool {
        let mut byte = [0u8; 1];
        !self.read_exact(&mut byte)
    }

    #[inline(never)]
    fn paint_stack(&mut self) -> usize {
        let sp = cortex_m::register::msp::read() as usize;
        let bottom = core::ptr::addr_of!(_stack_end) as usize;
        let mut at = bottom;
        while at + 4 <= sp - PAINT_MARGIN {
            // SAFETY: free stack below this frame, above the statics.
            unsafe { core::ptr::write_volatile(at as *mut u32, PAINT) };
            at += 4;
        }
        timer::start();
        sp
    }

    fn after_step(&mut self, step: usize) {
        if let Some(t) = self.step_ticks.get_mut(step) {
            *t = timer::elapsed();
        }
    }

    #[inline(never)]
    fn stack_used(&mut self, mark: usize) -> usize {
        self.ticks = timer::elapsed();
        let mut at = core::ptr::addr_of!(_stack_end) as usize;
        // SAFETY: the painted region, read back.
        while at < mark && unsafe { core::ptr::read_volatile(at as *const u32) } == PAINT {
            at += 4;
        }
        mark - at
    }
}

/// A host file's path, NUL-terminated for semihosting `SYS_OPEN`.
struct HostPath {
    bytes: [u8; 256],
    /// Its length with the NUL.
    len: usize,
}

impl HostPath {
    /// `name` and a NUL; `None` if that does not fit.
    fn new(name: &[u8]) -> Option<HostPath> {
        let mut bytes = [0u8; 256];
        bytes.get_mut(..name.len() + 1)?[..name.len()].copy_from_slice(name);
        Some(HostPath { bytes, len: name.len() + 1 })
    }
}

/// The command line (semihosting `SYS_GET_CMDLINE`, read into `line`) as
/// words, the program's name first; none if the host gives no line.
fn command_words(line: &mut [u8; 512]) -> impl Iterator<Item = &[u8]> {
    let mut block = [line.as_mut_ptr() as usize, line.len()];
    // SAFETY: the parameter block names a writable buffer and its length.
    let ok = unsafe { syscall1(nr::GET_CMDLINE, block.as_mut_ptr() as usize) } == 0;
    let line: &[u8] = if ok { line.get(..block[1]).unwrap_or(&[]) } else { &[] };
    line.split(|&b| b == b' ').filter(|w| !w.is_empty())
}

/// What the command line asks for.
struct Command {
    /// The kernels and the task's prior.
    setting: Setting,
    /// Print each planned step's timer ticks (`layers`).
    layers: bool,
    /// The capture stream.
    path: HostPath,
}

/// The command line's words after the program's name (semihosting
/// `SYS_GET_CMDLINE`): `STREAM [portable|dsp] [layers] [prior=...]`, or
/// `calibrate`; a bad prior is its own failure (its `error:` line says why).
#[allow(clippy::large_enum_variant)] // made once, on the stack
enum Request {
    Count(Command),
    Calibrate,
    /// `kernels-agree [FUZZ_INPUT...]`: [`kernels_agree`].
    KernelsAgree,
}

fn command_line() -> Result<Request, Failure> {
    let mut line = [0u8; 512];
    let mut words = command_words(&mut line).skip(1);
    let stream = words.next().ok_or(Failure::Usage)?;
    if stream == b"calibrate" {
        return Ok(Request::Calibrate);
    }
    if stream == b"kernels-agree" {
        return Ok(Request::KernelsAgree);
    }
    let path = HostPath::new(stream).ok_or(Failure::Usage)?;
    let setting = Setting { kernels: Kernels::Portable, prior: Prior::UNIFORM };
    let mut command = Command { setting, layers: false, path };
    for word in words {
        match word {
            b"dsp" => command.setting.kernels = Kernels::Dsp,
            b"layers" => command.layers = true,
            _ if command.setting.word(word)? => {}
            _ => return Err(Failure::Usage),
        }
    }
    Ok(Request::Count(command))
}

/// Instructions of the calibration loop below, per iteration: `subs`, `bne`.
const CALIBRATION_ITERATIONS: u32 = 1_000_000;

/// Timer ticks over a loop of exactly `2 * CALIBRATION_ITERATIONS`
/// instructions: the scale from ticks to instructions, measured (under
/// `-icount shift=0` at 25 MHz, 40 instructions a tick).
fn calibrate() -> u32 {
    timer::start();
    // SAFETY: a register-only countdown loop.
    unsafe {
        core::arch::asm!(
            "2:",
            "subs {n}, #1",
            "bne 2b",
            n = inout(reg) CALIBRATION_ITERATIONS => _,
            options(nomem, nostack),
        )
    };
    timer::elapsed()
}

/// Exit status when the kernel sets disagree.
const KERNELS_DISAGREE: i32 = 9;

/// The DSP kernels against the portable ones, on the board: pseudo-random
/// convolutions ([`handcount_core::kernels::dsp::agree_with_portable`]),
/// then each `blob_forward` fuzz input named on the command line (a flag
/// byte, the blob's length as u32, the blob, the bytes the views are filled
/// from: fuzz/README.md) whose blob parses and plans, inferred with both
/// kernel sets: the same logits. The fuzz target itself runs on the host
/// (libFuzzer); this runs its comparison on Arm instructions.
fn kernels_agree(out: &mut Semihosted) -> i32 {
    use handcount_core::blob::Model;
    use handcount_core::forward::{MAX_CLASSES, MAX_VIEW_SIDE};
    use handcount_core::kernels::dsp;
    let convolutions = match dsp::agree_with_portable() {
        Ok(n) => n,
        Err(d) => {
            let _ = say!(out, "error: the kernel sets disagree on a convolution: {:?}", d);
            return KERNELS_DISAGREE;
        }
    };
    let mut line = [0u8; 512];
    let mut input = [0u8; 256 * 1024];
    let (mut blobs, mut files) = (0, 0);
    for name in command_words(&mut line).skip(2) {
        files += 1;
        let Some(fd) = HostPath::new(name).and_then(|p| Semihosted::open(&p, nr::open::R_BINARY)) else {
            let _ = say!(out, "error: cannot open a fuzz input");
            return BAD_COMMAND_LINE;
        };
        // SAFETY: a handle the host opened.
        let len = unsafe { syscall!(FLEN, fd) }.min(input.len());
        // SAFETY: the buffer is writable for `len` bytes.
        let _ = unsafe { syscall!(READ, fd, input.as_mut_ptr(), len) };
        let data = &input[..len];
        let Some((_, rest)) = data.split_first() else { continue };
        let Some((blob_len, rest)) = rest.split_first_chunk::<4>() else { continue };
        let (blob, pixels) = rest.split_at((u32::from_le_bytes(*blob_len) as usize).min(rest.len()));
        let Ok(model) = Model::parse(blob, MAX_VIEW_SIDE, MAX_CLASSES) else { continue };
        let mut view = [0u8; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3];
        let view = &mut view[..model.view_side * model.view_side * 3];
        for (v, &p) in view.iter_mut().zip(pixels.iter().cycle()) {
            *v = p;
        }
        // SAFETY: this mode is the only user of the arena.
        let arena = unsafe { &mut *core::ptr::addr_of_mut!(ARENA) };
        let mut plan = Plan::EMPTY;
        let plan = &mut plan;
        let mut infer = |kernels| {
            plan.prepare(&model, kernels, &[]).ok()?;
            arena.clear();
            for v in handcount_core::View::ALL {
                arena.put_view(plan, v, view).ok()?;
            }
            arena.infer(plan).ok()
        };
        let portable = infer(Kernels::Portable);
        if portable != infer(Kernels::Dsp) {
            let _ = say!(out, "error: the kernel sets disagree on fuzz input {}", files);
            return KERNELS_DISAGREE;
        }
        blobs += usize::from(portable.is_some());
    }
    let _ = say!(out, "kernels agree: {} convolutions, {} of {} fuzz inputs inferred", convolutions, blobs, files);
    0
}

/// One line per planned step: what it is and the timer ticks it took.
fn say_layers(link: &mut Semihosted, plan: &Plan) {
    let mut before = 0;
    for i in 0..plan.steps() {
        let (Some(s), Some(&t)) = (plan.step(i), link.step_ticks.get(i)) else { break };
        let _ = say!(
            link,
            "step {} layer {} {} {}px {}->{} k{} macs {} ticks {}",
            i,
            s.layer,
            s.kind,
            s.in_side,
            s.c_in,
            s.c_out,
            s.k,
            s.macs,
            t.wrapping_sub(before)
        );
        before = t;
    }
}

#[entry]
fn main() -> ! {
    uart_log::init();
    let stdout = HostPath::new(b":tt").and_then(|p| Semihosted::open(&p, nr::open::W_TRUNC)).unwrap_or(1);
    let command = match command_line() {
        Ok(Request::Count(c)) => c,
        Ok(Request::Calibrate) => {
            let ticks = calibrate();
            let _ = say!(
                &mut Semihosted::new(0, stdout),
                "calibration {} instructions {}{}",
                2 * CALIBRATION_ITERATIONS,
                TIMER_TICKS,
                ticks
            );
            exit(0)
        }
        Ok(Request::KernelsAgree) => exit(kernels_agree(&mut Semihosted::new(0, stdout))),
        Err(Failure::Usage) => {
            let _ = say!(&mut Semihosted::new(0, stdout), "error: usage: {}", USAGE);
            exit(BAD_COMMAND_LINE)
        }
        Err(e) => {
            say_failure(&mut Semihosted::new(0, stdout), e);
            exit(e.status())
        }
    };
    let Some(stream) = Semihosted::open(&command.path, nr::open::R_BINARY) else {
        let _ = say!(&mut Semihosted::new(0, stdout), "error: cannot open the capture stream");
        exit(BAD_COMMAND_LINE)
    };
    let mut link = Semihosted::new(stream, stdout);
    defmt::info!("kernels {}, prior {}", command.setting.kernels, command.setting.prior);
    // SAFETY: `main` runs once and is the only user of these statics.
    let (arena, frame, plan) = unsafe {
        (
            &mut *core::ptr::addr_of_mut!(ARENA),
            &mut *core::ptr::addr_of_mut!(CHUNK),
            &mut *core::ptr::addr_of_mut!(PLAN),
        )
    };
    let setting = &command.setting;
    let result = prepare(&mut link, super::MODEL, setting, plan)
        .and_then(|model| count(&mut link, &model, plan, &setting.prior, arena, frame));
    match result {
        Ok(()) => {
            let ticks = link.ticks;
            let _ = say!(&mut link, "{}{}", TIMER_TICKS, ticks);
            if command.layers {
                say_layers(&mut link, plan);
            }
            exit(0)
        }
        Err(e) => {
            defmt::error!("failed: {}", e);
            say_failure(&mut link, e);
            exit(e.status())
        }
    }
}

/// A panic (none is expected: the core returns errors) ends the run with
/// status 101 and says so, rather than hanging the board.
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    defmt::error!("panicked");
    exit(101)
}
