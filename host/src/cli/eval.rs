use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::eval::metrics;
use handcount::quantize;
use handcount::train::{Backend, HeldOut, load_model, predict, trained_run};
use std::path::PathBuf;

/// Evaluate a model on any capture dataset: per-count accuracy, overall
/// accuracy, RMSE, over- and under-count rates, the confusion matrix.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A float model (`model.bpk` from `handcount train`) or an int8 blob
    /// (`.hcm` from `handcount export`, run by the no_std core).
    #[arg(long)]
    model: PathBuf,
    /// Dataset folder (capture format).
    #[arg(long)]
    data: PathBuf,
    /// Write the full report as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the confusion matrix as PNG.
    #[arg(long)]
    confusion: Option<PathBuf>,
    /// Score only the captures the model's training run held out (listed in
    /// the `train.json` beside the model); DATA must be that run's dataset.
    #[arg(long)]
    held_out: bool,
}

/// Score an int8 blob with the core.
fn run_blob(a: &Args) -> anyhow::Result<handcount::eval::Metrics> {
    anyhow::ensure!(!a.held_out, "--held-out needs a float model (its train.json lists the split)");
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = quantize::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let set =
        load(&a.data, &LoadOptions { size: model.view_side as u32, require_counts: true, ..LoadOptions::default() })?;
    quantize::core_metrics(&model, &set).map_err(anyhow::Error::msg)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.model.extension().is_some_and(|e| e == "hcm") {
        let m = run_blob(&a)?;
        return report(&a, &m);
    }
    let (config, held_out) = trained_run(&a.model)?;
    let set = load(&a.data, &LoadOptions { size: config.view_size, require_counts: true, ..LoadOptions::default() })?;
    let device = Backend::Flex.device();
    let classes = config.max_count + 1;
    let model = load_model(&a.model, classes, &device)?;
    let not_in_data = |what: String| {
        anyhow::anyhow!("held-out capture {what} is not in {} (is it the run's dataset?)", a.data.display())
    };
    let idx: Vec<usize> = match (a.held_out, held_out) {
        (false, _) => (0..set.len()).collect(),
        (true, HeldOut::Names(names)) => {
            let by_name: std::collections::HashMap<&str, usize> =
                set.rows.iter().enumerate().map(|(i, r)| (r.capture.as_str(), i)).collect();
            names
                .iter()
                .map(|c| by_name.get(c.as_str()).copied().ok_or_else(|| not_in_data(c.clone())))
                .collect::<anyhow::Result<_>>()?
        }
        (true, HeldOut::Indices(idx)) => idx
            .into_iter()
            .map(|i| if i < set.len() { Ok(i) } else { Err(not_in_data(format!("#{i}"))) })
            .collect::<anyhow::Result<_>>()?,
    };
    anyhow::ensure!(!idx.is_empty(), "no captures to score");
    let pred = predict(&model, &set, &idx, &config, &device);
    let truth: Vec<u32> = idx.iter().map(|&i| set.rows[i].count.unwrap_or(0)).collect();
    let m = metrics(&truth, &pred, classes);
    report(&a, &m)
}

fn report(a: &Args, m: &handcount::eval::Metrics) -> anyhow::Result<()> {
    print!("{}", m.table());
    if let Some(path) = &a.report {
        let mut json = serde_json::to_value(m)?;
        json["model"] = serde_json::json!(a.model);
        json["data"] = serde_json::json!(a.data);
        json["held_out_only"] = serde_json::json!(a.held_out);
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.confusion {
        let title = format!("{} on {}", a.model.display(), a.data.display());
        m.confusion_image(&title).save(path).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
