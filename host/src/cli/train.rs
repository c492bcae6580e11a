use anyhow::Context;
use handcount::baselines::loss::CountLoss;
use handcount::baselines::{BaselineConfig, Method};
use handcount::dataset::{LoadOptions, load};
use handcount::sim::{CountSpec, ObjectShape, Randomize};
use handcount::train::data::{DensityMass, Views};
use handcount::train::source::SimulatedData;
use handcount::train::{Backend, Objective, Pooling, RunOptions, Schedule, TrainConfig, train_for};
use std::path::PathBuf;

/// Train a counting model (Burn, CPU), on a capture dataset or on fresh
/// simulated captures every epoch.
///
/// Stage 1 trains the CNN encoder and projection head with the supervised
/// contrastive loss on z' = z + w1*F(z) (F: DFT magnitude of the projection);
/// stage 2 freezes them and trains a dense classifier with cross-entropy;
/// an optional stage 3 fine-tunes everything end to end. Adam, batch 32,
/// each count drawn equally often. From a folder: a seeded 9:1 split. From
/// the simulator (`--simulate SHAPE`): every epoch a new balanced set made on
/// a background thread while the last one trains, and a fixed held-out set of
/// its own seed. Each batch is split over `--replicas` threads. Writes a
/// checkpoint after every epoch (`--resume` continues a killed run and repeats
/// what the uninterrupted run would have done), `model.bpk`, `train.json` and
/// `curves.png` into --out.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset folder (capture format) to train on.
    #[arg(long, required_unless_present = "simulate", conflicts_with = "simulate")]
    data: Option<PathBuf>,
    /// Train on fresh simulated captures of this shape instead of a folder.
    #[arg(long, value_enum)]
    simulate: Option<ObjectShape>,
    /// Fresh simulated captures per epoch (with --simulate), counts balanced.
    #[arg(long, default_value_t = sim().captures_per_epoch)]
    captures_per_epoch: usize,
    /// Seed of the simulated training stream.
    #[arg(long, default_value_t = sim().seed)]
    sim_seed: u64,
    /// Captures in the fixed simulated held-out set (with --simulate).
    #[arg(long, default_value_t = sim().held_out_captures)]
    held_out_captures: usize,
    /// Seed of the simulated held-out set (keep it apart from your test seeds).
    #[arg(long, default_value_t = sim().held_out_seed)]
    held_out_seed: u64,
    /// Count distribution of the simulated held-out set.
    #[arg(long, default_value_t = sim().held_out_counts)]
    held_out_counts: CountSpec,
    /// Domain randomisation of the simulated training captures: `none`,
    /// `all`, or some of clutter,texture,light,camera,material,blur,noise,jpeg,hand,framing,backdrop
    /// (`handcount simulate --help`). The held-out set stays standard.
    #[arg(long, default_value_t = sim().randomize)]
    randomize: Randomize,
    /// Run folder for checkpoints, the model and its report.
    #[arg(long)]
    out: PathBuf,
    /// Which counting method to train: the contrastive model (the product,
    /// exported to int8 and run by the core) or one of the paper's baselines
    /// (float only, trained end to end for --epochs; docs/COMPARISON.md).
    /// Of the flags below the baselines read --batch, --lr, --schedule,
    /// --warmup-steps, --replicas, --seed, --max, --size and --no-augment;
    /// the transformer and tactile-images also --loss, the tactile MLP
    /// --objective (supcon, with --temperature and --fourier-weight, or
    /// cross-entropy). density and detector need --simulate.
    #[arg(long, value_enum, default_value_t = Method::Contrastive)]
    method: Method,
    /// The transformer's loss (default: the paper's error-sensitive loss,
    /// as docs/COMPARISON.md reads it).
    #[arg(long, value_enum)]
    loss: Option<CountLoss>,
    /// A baseline's epochs (its one stage).
    #[arg(long)]
    epochs: Option<usize>,
    /// The contrastive model's objective (and the tactile MLP's recipe).
    #[arg(long, value_enum, default_value_t = recipe().objective)]
    objective: Objective,
    /// Stage-1 epochs (contrastive).
    #[arg(long, default_value_t = recipe().contrastive_epochs)]
    contrastive_epochs: usize,
    /// Stage-2 epochs (classifier).
    #[arg(long, default_value_t = recipe().classifier_epochs)]
    classifier_epochs: usize,
    /// Stage-3 epochs: encoder, head and classifier fine-tuned end to end
    /// with cross-entropy at --finetune-lr (0: no stage 3).
    #[arg(long, default_value_t = recipe().finetune_epochs)]
    finetune_epochs: usize,
    #[arg(long, default_value_t = recipe().finetune_lr)]
    finetune_lr: f64,
    /// Hard-count mining: draw count c in proportion to the c-th weight in
    /// every stage-1 epoch (as 1,1,1,2,2,2: the threes, fours and fives
    /// twice as often), instead of each count equally often; the classifier
    /// stages stay balanced.
    #[arg(long, value_delimiter = ',')]
    count_weights: Option<Vec<f64>>,
    /// Learning rate over each stage: constant, or warm-up then cosine decay.
    #[arg(long, value_enum, default_value_t = recipe().run.schedule)]
    schedule: Schedule,
    /// Warm-up steps at the start of each stage (cosine schedule).
    #[arg(long, default_value_t = recipe().run.warmup_steps)]
    warmup_steps: usize,
    /// Shards of each batch, each on its own thread (2 uses both cores here).
    #[arg(long, default_value_t = recipe().run.replicas)]
    replicas: usize,
    #[arg(long, default_value_t = recipe().run.batch)]
    batch: usize,
    #[arg(long, default_value_t = recipe().run.lr)]
    lr: f64,
    /// SupCon temperature.
    #[arg(long, default_value_t = recipe().temperature)]
    temperature: f32,
    /// Independently augmented copies of each capture in a stage-1 batch
    /// (SupCon's multi-view batches; 1 = each capture once).
    #[arg(long, default_value_t = recipe().contrastive_views)]
    contrastive_views: usize,
    /// SupCon memory: rows of z' from this many earlier stage-1 rows of the
    /// epoch join each batch's loss as further keys, without gradient
    /// (cross-batch memory; more positives and negatives of the rare counts
    /// per step for one small matrix product; 0 = none). Emptied at each
    /// epoch, so --resume still repeats the run.
    #[arg(long, default_value_t = recipe().memory)]
    memory: usize,
    /// Weight of an auxiliary loss in stage 1 (0 = none): a 1x1 head on the
    /// encoder's last map learns where the simulated objects are in each
    /// view (a density map of their centres), so the encoder learns to find
    /// objects, not only the count. Needs --simulate; the head is training
    /// only, the saved model and its blob are the usual network.
    #[arg(long, default_value_t = recipe().density_weight)]
    density_weight: f32,
    /// What the density target sums to: `view` gives each object its mass
    /// in every view it shows in (an object seen in three views counts
    /// three times; the shipped models), `object` shares it among those
    /// views, so the map sums to the count; `scene` keeps the `view` map
    /// and adds each object once on a 4x4x4 grid of the space the cameras
    /// look at, predicted by a small dense head from what the projection
    /// head reads, so the views must be associated (it sums to the count).
    #[arg(long, value_enum, default_value_t = recipe().density_mass)]
    density_mass: DensityMass,
    #[arg(long, help = from_init("w1 in z' = z + w1*F(z); 0 is plain SupCon", recipe().net.fourier_weight))]
    fourier_weight: Option<f32>,
    #[arg(long, default_value_t = recipe().run.seed)]
    seed: u64,
    #[arg(long, help = from_init("Largest count the classifier predicts", recipe().max_count()))]
    max: Option<usize>,
    /// CPU backend: flex (Burn's pure-Rust one, fast here) or ndarray (needs
    /// handcount built with `--features ndarray`).
    #[arg(long, value_enum, default_value_t = recipe().backend)]
    backend: Backend,
    /// Input: the four views tiled 2x2, or each view alone with the largest
    /// count taken (the paper's comparison).
    #[arg(long, value_enum, default_value_t = recipe().views)]
    views: Views,
    #[arg(long, help = from_init("Side of each view the model reads (views are resized to it)", recipe().view_size()))]
    size: Option<u32>,
    #[arg(long, value_delimiter = ',', help = from_init(
        "Channels of the stem and the three residual stages, comma-separated. The stem's width sizes the core's \
         arena (RAM); wider later stages cost flash (int8 weights) and time, little RAM (docs/TRAINING.md)",
        list(&recipe().net.widths),
    ))]
    widths: Option<Vec<usize>>,
    #[arg(long, value_delimiter = ',', help = from_init(
        "Residual blocks at stride 1 after each of the three down blocks, comma-separated (0,0,0: the paper's \
         three-block encoder). Each costs two 3x3 convolutions and a 1x1 at its stage's width: flash, plan \
         channels (`verify` refuses a blob over the core's plan) and inference time; RAM stays. `handcount \
         export` takes them (the core's block shape)",
        list(&recipe().net.depth()),
    ))]
    depth: Option<Vec<usize>>,
    #[arg(long, value_enum, help = from_init(
        "How the encoder's last map is pooled for the head: global (one average over the tiled image, the \
         paper's) or per-view (one per view, concatenated, so the head can tell the views apart) or spatial (no \
         pool: every cell of a narrowed last map, so the head sees where each thing is in each view) or attention \
         (a transformer block across the cells before the average). `handcount export` takes global and spatial; \
         per-view and attention are float only (docs/TRAINING.md)",
        clap::ValueEnum::to_possible_value(&Pooling::of(&recipe().net).unwrap_or_default())
            .map_or(String::new(), |v| v.get_name().to_owned()),
    ))]
    pooling: Option<Pooling>,
    /// Turn off augmentation (colour jitter, noise, per-view shifts).
    #[arg(long)]
    no_augment: bool,
    /// Start from a trained model (model.bpk, with its train.json beside it)
    /// instead of fresh weights: every stage then continues from it (give
    /// stage-1 epochs to go on training the encoder on new captures, 0 to
    /// retrain only the classifier or fine-tune). Use a new --sim-seed so that
    /// no capture the model trained on is drawn again. The run's report
    /// compares both models on the held-out captures.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Continue from the run folder's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Train this many epochs (over all stages) in this process, then stop;
    /// `--resume` continues. For sessions shorter than the run.
    #[arg(long)]
    stop_after_epochs: Option<usize>,
    /// Start over in an --out that already holds a run, replacing it.
    #[arg(long, conflicts_with = "resume")]
    force: bool,
}

