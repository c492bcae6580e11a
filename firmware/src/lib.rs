//! The firmware image's host-independent part: the wire protocol of the
//! image (what it reads and prints), shared by the image (`src/main.rs`) and
//! the host test that drives it.
//!
//! The image reads one capture stream on standard input
//! ([`handcount_core::frames`]: a 16-byte header naming the view side and
//! order, four raw RGB8 frames, an 8-byte trailer with their CRC, then the
//! end of input; `handcount frames CAPTURE` writes one), puts each view into
//! the core's arena as it arrives, runs the embedded model once the trailer
//! checks, and prints, one per line (the count and decision lines are
//! [`handcount_core::decide::Report`], the words `handcount count` uses):
//!
//! ```text
//! view back in (1 of 4)        ... one line per view
//! stack_peak_bytes 6735
//! count 3 (most probable 3, p = 0.912)
//! decision: act on 3
//! logits -565786 -220931 230621 383884 -553906 -714736
//! familiarity 8952 29705
//! ```
//!
//! On a capture farther from every count's centroid than the blob's
//! threshold the decision line says `decision: unfamiliar (...)`: do not act.
//!
//! The count prior is the task's, given on the command line (`prior=W0,W1,...`
//! or `prior=uniform`, the default; [`handcount_core::decide::Prior::parse`]):
//! the decision weighs the blob's scores with it, as `handcount count
//! --prior` does.
//!
//! Exit status 0 when it counted; 2 the embedded blob does not parse or plan, 3 the
//! input ended early, 4 the inference failed, 5 the frames are not the
//! model's view size, 6 a malformed stream (header, view order, CRC, bytes
//! after the trailer), 7 a result line longer than its buffer (none is),
//! 8 a command line it does not take (a prior that does not parse or fit
//! the model), each with an `error:` line saying which.
//!
//! [`run`] is the whole protocol over any [`Console`]; the image's entry
//! points (`src/main.rs`) give it standard input and output or a board's link,
//! and the fuzz target `firmware_stream` gives it arbitrary bytes.
#![no_std]

use handcount_core::blob::Model;
use handcount_core::decide::{CostModel, Prior, PriorError, Report, decide};
use handcount_core::forward::{Arena, Kernels, MAX_CLASSES, MAX_VIEW_SIDE, Plan};
use handcount_core::frames::{self, FrameError};

pub use handcount_core::View;

/// The Linux image's command line (the board's adds its stream's path and
/// its own words).
pub const USAGE: &str = "handcount-firmware [portable] [prior=uniform|W0,W1,...] < STREAM";

/// Prefix of the logits line.
pub const LOGITS: &str = "logits ";
/// Prefix of the familiarity line: the capture's distance and the blob's
/// threshold (`familiarity 4120 5210`), or `familiarity unknown` for a blob
/// without the statistics.
pub const FAMILIARITY: &str = "familiarity ";
/// Prefix of the count line.
pub const COUNT: &str = "count ";
/// Prefix of the decision line.
pub const DECISION: &str = "decision: ";
/// Prefix of the line that says why the image refused its input.
pub const ERROR: &str = "error: ";
/// Prefix of the stack line (bytes of stack the inference used, by painting).
pub const STACK_PEAK: &str = "stack_peak_bytes ";
/// Prefix of the float image's heap line (the most bytes allocated at once).
pub const HEAP_PEAK: &str = "heap_peak_bytes ";
/// Prefix of the float image's timing line (`time`: median nanoseconds of an inference).
pub const INFER_NS: &str = "infer_ns_median ";

/// Where the stream comes from and the lines go: standard input and output
/// on the Linux image, the camera link on a board, memory in the tests and
/// the fuzz target.
pub trait Console {
    fn write(&mut self, bytes: &[u8]);
    /// Fill `buf` completely; false at end of input.
    fn read_exact(&mut self, buf: &mut [u8]) -> bool;
    /// Nothing more to read.
    fn at_end(&mut self) -> bool;
    /// Paint the stack below the caller before the inference; returns a mark
    /// for [`Console::stack_used`]. The default measures nothing.
    fn paint_stack(&mut self) -> usize {
        0
    }
    /// Bytes of stack the inference used below `mark` (0 when not measured).
    fn stack_used(&mut self, _mark: usize) -> usize {
        0
    }
    /// Called after each planned step of the inference
    /// ([`Arena::infer_observed`]: a profile reads its clock here). The
    /// default does nothing.
    fn after_step(&mut self, _step: usize) {}
}

