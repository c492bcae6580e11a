use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::train::data::Views;
use handcount::train::{Backend, Objective, TrainConfig, train};
use std::path::PathBuf;

/// Train a counting model on a capture dataset (Burn, CPU).
///
/// Stage 1 trains the CNN encoder and projection head with the supervised
/// contrastive loss on z' = z + w1*F(z) (F: DFT magnitude of the projection);
/// stage 2 freezes them and trains a dense classifier with cross-entropy.
/// Adam, lr 1e-3, batch 32, rare counts oversampled, seeded 9:1 split. Writes
/// a checkpoint after every epoch (`--resume` continues a killed run),
/// `model.bpk` and `train.json` into --out.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset folder (capture format).
    #[arg(long)]
    data: PathBuf,
    /// Run folder for checkpoints, the model and its report.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value = "supcon")]
    objective: Objective,
    /// Stage-1 epochs (contrastive).
    #[arg(long, default_value_t = 20)]
    contrastive_epochs: usize,
    /// Stage-2 epochs (classifier).
    #[arg(long, default_value_t = 8)]
    classifier_epochs: usize,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// SupCon temperature.
    #[arg(long, default_value_t = 0.1)]
    temperature: f32,
    /// Independently augmented copies of each capture in a stage-1 batch
    /// (SupCon's multi-view batches; 1 = each capture once).
    #[arg(long, default_value_t = 2)]
    contrastive_views: usize,
    /// w1 in z' = z + w1*F(z); 0 is plain SupCon.
    #[arg(long, default_value_t = 0.5)]
    fourier_weight: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest count the classifier predicts.
    #[arg(long, default_value_t = 5)]
    max: usize,
    #[arg(long, value_enum, default_value = "flex")]
    backend: Backend,
    /// Input: the four views tiled 2x2, or each view alone with the largest
    /// count taken (the paper's comparison).
    #[arg(long, value_enum, default_value = "tiled")]
    views: Views,
    /// Side of each view the model reads (views are resized to it).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Turn off augmentation (colour jitter, noise, per-view shifts).
    #[arg(long)]
    no_augment: bool,
    /// Continue from the run folder's last checkpoint.
    #[arg(long)]
    resume: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let set = load(&a.data, &LoadOptions { size: a.size, require_counts: true, skip_bad: false })?;
    println!("loaded {} captures from {} in {:.2} s", set.len(), a.data.display(), set.load_time.as_secs_f64());
    let config = TrainConfig {
        objective: a.objective,
        contrastive_epochs: a.contrastive_epochs,
        classifier_epochs: a.classifier_epochs,
        batch: a.batch,
        lr: a.lr,
        temperature: a.temperature,
        contrastive_views: a.contrastive_views,
        fourier_weight: a.fourier_weight,
        seed: a.seed,
        test_share: 0.1,
        augment: !a.no_augment,
        backend: a.backend,
        max_count: a.max,
        view_size: a.size,
        views: a.views,
    };
    let bar = super::progress_bar(0, "train");
    let report =
        train(&set, &config, &a.out, a.resume, &bar).with_context(|| format!("training into {}", a.out.display()))?;
    bar.finish_and_clear();
    let pct = |a: Option<f64>| a.map(|a| format!("{:6.2} %", 100.0 * a)).unwrap_or_else(|| "     -  ".into());
    for e in &report.history {
        println!(
            "stage {} epoch {:>3}  loss {:.4}  train acc {}  test acc {}  {:.1} s",
            e.stage,
            e.epoch,
            e.loss,
            pct(e.train_accuracy),
            pct(e.test_accuracy),
            e.seconds
        );
    }
    println!("wrote {} ({:.1} min)", report.model_path.display(), report.seconds / 60.0);
    Ok(())
}
