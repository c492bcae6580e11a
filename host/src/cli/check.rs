use handcount::dataset::read::ZOOM_KEY;
use handcount::dataset::{LoadOptions, Zoom, load};
use std::path::PathBuf;

/// Load a capture dataset the way training does, and report on it.
///
/// Checks labels.csv line by line and decodes every view once into memory at
/// the model's input size; prints the count histogram, how long loading took
/// and how much memory the set holds. Any bad input stops it with an error
/// naming the file and line, unless --skip-bad is given.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset folder (with labels.csv).
    dir: PathBuf,
    /// Side of the square each view is fitted to (a view that is not square
    /// is cut to its centred square first; both are reported).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Skip captures whose folder or views are missing or broken, and list them.
    #[arg(long)]
    skip_bad: bool,
    /// Accept captures without a count (unlabelled data).
    #[arg(long)]
    unlabelled: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let opts = LoadOptions { size: a.size, require_counts: !a.unlabelled, skip_bad: a.skip_bad };
    let set = load(&a.dir, &opts)?;
    let secs = set.load_time.as_secs_f64();
    println!(
        "loaded {} captures ({:.1} MB at {}x{} per view) in {:.2} s ({:.0} captures/s)",
        set.len(),
        set.bytes() as f64 / 1e6,
        a.size,
        a.size,
        secs,
        set.len() as f64 / secs.max(1e-9)
    );
    let mut hist = std::collections::BTreeMap::new();
    for r in &set.rows {
        *hist.entry(r.count).or_insert(0usize) += 1;
    }
    let parts: Vec<String> =
        hist.iter().map(|(c, n)| format!("{}:{n}", c.map(|c| c.to_string()).unwrap_or_else(|| "?".into()))).collect();
    println!("counts {}", parts.join(" "));
    if set.zoom != Zoom::NONE {
        println!(
            "zoom {} (dataset.json `{ZOOM_KEY}`): every view cut to the centred 1/{} of its square",
            set.zoom, set.zoom
        );
    }
    if let Some(crops) = &set.crops {
        let sides: Vec<String> = handcount_core::View::ALL
            .iter()
            .map(|v| format!("{} {:.0} %", v.name(), 100.0 * crops.0[v.index()].side))
            .collect();
        println!(
            "crops (dataset.json `{}`, from `handcount calibrate`): each camera's window, side of the shorter \
             side: {}",
            handcount::dataset::crop::CROPS_KEY,
            sides.join(", ")
        );
    } else if set.cropped_views > 0 {
        println!(
            "cut {} views to a smaller centred square (not square, or zoomed: the capture format's policy)",
            set.cropped_views
        );
    }
    if set.resized_views > 0 {
        println!("resized {} views to {}x{} (triangle filter)", set.resized_views, a.size, a.size);
    }
    if set.unlisted_folders > 0 {
        println!("ignored {} capture folders that labels.csv does not list", set.unlisted_folders);
    }
    if !set.skipped.is_empty() {
        println!("skipped {} bad captures:", set.skipped.len());
        for (name, why) in &set.skipped {
            println!("  {name}: {why}");
        }
    }
    Ok(())
}
