//! The firmware image's host-independent part: the wire protocol of the
//! image (what it reads and prints), shared by the image (`src/main.rs`) and
//! the host test that drives it.
//!
//! The image reads four raw RGB8 frames (`side * side * 3` bytes each, in
//! [`handcount_core::View::ALL`] order) on standard input, puts each into the
//! core's arena as it arrives, runs the embedded model once all four are in,
//! and prints, one per line:
//!
//! ```text
//! view back in (1 of 4)        ... one line per view
//! count 3
//! logits -565786 -220931 230621 383884 -553906 -714736
//! decision 3 confidence 0.912 uncertain no
//! stack_peak_bytes 41234
//! ```
#![no_std]

pub use handcount_core::View;

/// Prefix of the logits line.
pub const LOGITS: &str = "logits ";
/// Prefix of the count line.
pub const COUNT: &str = "count ";
/// Prefix of the stack line (bytes of stack the inference used, by painting).
pub const STACK_PEAK: &str = "stack_peak_bytes ";
