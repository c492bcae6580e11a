use anyhow::Context;
use handcount::dataset::read::{decode_view, find_view};
use handcount_core::frames::{FramesCrc, Header};
use std::io::Write;
use std::path::PathBuf;

/// Write one capture folder as the capture stream the firmware image reads
/// (`handcount_core::frames`): a 16-byte header (magic, version, view side,
/// view order, CRC), four RGB8 frames of SIZE x SIZE pixels, rows top to
/// bottom, in the order back, front, left, right, and an 8-byte trailer with
/// the frames' CRC (`handcount frames CAPTURE | target/firmware/handcount-firmware`).
/// The image refuses a stream whose view side is not its model's.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A capture folder: back, front, left and right views (PNG or JPEG).
    capture: PathBuf,
    /// View side in pixels (the model's; the shipped models use 64). Views of
    /// another size are fitted to it as everywhere else: cut to their centred
    /// square when not square, then resized (docs/CAPTURE_FORMAT.md).
    #[arg(long, default_value_t = 64)]
    size: u32,
    #[command(flatten)]
    zoom: super::ZoomArg,
    /// Write here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let side = u16::try_from(a.size).ok().filter(|_| handcount::dataset::VIEW_SIDES.contains(&a.size));
    let side =
        side.ok_or_else(|| anyhow::anyhow!("--size {} is out of range {:?}", a.size, handcount::dataset::VIEW_SIDES))?;
    let header = Header::new(side);
    let mut bytes = header.emit().to_vec();
    let mut crc = FramesCrc::default();
    let framing = a.zoom.framing()?;
    for v in header.order {
        let frame = decode_view(&find_view(&a.capture, v)?, a.size, framing.fit(v))?;
        crc.update(&frame);
        bytes.extend(frame);
    }
    bytes.extend(crc.trailer());
    match &a.out {
        Some(p) => std::fs::write(p, &bytes).with_context(|| format!("writing {}", p.display()))?,
        None => std::io::stdout().lock().write_all(&bytes)?,
    }
    Ok(())
}