/// Longest line the image prints, newline included. The longest it makes
/// is the logits line: the prefix and [`MAX_CLASSES`] values of up to 11
/// characters, space-separated, 199 bytes.
pub const LINE_CAPACITY: usize = 256;

/// One output line, formatted into a fixed buffer and written in one piece
/// (one `write` system call per line on the Linux image).
pub type LineBuf = heapless::String<LINE_CAPACITY>;

/// Write `args` and a newline as one line. A line that does not fit
/// [`LINE_CAPACITY`] is not written: [`Failure::LineTooLong`].
pub fn say_line<C: Console>(c: &mut C, args: core::fmt::Arguments) -> Result<(), Failure> {
    let mut line = LineBuf::new();
    core::fmt::Write::write_fmt(&mut line, args).map_err(|_| Failure::LineTooLong)?;
    line.push('\n').map_err(|_| Failure::LineTooLong)?;
    c.write(line.as_bytes());
    Ok(())
}

/// `say!(console, "format", args...)`: [`say_line`].
#[macro_export]
#[doc(hidden)]
macro_rules! say {
    ($c:expr, $($arg:tt)*) => {
        $crate::say_line($c, format_args!($($arg)*))
    };
}

/// Values separated by single spaces (the logits lines of both images).
pub struct Spaced<'a, T>(pub &'a [T]);

impl<T: core::fmt::Display> core::fmt::Display for Spaced<'_, T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        for (i, v) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str(" ")?;
            }
            write!(f, "{v}")?;
        }
        Ok(())
    }
}

/// Log an event: through defmt with the `defmt` feature, else as text on the console.
#[macro_export]
#[doc(hidden)]
macro_rules! event {
    ($c:expr, $fmt:literal $(, $arg:expr)*) => {{
        #[cfg(feature = "defmt")]
        {
            let _ = &$c; // logged through defmt, not the console
            defmt::info!($fmt $(, $arg)*);
        }
        // A log line that does not fit is left out; it says nothing the
        // result lines do not.
        #[cfg(not(feature = "defmt"))]
        let _ = $crate::say!($c, concat!("# ", $fmt) $(, $arg)*);
    }};
}

/// Why the image stops early (exit status 2 to 7, [`Failure::status`]). The
/// fields are read through `Debug` / `defmt::Format` when the failure is
/// logged.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Failure {
    Blob(handcount_core::blob::BlobError),
    /// The blob parses but the executor cannot plan it (or, for the SIMD
    /// kernels, it is not stored packed).
    Plan(handcount_core::forward::PlanError),
    ShortInput,
    Inference(handcount_core::forward::InferenceError),
    Stream(FrameError),
    /// Bytes after the trailer.
    TrailingInput,
    /// A result line longer than [`LINE_CAPACITY`] (none is, for a model of
    /// at most [`MAX_CLASSES`] counts).
    LineTooLong,
    /// The command line's prior does not parse or does not fit the model.
    Prior(PriorError),
    /// A command-line word the image does not know.
    Usage,
}

impl Failure {
    /// 2: the embedded blob does not parse or plan; 3: the input ended early; 4: the
    /// inference failed; 5: the frames do not fit the model (view size); 6: a
    /// malformed stream (header, view order, CRC, bytes after the end); 7: a
    /// result line did not fit its buffer; 8: a command line it does not take.
    pub fn status(self) -> i32 {
        match self {
            Failure::Blob(_) | Failure::Plan(_) => 2,
            Failure::ShortInput => 3,
            Failure::Inference(_) => 4,
            Failure::Stream(FrameError::WrongSide { .. }) => 5,
            Failure::Stream(_) | Failure::TrailingInput => 6,
            Failure::LineTooLong => 7,
            Failure::Prior(_) | Failure::Usage => BAD_COMMAND_LINE,
        }
    }
}

