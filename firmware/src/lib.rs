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
//! stack_peak_bytes 41234
//! count 3 (most probable 3, p = 0.912)
//! decision: act on 3
//! logits -565786 -220931 230621 383884 -553906 -714736
//! ```
//!
//! Exit status 0 when it counted; 2 the embedded blob does not parse, 3 the
//! input ended early, 4 the inference failed, 5 the frames are not the
//! model's view size, 6 a malformed stream (header, view order, CRC, bytes
//! after the trailer), each with an `error:` line saying which.
#![no_std]

pub use handcount_core::View;

/// Prefix of the logits line.
pub const LOGITS: &str = "logits ";
/// Prefix of the count line.
pub const COUNT: &str = "count ";
/// Prefix of the decision line.
pub const DECISION: &str = "decision: ";
/// Prefix of the line that says why the image refused its input.
pub const ERROR: &str = "error: ";
/// Prefix of the stack line (bytes of stack the inference used, by painting).
pub const STACK_PEAK: &str = "stack_peak_bytes ";
