use anyhow::Context;
use handcount::dataset::read::{decode_view, find_view};
use handcount_core::View;
use std::io::Write;
use std::path::PathBuf;

/// Write one capture folder as the raw frames the firmware image reads: four
/// RGB8 frames of SIZE x SIZE pixels, rows top to bottom, in the order back,
/// front, left, right (`handcount frames CAPTURE | target/firmware/handcount-firmware`).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A capture folder: back, front, left and right views (PNG or JPEG).
    capture: PathBuf,
    /// View side in pixels (the model's; the shipped models use 64).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Write here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut bytes = Vec::new();
    for v in View::ALL {
        bytes.extend(decode_view(&find_view(&a.capture, v)?, a.size)?);
    }
    match &a.out {
        Some(p) => std::fs::write(p, &bytes).with_context(|| format!("writing {}", p.display()))?,
        None => std::io::stdout().lock().write_all(&bytes)?,
    }
    Ok(())
}