/// The recipe the flags default to (one place: [`TrainConfig::default`]).
fn recipe() -> TrainConfig {
    TrainConfig::default()
}

/// Help for a network-shape option: it defaults to the `--init` model's
/// value (that model's weights fit no other shape), else the recipe's. The
/// shape options carry their help as `help = from_init(..)`, not as doc
/// comments, so that the recipe's default is written in one place.
fn from_init(what: &str, recipe: impl std::fmt::Display) -> String {
    format!("{what} [default: the --init model's, else {recipe}]")
}

fn list(v: &[usize]) -> String {
    v.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(",")
}

/// The simulated stream's defaults ([`SimulatedData::new`]).
fn sim() -> SimulatedData {
    SimulatedData::new(ObjectShape::Sphere)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let simulate = a.simulate.map(|shape| SimulatedData {
        shape,
        captures_per_epoch: a.captures_per_epoch,
        seed: a.sim_seed,
        held_out_captures: a.held_out_captures,
        held_out_seed: a.held_out_seed,
        held_out_counts: a.held_out_counts.clone(),
        randomize: a.randomize,
    });
    let run = RunOptions {
        batch: a.batch,
        lr: a.lr,
        schedule: a.schedule,
        warmup_steps: a.warmup_steps,
        seed: a.seed,
        test_share: recipe().run.test_share,
        augment: !a.no_augment,
        simulate,
        replicas: a.replicas,
    };
    if a.method != Method::Contrastive {
        let config = BaselineConfig {
            method: a.method,
            loss: a.loss.unwrap_or(if a.method == Method::Transformer {
                CountLoss::ErrorSensitive
            } else {
                CountLoss::CrossEntropy
            }),
            // Only the tactile MLP has two recipes; the others train with their loss.
            objective: if a.method == Method::Tactile { a.objective } else { Objective::CrossEntropy },
            temperature: a.temperature,
            fourier_weight: a.fourier_weight.unwrap_or(recipe().net.fourier_weight),
            epochs: a.epochs.with_context(|| format!("--method {:?} needs --epochs", a.method).to_lowercase())?,
            weight_decay: handcount::baselines::WEIGHT_DECAY,
            max_count: a.max.unwrap_or(recipe().max_count()),
            view_size: a.size.unwrap_or(recipe().view_size()),
            run,
        };
        anyhow::ensure!(
            a.loss.is_none() || matches!(a.method, Method::Transformer | Method::TactileImages),
            "--loss is for --method transformer and tactile-images (the others have a loss of their own)"
        );
        config.check()?;
        return train_run(&a, config.view_size, |set, bar| {
            handcount::baselines::train(set, &config, &a.out, a.resume, bar, a.stop_after_epochs)
        });
    }
    if a.loss.is_some() || a.epochs.is_some() {
        use clap::ValueEnum;
        let baselines: Vec<String> = Method::value_variants()
            .iter()
            .filter(|m| **m != Method::Contrastive)
            .filter_map(|m| m.to_possible_value().map(|v| v.get_name().to_owned()))
            .collect();
        anyhow::bail!(
            "--loss and --epochs are for the baselines (--method {}); the contrastive model's epochs are \
             --contrastive-epochs and --classifier-epochs",
            baselines.join(", ")
        );
    }
    // The network (classes, view side, widths, depth, head, Fourier weight)
    // is the --init model's, else the recipe's, with the shape flags given
    // applied: a value that differs from the --init model's is refused by
    // the run (its weights fit no other shape).
    let inherited = match &a.init {
        Some(path) => {
            handcount::train::model::saved_config(path).with_context(|| format!("--init {}", path.display()))?
        }
        None => None,
    };
    let mut net = inherited.unwrap_or(recipe().net);
    if let Some(max) = a.max {
        net.classes = max.saturating_add(1);
    }
    if let Some(size) = a.size {
        net.view_size = size as usize;
    }
    if let Some(w) = &a.widths {
        net.widths = w.as_slice().try_into().context("--widths takes four numbers, as 16,24,48,64")?;
    }
    if let Some(d) = &a.depth {
        let d: [usize; 3] = d.as_slice().try_into().context("--depth takes three numbers, as 0,0,1")?;
        net.extra_blocks = (d != [0; 3]).then_some(d);
    }
    if let Some(w) = a.fourier_weight {
        net.fourier_weight = w;
    }
    if let Some(p) = a.pooling {
        net = p.apply(net);
    }
    let config = TrainConfig {
        net,
        run,
        objective: a.objective,
        contrastive_epochs: a.contrastive_epochs,
        classifier_epochs: a.classifier_epochs,
        temperature: a.temperature,
        contrastive_views: a.contrastive_views,
        backend: a.backend,
        views: a.views,
        finetune_epochs: a.finetune_epochs,
        finetune_lr: a.finetune_lr,
        init: a.init.clone(),
        memory: a.memory,
        density_weight: a.density_weight,
        density_mass: a.density_mass,
        count_weights: a.count_weights.clone(),
        ..recipe()
    };
    // Bad options stop here, before any data is read or simulated.
    config.check()?;
    train_run(&a, config.view_size(), |set, bar| train_for(set, &config, &a.out, a.resume, bar, a.stop_after_epochs))
}

