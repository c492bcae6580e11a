use anyhow::Context;
use handcount::sim::CountSpec;
use handcount::train::select::Selection;
use handcount::train::{TrainConfig, train_for};
use std::path::PathBuf;

/// Fine-tune a shipped model on a few hundred captures of your own cell, and
/// export its int8 blob: the one recipe for every shape.
///
/// Stage 1 goes on training the encoder with the contrastive loss on your
/// captures; stage 2 retrains the classifier, starting from the class
/// centroids of the new features (not from the inherited classifier, which
/// was fitted to another look). Both stages are budgeted in optimiser steps,
/// whatever the set's size, and each keeps its best epoch on the run's
/// held-out split (a seeded fifth of the captures) and stops early when it
/// has not improved for `--patience` epochs. If the run ends worse on that
/// split than the model it started from, it keeps the starting model and
/// says so. Then `model.hcm` is calibrated on the training captures (the
/// held-out fifth left out) with the count prior `--prior`.
///
/// Writes into --out what `handcount train` writes (`model.bpk`,
/// `train.json`, `curves.png`, checkpoints: `--resume` continues a killed
/// run) and `model.hcm`. Score it on captures the run never saw: `handcount
/// eval --model OUT/model.hcm --data TEST`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Your labelled captures (capture format; a few hundred, every count you
    /// will meet).
    #[arg(long)]
    data: PathBuf,
    /// The model to start from, e.g. models/sphere/model.bpk.
    #[arg(long)]
    init: PathBuf,
    /// Run folder.
    #[arg(long)]
    out: PathBuf,
    /// Optimiser steps of stage 1 (the encoder, contrastive loss).
    #[arg(long, default_value_t = RECIPE.contrastive_steps)]
    contrastive_steps: usize,
    /// Optimiser steps of stage 2 (the classifier on the frozen encoder).
    #[arg(long, default_value_t = RECIPE.classifier_steps)]
    classifier_steps: usize,
    /// Learning rate of stage 1 (low: the encoder moves from a trained one).
    #[arg(long, default_value_t = RECIPE.lr)]
    lr: f64,
    /// Learning rate of stage 2.
    #[arg(long, default_value_t = RECIPE.classifier_lr)]
    classifier_lr: f64,
    /// Warm-up steps at the start of each stage, then cosine decay.
    #[arg(long, default_value_t = RECIPE.warmup_steps)]
    warmup_steps: usize,
    /// A stage ends after this many epochs without a better held-out score.
    #[arg(long, default_value_t = RECIPE.patience)]
    patience: usize,
    /// Share of the captures held out for model selection (not trained on,
    /// not used to calibrate).
    #[arg(long, default_value_t = RECIPE.held_out_share)]
    held_out_share: f64,
    /// Seed of the held-out split, the augmentation and the sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Count frequencies the blob's scores assume (`paper`, `balanced`, or
    /// weights `w0,w1,...`; `handcount export --help`).
    #[arg(long, default_value_t = CountSpec::Paper)]
    prior: CountSpec,
    /// Shards of each batch, each on its own thread.
    #[arg(long, default_value_t = TrainConfig::default().replicas)]
    replicas: usize,
    /// Write the float model only (no model.hcm): for sweeping the recipe.
    #[arg(long)]
    no_export: bool,
    /// Continue the run folder's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Start over in an --out that already holds a run, replacing it.
    #[arg(long, conflicts_with = "resume")]
    force: bool,
}

/// The fine-tune recipe's defaults, in one place (docs/lab/fine-tune.md has
/// the runs that chose them).
pub struct Recipe {
    pub contrastive_steps: usize,
    pub classifier_steps: usize,
    pub lr: f64,
    pub classifier_lr: f64,
    pub warmup_steps: usize,
    pub patience: usize,
    pub held_out_share: f64,
}

pub const RECIPE: Recipe = Recipe {
    contrastive_steps: 300,
    classifier_steps: 600,
    lr: 3e-4,
    classifier_lr: 3e-3,
    warmup_steps: 20,
    patience: 10,
    held_out_share: 0.2,
};

pub fn run(a: Args) -> anyhow::Result<()> {
    let net = handcount::train::model::saved_config(&a.init)
        .with_context(|| format!("--init {}", a.init.display()))?
        .with_context(|| {
        format!("--init {}: no train.json beside it to say the network's shape", a.init.display())
    })?;
    anyhow::ensure!(
        (0.05..0.5).contains(&a.held_out_share),
        "--held-out-share {} is out of range 0.05..0.5 (selection needs a held-out split, training the rest)",
        a.held_out_share
    );
    let mut config = TrainConfig {
        lr: a.lr,
        classifier_lr: Some(a.classifier_lr),
        warmup_steps: a.warmup_steps,
        seed: a.seed,
        test_share: a.held_out_share,
        replicas: a.replicas,
        max_count: net.classes - 1,
        view_size: net.view_size as u32,
        widths: net.widths,
        depth: net.depth(),
        fourier_weight: net.fourier_weight,
        pooling: handcount::train::Pooling::of(&net).unwrap_or(TrainConfig::default().pooling),
        finetune_epochs: 0,
        init: Some(a.init.clone()),
        selection: Selection { patience: a.patience, centroid_classifier: true, keep_better: true },
        ..TrainConfig::default()
    };
    let folder = super::train::RunFolder { out: &a.out, resume: a.resume, force: a.force, init: Some(&a.init) };
    folder.prepare()?;
    let set = super::train::load_training_set(&a.data, config.view_size)?;
    let train_samples = config.train_samples(set.len());
    config.contrastive_epochs = config.epochs_for_steps(a.contrastive_steps, train_samples, true);
    config.classifier_epochs = config.epochs_for_steps(a.classifier_steps, train_samples, false);
    config.check()?;
    println!(
        "fine-tune on {train_samples} of {} captures ({} held out): stage 1 {} epochs ({} steps at {}), stage 2 {} \
         epochs ({} steps at {}), each ending after {} epochs without a better held-out score",
        set.len(),
        set.len() - train_samples,
        config.contrastive_epochs,
        a.contrastive_steps,
        a.lr,
        config.classifier_epochs,
        a.classifier_steps,
        a.classifier_lr,
        a.patience
    );
    let report = folder.run(Some(&set), |set, bar| train_for(set, &config, &a.out, a.resume, bar, None))?;
    if !report.finished || a.no_export {
        return Ok(());
    }
    super::export::run(super::export::Args::defaults(
        report.model_path.clone(),
        a.data.clone(),
        Some(a.prior.clone()),
        a.out.join("model.hcm"),
    ))
}
