use handcount::dataset::crop::{FindOptions, Framing, ViewCrops, find_crops, write_crops};
use handcount_core::View;
use std::path::PathBuf;

/// Find the hand in each camera's view of a recorded set and write each
/// camera's crop into its `dataset.json` (`"view_crops"`), which every
/// reader then applies before the resize: training, eval, export's
/// calibration, `preview`; `count` and `frames` take it with `--crops-from
/// SET`.
///
/// No labels needed: the gripper and its objects are where the views have
/// edges capture after capture (the backdrop has few), so the crop is the
/// square about that region, widened by `--margin`. Run it on the set your
/// cell recorded (a few dozen captures are enough); `--from SET` copies
/// another set's crops instead (a test set of the same cameras). Refused:
/// fewer than 8 captures, a camera whose captures differ in size, a view
/// with no edges, or crops that disagree between cameras by more than 2.5x.
/// `handcount preview SET` shows the views as cropped.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The dataset folder to calibrate.
    dir: PathBuf,
    /// Copy this set's crops (the same cameras) instead of finding them.
    #[arg(long)]
    from: Option<PathBuf>,
    /// Captures read, spread over the set.
    #[arg(long, default_value_t = FindOptions::default().captures)]
    captures: usize,
    /// Room around the hand: the found box's side times this (1 to 3).
    #[arg(long, default_value_t = FindOptions::default().margin)]
    margin: f32,
    /// Print the crops, write nothing.
    #[arg(long)]
    dry_run: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!((1.0..=3.0).contains(&a.margin), "--margin {} is out of range 1..=3", a.margin);
    // A set that names a zoom is refused by the readers once it has crops too.
    let own = Framing::of_dataset(&a.dir)?;
    anyhow::ensure!(
        own.zoom == handcount::dataset::Zoom::NONE,
        "{} names a `view_zoom` ({}): a crop sets each view's scale itself; remove the zoom from its dataset.json first",
        a.dir.display(),
        own.zoom
    );
    let crops: ViewCrops = match &a.from {
        Some(from) => Framing::of_dataset(from)?.crops.ok_or_else(|| {
            anyhow::anyhow!(
                "--from {}: it has no crops; run `handcount calibrate {}` first",
                from.display(),
                from.display()
            )
        })?,
        None => find_crops(&a.dir, &FindOptions { captures: a.captures, margin: a.margin })?,
    };
    for v in View::ALL {
        let w = crops.0[v.index()];
        println!(
            "{:>5}: left {:5.1} % of the width, top {:5.1} % of the height, side {:5.1} % of the shorter side",
            v.name(),
            100.0 * w.x,
            100.0 * w.y,
            100.0 * w.side
        );
    }
    if a.dry_run {
        return Ok(());
    }
    write_crops(&a.dir, &crops)?;
    println!("wrote the crops into {}", a.dir.join(handcount::dataset::METADATA).display());
    Ok(())
}