/// Exit status of a command line the image does not take.
pub const BAD_COMMAND_LINE: i32 = 8;

/// What the command line asks of a count: the kernels and the task's prior.
#[derive(Clone, Debug, PartialEq)]
pub struct Setting {
    pub kernels: Kernels,
    pub prior: Prior,
}

impl Setting {
    /// Read one command-line word into the setting, `portable` or
    /// `prior=...`: false for a word it does not know (the board reads its
    /// own words first).
    pub fn word(&mut self, word: &[u8]) -> Result<bool, Failure> {
        if word == b"portable" {
            self.kernels = Kernels::Portable;
        } else if let Some(text) = word.strip_prefix(b"prior=") {
            let text = core::str::from_utf8(text).map_err(|_| Failure::Prior(PriorError::Syntax))?;
            self.prior = Prior::parse(text).map_err(Failure::Prior)?;
        } else {
            return Ok(false);
        }
        Ok(true)
    }
}

/// Parse the model `blob`, check the prior against it, and plan it for
/// `kernels` into `plan` (once, before the first capture). The SIMD kernels
/// need the blob stored packed (`blob::pack_blob`, what the image's build
/// embeds: the weights in flash once); the portable ones run either form.
pub fn prepare<'a, C: Console>(
    c: &mut C,
    blob: &'a [u8],
    setting: &Setting,
    plan: &mut Plan<'a>,
) -> Result<Model<'a>, Failure> {
    let model = Model::parse(blob, MAX_VIEW_SIDE, MAX_CLASSES).map_err(Failure::Blob)?;
    crate::event!(c, "model {} px views, {} counts, {} layers", model.view_side, model.classes, model.layers);
    setting.prior.fits_model(&model).map_err(Failure::Prior)?;
    plan.prepare(&model, setting.kernels, &[]).map_err(Failure::Plan)?;
    Ok(model)
}

/// [`prepare`], then one capture ([`count`]).
pub fn run<'a, C: Console, const N: usize>(
    c: &mut C,
    blob: &'a [u8],
    setting: &Setting,
    plan: &mut Plan<'a>,
    arena: &mut Arena<N>,
    chunk: &mut [u8; RECEIVE_CHUNK],
) -> Result<(), Failure> {
    let model = prepare(c, blob, setting, plan)?;
    count(c, &model, plan, &setting.prior, arena, chunk)
}

/// One capture: check the stream's header against the model, stream the
/// four views in, check the trailer and the end, infer, decide under the
/// task's `prior` (checked by [`prepare`]), report. On an error
/// nothing has been counted; [`say_failure`] writes its `error:` line.
pub fn count<C: Console, const N: usize>(
    c: &mut C,
    model: &Model,
    plan: &Plan,
    prior: &Prior,
    arena: &mut Arena<N>,
    chunk: &mut [u8; RECEIVE_CHUNK],
) -> Result<(), Failure> {
    arena.clear();
    receive(c, model.view_side, chunk, |v, row, pixels| {
        arena.put_rows(plan, v, row, pixels).map(|_| ()).map_err(Failure::Inference)
    })?;
    let logits = infer_measured(c, arena, plan)?;
    let costs = CostModel::default();
    let d = decide(&logits, &costs, prior);
    crate::say!(c, "{}", Report { decision: &d, costs: &costs })?;
    crate::say!(c, "{}{}", LOGITS, Spaced(&logits.values))?;
    match logits.familiarity {
        Some(f) => crate::say!(c, "{}{} {}", FAMILIARITY, f.distance, f.threshold)?,
        None => crate::say!(c, "{}unknown", FAMILIARITY)?,
    }
    crate::event!(c, "counted {} (most probable {})", d.count as u32, d.most_probable as u32);
    Ok(())
}

/// Bytes the int8 images read from the link at a time: four rows of the
/// largest view. A view goes into the arena as its rows arrive
/// (`Arena::put_rows`), so no whole frame is buffered (12 KiB of RAM at
/// 64 px).
pub const RECEIVE_CHUNK: usize = 4 * MAX_VIEW_SIDE * 3;