/// The run folder prepared (refused when it holds a run, unless --resume or
/// --force), the data loaded (views resized to `view_size`), `train` run on
/// it, and its epochs reported.
fn train_run(
    a: &Args,
    view_size: u32,
    train: impl FnOnce(
        Option<&handcount::dataset::Dataset>,
        &indicatif::ProgressBar,
    ) -> anyhow::Result<handcount::train::TrainReport>,
) -> anyhow::Result<()> {
    let folder = RunFolder { out: &a.out, resume: a.resume, force: a.force, init: a.init.as_deref() };
    folder.prepare()?;
    let set = match &a.data {
        Some(dir) => Some(load_training_set(dir, view_size)?),
        None => None,
    };
    folder.run(set.as_ref(), train).map(|_| ())
}

/// A training run's folder and how to treat a run already in it.
pub(crate) struct RunFolder<'a> {
    pub out: &'a std::path::Path,
    pub resume: bool,
    pub force: bool,
    pub init: Option<&'a std::path::Path>,
}

/// A labelled capture folder loaded as training reads it (views resized to `view_size`).
pub(crate) fn load_training_set(dir: &std::path::Path, view_size: u32) -> anyhow::Result<handcount::dataset::Dataset> {
    let set = load(dir, &LoadOptions { size: view_size, require_counts: true, skip_bad: false })?;
    println!("loaded {} captures from {} in {:.2} s", set.len(), dir.display(), set.load_time.as_secs_f64());
    Ok(set)
}

