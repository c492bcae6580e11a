use handcount::train::select::FineTune;
use handcount::train::{TrainConfig, train_for};
use std::path::PathBuf;

/// Fine-tune a shipped model on a few hundred captures of your own cell, and
/// export its int8 blob: the one recipe for every shape.
///
/// Stage 1 goes on training the encoder with the contrastive loss on your
/// captures; stage 2 retrains the classifier, starting from the class
/// centroids of the new features (not from the inherited classifier, which
/// was fitted to another look). Both stages are budgeted in optimiser steps,
/// whatever the set's size, with a least number of passes over a larger set
/// (a set of 3,000 captures gets ten times the steps of one of 300: 16-38
/// minutes on two cores beside other runs), and each keeps its best epoch on
/// the run's held-out split (a seeded fifth of the captures) and stops early
/// when it has not improved for `--patience` epochs. If the run ends worse on that
/// split than the model it started from, it keeps the starting model and
/// says so. Then `model.hcm` is calibrated on the training captures (the
/// held-out fifth left out), with the model's own scores: the count prior
/// is the task's, given at run time (`count --prior`).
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
    #[arg(long, default_value_t = recipe().contrastive_steps)]
    contrastive_steps: usize,
    /// Optimiser steps of stage 2 (the classifier on the frozen encoder).
    #[arg(long, default_value_t = recipe().classifier_steps)]
    classifier_steps: usize,
    /// Learning rate of stage 1.
    #[arg(long, default_value_t = recipe().lr)]
    lr: f64,
    /// Learning rate of stage 2.
    #[arg(long, default_value_t = recipe().classifier_lr)]
    classifier_lr: f64,
    /// Optimiser steps of stage 3: encoder, head and classifier together,
    /// cross-entropy (0: no stage 3).
    #[arg(long, default_value_t = recipe().end_to_end_steps)]
    end_to_end_steps: usize,
    /// Learning rate of stage 3.
    #[arg(long, default_value_t = recipe().end_to_end_lr)]
    end_to_end_lr: f64,
    /// Warm-up steps at the start of each stage, then cosine decay.
    #[arg(long, default_value_t = recipe().warmup_steps)]
    warmup_steps: usize,
    /// A stage ends after this many epochs without a better held-out score.
    #[arg(long, default_value_t = recipe().patience)]
    patience: usize,
    /// Share of the captures held out for model selection (not trained on,
    /// not used to calibrate).
    #[arg(long, default_value_t = recipe().held_out_share)]
    held_out_share: f64,
    /// Seed of the held-out split, the augmentation and the sampling.
    #[arg(long, default_value_t = recipe().seed)]
    seed: u64,
    /// Folds of the exported blob's familiarity threshold (`handcount export
    /// --familiarity-folds`): out of fold, since a few hundred captures read
    /// their own distances small.
    #[arg(long, default_value_t = recipe().familiarity_folds)]
    familiarity_folds: usize,
    /// Stage 1's least epochs (passes over the training captures): a set
    /// larger than a few hundred captures gets more steps than
    /// --contrastive-steps.
    #[arg(long, default_value_t = recipe().min_epochs[0])]
    min_contrastive_epochs: usize,
    /// Stage 2's least epochs.
    #[arg(long, default_value_t = recipe().min_epochs[1])]
    min_classifier_epochs: usize,
    /// Shards of each batch, each on its own thread.
    #[arg(long, default_value_t = TrainConfig::default().run.replicas)]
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

/// The recipe's defaults (one place: [`FineTune::default`]).
fn recipe() -> FineTune {
    FineTune::default()
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let folder = super::train::RunFolder { out: &a.out, resume: a.resume, force: a.force, init: Some(&a.init) };
    folder.prepare()?;
    let recipe = FineTune {
        contrastive_steps: a.contrastive_steps,
        classifier_steps: a.classifier_steps,
        lr: a.lr,
        classifier_lr: a.classifier_lr,
        end_to_end_steps: a.end_to_end_steps,
        end_to_end_lr: a.end_to_end_lr,
        warmup_steps: a.warmup_steps,
        patience: a.patience,
        held_out_share: a.held_out_share,
        seed: a.seed,
        familiarity_folds: a.familiarity_folds,
        min_epochs: [a.min_contrastive_epochs, a.min_classifier_epochs],
    };
    let mut start = recipe.start(&a.init)?;
    start.run.replicas = a.replicas;
    // Bad options stop here, before any capture is read.
    start.check()?;
    let set = super::train::load_training_set(&a.data, start.view_size())?;
    let config = recipe.budget(start, set.len())?;
    let train_samples = config.train_samples(set.len());
    println!(
        "fine-tune on {train_samples} of {} captures ({} held out): stage 1 {} epochs ({} steps at {}), stage 2 {} \
         epochs ({} steps at {}), each ending after {} epochs without a better held-out score",
        set.len(),
        set.len() - train_samples,
        config.contrastive_epochs,
        config.steps_of_epochs(config.contrastive_epochs, train_samples, true),
        a.lr,
        config.classifier_epochs,
        config.steps_of_epochs(config.classifier_epochs, train_samples, false),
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
        a.out.join("model.hcm"),
        recipe.familiarity_folds,
    ))
}