/// Read one capture stream of views `view_side` px a side: the header
/// (checked against that side), then the four views one after another,
/// each read into `buf` as many whole rows at a time as it holds and handed
/// to `put` with the index of its first row (as the arm turns the hand and
/// the camera sends them), the trailer (the views' CRC) and the end of
/// input. The caller may infer only when this returns `Ok`: then the
/// trailer has vouched for all four.
pub fn receive<C: Console>(
    c: &mut C,
    view_side: usize,
    buf: &mut [u8],
    mut put: impl FnMut(View, usize, &[u8]) -> Result<(), Failure>,
) -> Result<(), Failure> {
    let mut header = [0u8; frames::HEADER_LEN];
    if !c.read_exact(&mut header) {
        return Err(Failure::ShortInput);
    }
    let header = frames::Header::parse(&header).map_err(Failure::Stream)?;
    header.check_side(view_side).map_err(Failure::Stream)?;
    let side = header.side as usize;
    let row = side * 3;
    // A side whose row the buffer cannot hold is refused like any other wrong side.
    let rows_at_once = buf.len() / row.max(1);
    if rows_at_once == 0 {
        return Err(Failure::Stream(FrameError::WrongSide {
            frames: header.side,
            model: view_side.min(u16::MAX as usize) as u16,
        }));
    }
    let mut crc = frames::FramesCrc::default();
    for (k, v) in header.order.into_iter().enumerate() {
        for first in (0..side).step_by(rows_at_once) {
            let rows = &mut buf[..rows_at_once.min(side - first) * row];
            if !c.read_exact(rows) {
                return Err(Failure::ShortInput);
            }
            crc.update(rows);
            put(v, first, rows)?;
        }
        crate::say!(c, "view {} in ({} of 4)", v.name(), k + 1)?;
    }
    let mut trailer = [0u8; frames::TRAILER_LEN];
    if !c.read_exact(&mut trailer) {
        return Err(Failure::ShortInput);
    }
    crc.check(&trailer).map_err(Failure::Stream)?;
    if !c.at_end() {
        return Err(Failure::TrailingInput);
    }
    Ok(())
}

/// Run the inference with the stack below painted (where the console can),
/// and report how deep it went.
#[inline(never)]
fn infer_measured<C: Console, const N: usize>(
    c: &mut C,
    arena: &mut Arena<N>,
    plan: &Plan,
) -> Result<handcount_core::forward::Logits, Failure> {
    let mark = c.paint_stack();
    let logits = infer_alone(arena, plan, &mut |i| c.after_step(i)).map_err(Failure::Inference);
    let used = c.stack_used(mark);
    crate::say!(c, "{}{}", STACK_PEAK, used)?;
    logits
}

/// The inference in a frame of its own, below the painted mark (inlined into
/// its caller, its locals would sit above the mark, unmeasured).
#[inline(never)]
fn infer_alone<const N: usize>(
    arena: &mut Arena<N>,
    plan: &Plan,
    after_step: &mut dyn FnMut(usize),
) -> Result<handcount_core::forward::Logits, handcount_core::forward::InferenceError> {
    arena.infer_observed(plan, after_step)
}

/// The `error:` line for a stream the image refused (a blob or inference
/// failure has only its exit status and the logged event).
pub fn say_failure<C: Console>(c: &mut C, e: Failure) {
    // Each of these lines fits its buffer: the result cannot fail.
    let _ = match e {
        Failure::Stream(FrameError::WrongSide { frames, model }) => {
            crate::say!(c, "{}the frames are {} px a side, the model reads {} px", ERROR, frames, model)
        }
        Failure::Stream(f) => crate::say!(c, "{}{}", ERROR, f.message()),
        Failure::TrailingInput => crate::say!(c, "{}input goes on after the capture's trailer", ERROR),
        Failure::ShortInput => crate::say!(c, "{}the input ended before the capture did", ERROR),
        Failure::LineTooLong => crate::say!(c, "{}a result line is longer than {} bytes", ERROR, LINE_CAPACITY),
        Failure::Prior(p) => crate::say!(c, "{}prior: {}", ERROR, p),
        Failure::Usage => crate::say!(c, "{}usage: {}", ERROR, USAGE),
        Failure::Blob(_) | Failure::Plan(_) | Failure::Inference(_) => Ok(()),
    };
}