impl RunFolder<'_> {
    /// Refuses a folder that holds a run unless resuming or forcing; with
    /// force, removes the replaced run's files.
    pub(crate) fn prepare(&self) -> anyhow::Result<()> {
        use handcount::train::run_files;
        let earlier = [run_files::CHECKPOINT, run_files::MODEL].into_iter().find(|f| self.out.join(f).exists());
        if let (Some(file), false, false) = (earlier, self.resume, self.force) {
            anyhow::bail!(
                "{} already holds a training run ({file}): pass --resume to continue it, or --force to start over \
                 and replace it",
                self.out.display()
            );
        }
        if self.force {
            // Nothing of the replaced run may outlive it beside the new one.
            for file in run_files::ALL {
                let path = self.out.join(file);
                if path.exists() {
                    std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
                }
            }
        }
        Ok(())
    }

    /// `train` run under a progress bar, its epochs and outcome printed.
    pub(crate) fn run(
        &self,
        set: Option<&handcount::dataset::Dataset>,
        train: impl FnOnce(
            Option<&handcount::dataset::Dataset>,
            &indicatif::ProgressBar,
        ) -> anyhow::Result<handcount::train::TrainReport>,
    ) -> anyhow::Result<handcount::train::TrainReport> {
        let bar = super::progress_bar(0, "train");
        let report = train(set, &bar).with_context(|| format!("training into {}", self.out.display()))?;
        bar.finish_and_clear();
        for e in &report.history {
            println!("{}", handcount::train::epoch_line(e));
        }
        if !report.finished {
            println!(
                "stopped after {} epochs as asked; continue with the same options and --resume ({})",
                report.history.len(),
                report.model_path.display()
            );
            return Ok(report);
        }
        for b in &report.kept_epochs {
            println!(
                "stage {}: kept epoch {}, its best on the held-out split ({:.2} %)",
                b.stage,
                b.epoch,
                100.0 * b.score
            );
        }
        if let Some(c) = report.init_comparison {
            let pct = |a: f64| 100.0 * a;
            let init = self.init.map_or(String::new(), |p| p.display().to_string());
            if report.kept_start {
                println!(
                    "the run ended worse on its held-out captures than the model it started from ({:.2} % -> {:.2} \
                     %): its model is that starting model, {init}, unchanged",
                    pct(c.before),
                    pct(c.after),
                );
            } else if c.worse() {
                println!(
                    "WARNING: this run made the model worse on its held-out captures: {:.2} % -> {:.2} %; the \
                     starting model {init} is unchanged",
                    pct(c.before),
                    pct(c.after),
                );
            } else {
                println!("held-out accuracy {:.2} % at the start (--init), {:.2} % now", pct(c.before), pct(c.after));
            }
        }
        println!("wrote {} ({:.1} min)", report.model_path.display(), report.seconds / 60.0);
        Ok(report)
    }
}
