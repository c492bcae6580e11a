use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::eval::metrics;
use handcount::train::{Backend, TrainConfig, load_model, predict};
use std::path::PathBuf;

/// Evaluate a model on any capture dataset: per-count accuracy, overall
/// accuracy, RMSE, over- and under-count rates, the confusion matrix.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A float model (`model.bpk` from `handcount train`).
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
}

/// The options a model was trained with, from the `train.json` beside it.
fn trained_config(model: &std::path::Path) -> anyhow::Result<TrainConfig> {
    let path = model.with_file_name("train.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: needed beside the model for its options", path.display()))?;
    let json: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    serde_json::from_value(json["config"].clone()).with_context(|| format!("{}: no training options", path.display()))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let config = trained_config(&a.model)?;
    let set = load(&a.data, &LoadOptions { size: config.view_size, ..LoadOptions::default() })?;
    let device = Backend::Flex.device();
    let classes = config.max_count + 1;
    let model = load_model(&a.model, classes, &device)?;
    let idx: Vec<usize> = (0..set.len()).collect();
    let pred = predict(&model, &set, &idx, &config, &device);
    let truth: Vec<u32> = set.rows.iter().map(|r| r.count.unwrap_or(0)).collect();
    let m = metrics(&truth, &pred, classes);
    print!("{}", m.table());
    if let Some(path) = &a.report {
        let mut json = serde_json::to_value(&m)?;
        json["model"] = serde_json::json!(a.model);
        json["data"] = serde_json::json!(a.data);
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.confusion {
        let title = format!("{} on {}", a.model.display(), a.data.display());
        m.confusion_image(&title).save(path).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
