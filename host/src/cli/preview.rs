use anyhow::Context;
use handcount::preview::{SheetOptions, contact_sheet};
use std::path::PathBuf;

/// Draw a contact sheet of a capture dataset: captures as 2x2 tiled views
/// (back, front / left, right) with count and shape, every count represented.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset folder (with labels.csv).
    dir: PathBuf,
    /// Output PNG.
    #[arg(long, default_value = "sheet.png")]
    out: PathBuf,
    /// Most captures on the sheet.
    #[arg(long, default_value_t = 24)]
    n: usize,
    /// Captures per row.
    #[arg(long, default_value_t = 6)]
    columns: u32,
    /// Side of each view on the sheet, in pixels.
    #[arg(long, default_value_t = 96)]
    view_size: u32,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let opts = SheetOptions { captures: a.n, columns: a.columns, view_size: a.view_size.clamp(8, 512) };
    let sheet = contact_sheet(&a.dir, &opts)?;
    sheet.save(&a.out).with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {} ({}x{})", a.out.display(), sheet.width(), sheet.height());
    Ok(())
}
