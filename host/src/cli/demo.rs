use anyhow::Context;
use handcount::dataset::simulate_to_dir;
use handcount::preview::{SheetOptions, contact_sheet};
use handcount::sim::{CountSpec, ObjectShape, SimConfig};
use std::path::PathBuf;

/// The main job, end to end on this machine: simulate a set of grasps of each
/// shape, report counts and occlusion, and draw a contact sheet of each.
///
/// (Once the shipped int8 models land, this also counts the grasps with them.)
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder: one dataset and one contact sheet per shape.
    #[arg(long, default_value = "handcount-demo")]
    out: PathBuf,
    /// Captures per shape.
    #[arg(long, default_value_t = 200)]
    n: usize,
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    println!("{:<9} {:>8} {:>22} {:>12}  sheet", "shape", "captures", "occluded (count >= 3)", "captures/s");
    for shape in ObjectShape::ALL {
        let dir = a.out.join(shape.name());
        let config = SimConfig { shape, n: a.n, seed: a.seed, counts: CountSpec::Paper, ..SimConfig::default() };
        let bar = super::progress_bar(a.n as u64, shape.name());
        let report = simulate_to_dir(&config, &dir, &bar).with_context(|| format!("writing {}", dir.display()))?;
        bar.finish_and_clear();
        let sheet_path = a.out.join(format!("{}.png", shape.name()));
        contact_sheet(&dir, &SheetOptions::default())?
            .save(&sheet_path)
            .with_context(|| format!("writing {}", sheet_path.display()))?;
        println!(
            "{:<9} {:>8} {:>21.1}% {:>12.0}  {}",
            shape.name(),
            report.captures,
            100.0 * report.occluded_share(3),
            report.captures as f64 / report.elapsed.as_secs_f64().max(1e-9),
            sheet_path.display()
        );
    }
    Ok(())
}
