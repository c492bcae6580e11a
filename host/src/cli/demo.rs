use anyhow::Context;
use handcount::dataset::{LoadOptions, load, prepare_output, simulate_to_dir};
use handcount::eval::inference;
use handcount::preview::{SheetOptions, contact_sheet};
use handcount::sim::{CountSpec, ObjectShape, SimConfig};
use std::path::PathBuf;

/// The main job, end to end on this machine: simulate a set of grasps of each
/// shape (a seed no shipped model was trained on), count them with the shipped
/// int8 model for that shape (`models/<shape>.hcm`) run by the no_std core, and
/// print the accuracy table; a contact sheet and a confusion matrix per shape
/// go to --out.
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
    /// Folder of shipped models, one subfolder per shape.
    #[arg(long, default_value = "models")]
    models: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    println!(
        "{:<9} {:>8} {:>10} {:>10} {:>9} {:>7} {:>7} {:>7}  sheet / confusion",
        "shape", "captures", "occluded", "sim cap/s", "accuracy", "RMSE", "over", "under"
    );
    for shape in ObjectShape::ALL {
        let dir = a.out.join(shape.name());
        let config = SimConfig { shape, n: a.n, seed: a.seed, counts: CountSpec::Paper, ..SimConfig::default() };
        // A demo run replaces its own earlier datasets, and nothing else.
        prepare_output(&dir, true)?;
        let bar = super::progress_bar(a.n as u64, shape.name());
        let report = simulate_to_dir(&config, &dir, &bar).with_context(|| format!("writing {}", dir.display()))?;
        bar.finish_and_clear();
        let sheet_path = a.out.join(format!("{}.png", shape.name()));
        contact_sheet(&dir, &SheetOptions::default())?
            .save(&sheet_path)
            .with_context(|| format!("writing {}", sheet_path.display()))?;
        let occluded = format!("{:.1} %", 100.0 * report.occluded_share(3));
        let rate = report.captures as f64 / report.elapsed.as_secs_f64().max(1e-9);
        let model_path = a.models.join(format!("{}.hcm", shape.name()));
        let counted = if model_path.is_file() {
            let bytes = std::fs::read(&model_path).with_context(|| format!("reading {}", model_path.display()))?;
            let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", model_path.display()))?;
            let set = load(&dir, &LoadOptions { size: model.view_side as u32, ..LoadOptions::default() })?;
            // The sets hold the paper's bin, so the blob decides under its prior.
            let prior = match model.scores.takes_a_prior() {
                true => handcount::eval::prior::for_blob(&CountSpec::Paper, &model, Some(shape))?,
                false => handcount_core::decide::Prior::UNIFORM,
            };
            let m = inference::core_metrics(&model, &set, &prior)?;
            let confusion_path = a.out.join(format!("{}-confusion.png", shape.name()));
            m.confusion_image(&format!("{} int8, {} grasps", shape.name(), set.len()))
                .save(&confusion_path)
                .with_context(|| format!("writing {}", confusion_path.display()))?;
            let pct = |x: f64| format!("{:.1} %", 100.0 * x);
            format!(
                "{:>9} {:>7.3} {:>7} {:>7}  {} / {}",
                pct(m.accuracy),
                m.rmse,
                pct(m.over_count_rate),
                pct(m.under_count_rate),
                sheet_path.display(),
                confusion_path.display()
            )
        } else {
            format!(
                "{:>9} {:>7} {:>7} {:>7}  {} (no {})",
                "-",
                "-",
                "-",
                "-",
                sheet_path.display(),
                model_path.display()
            )
        };
        println!("{:<9} {:>8} {:>10} {:>10.0} {counted}", shape.name(), report.captures, occluded, rate);
    }
    Ok(())
}
