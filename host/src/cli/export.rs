use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::eval::inference::parse;
use handcount::quantize::{Trained, export, int8::Calibration};
use std::path::PathBuf;

/// Quantize a trained float model to an int8 blob (`.hcm`) for the core.
///
/// Batch norm is folded into the layers, channel ranges are equalized across
/// layers, activation ranges are taken on calibration captures (any labelled
/// or unlabelled set kept apart from the test sets; a folder run's held-out
/// split is left out of its own data), weights are
/// quantized per output channel, biases are corrected for the mean shift int8
/// causes, and the blob is written with a CRC (layout: the `handcount_core::blob` docs; numeric contract:
/// the `handcount_core::quant` docs). The blob is parsed back by the core
/// before the command reports success. It carries the model's own scores,
/// as trained on balanced counts, and the objects of the calibration set's
/// `shape` column: the task's count prior is given at run time (`count
/// --prior`, the images' `prior=`).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A float model (`model.bpk`, `train.json` beside it).
    #[arg(long)]
    model: PathBuf,
    /// Capture dataset to calibrate on.
    #[arg(long)]
    calibration: PathBuf,
    /// Calibration captures, spread evenly over the dataset.
    #[arg(long, default_value_t = Calibration::default().captures)]
    captures: usize,
    /// Each activation range is this quantile of the per-capture extremes
    /// (1 = the widest seen).
    #[arg(long, default_value_t = Calibration::default().quantile)]
    quantile: f64,
    /// How each activation range is narrowed inside that: `least-squares`
    /// picks the range with the least mean square quantization error on the
    /// calibration values (clipping the rare tail), `none` keeps it.
    #[arg(long, value_enum, default_value_t = Clip::of(&Calibration::default()))]
    clip: Clip,
    /// Sweeps of empirical bias correction: layer by layer, the int8
    /// reference runs on the calibration captures and each channel's mean
    /// offset from the float network comes off its bias (0: only the
    /// analytic correction of the weights' rounding). One sweep takes about
    /// as long as 11 reference passes over the calibration captures.
    #[arg(long, default_value_t = Calibration::default().bias_passes)]
    bias_passes: usize,
    /// Cross-layer range equalization, 0..=1: each channel of an activation
    /// tensor is scaled by (widest channel's range / its range)^this, the
    /// layers reading it by the inverse (the float network computes the same
    /// function), so narrow channels get more of the tensor's 256 steps
    /// (0: off).
    #[arg(long, default_value_t = Calibration::default().equalize, value_parser = equalize_strength)]
    equalize: f32,
    /// Share of the calibration captures flagged unfamiliar by the
    /// familiarity threshold stored in the blob (a number in 0..0.5). The
    /// blob stores each count's centroid of the pooled encoder features over
    /// the calibration set's labelled captures, with a weight per feature
    /// (each feature's spread within the count), and the weighted distance
    /// that leaves this share of them farther from their nearest centroid;
    /// the core flags a capture farther than that `unfamiliar` (an unlabelled
    /// set gives no statistics).
    #[arg(long, default_value_t = Calibration::default().unfamiliar_share, value_parser = unfamiliar_share)]
    unfamiliar_share: f64,
    /// Labelled captures to measure the familiarity statistics on instead
    /// of the calibration set (which still sets the int8 ranges): a set
    /// that holds every count the task meets often enough (a paper-count
    /// set holds a few dozen fours and fives, whose spread it then barely
    /// knows, so a balanced task's crowded hands come out unfamiliar).
    #[arg(long)]
    familiarity_data: Option<PathBuf>,
    /// Take the familiarity threshold on out-of-fold distances: each
    /// capture's distance from statistics fitted on the other folds (1: on
    /// the captures the statistics were fitted on). A set of a few hundred
    /// captures reads its own distances small, so new captures of the same
    /// cell come out flagged more often than `--unfamiliar-share`.
    #[arg(long, default_value_t = Calibration::default().familiarity_folds, value_parser = familiarity_folds)]
    familiarity_folds: usize,
    /// Where to write the blob.
    #[arg(long)]
    out: PathBuf,
    /// Overwrite `--out` if it exists.
    #[arg(long)]
    force: bool,
}

/// `--unfamiliar-share`: a number in 0..0.5.
fn unfamiliar_share(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if (0.0..0.5).contains(&v) { Ok(v) } else { Err(format!("{s}: the share is a number from 0 to below 0.5")) }
}

/// `--familiarity-folds`: 1..=20.
fn familiarity_folds(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(k @ 1..=20) => Ok(k),
        _ => Err(format!("{s:?}: a whole number of folds in 1..=20")),
    }
}

/// `--equalize`: a number in 0..=1 (NaN and the rest refused).
fn equalize_strength(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e| format!("{e}"))?;
    if (0.0..=1.0).contains(&v) { Ok(v) } else { Err(format!("{s}: the strength is a number from 0 to 1")) }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clip {
    LeastSquares,
    None,
}

impl Clip {
    /// The clip `options` ask for.
    fn of(options: &Calibration) -> Clip {
        if options.least_squares { Clip::LeastSquares } else { Clip::None }
    }
}

impl Args {
    /// The export of `model` calibrated on `calibration`, every quantizer
    /// option at its default but the familiarity threshold's folds (what
    /// `handcount fine-tune` writes).
    pub(crate) fn defaults(model: PathBuf, calibration: PathBuf, out: PathBuf, familiarity_folds: usize) -> Args {
        let c = Calibration::default();
        Args {
            model,
            calibration,
            captures: c.captures,
            quantile: c.quantile,
            clip: Clip::of(&c),
            bias_passes: c.bias_passes,
            equalize: c.equalize,
            unfamiliar_share: c.unfamiliar_share,
            familiarity_data: None,
            familiarity_folds,
            out,
            // The fine-tune's own run folder, checked by its `--force` / `--resume`.
            force: true,
        }
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.out.exists() && !a.force {
        anyhow::bail!("{} exists (use --force to overwrite it)", a.out.display());
    }
    let (config, _) = handcount::train::trained_run(&a.model)?;
    anyhow::ensure!(
        config.views == handcount::train::data::Views::Tiled,
        "only tiled-input models can be exported (this one reads single views)"
    );
    let set = load(&a.calibration, &LoadOptions { size: config.view_size(), require_counts: false, skip_bad: false })?;
    let Trained { net, held_out: exclude, .. } = Trained::load(&a.model)?;
    let t = std::time::Instant::now();
    let options = Calibration {
        captures: a.captures,
        quantile: a.quantile,
        least_squares: a.clip == Clip::LeastSquares,
        bias_passes: a.bias_passes,
        equalize: a.equalize,
        unfamiliar_share: a.unfamiliar_share,
        familiarity_folds: a.familiarity_folds,
    };
    let familiar = match &a.familiarity_data {
        Some(dir) => Some(load(dir, &LoadOptions { size: config.view_size(), require_counts: true, skip_bad: false })?),
        None => None,
    };
    let e = export(&net, &set, &options, &exclude, familiar.as_ref())?;
    parse(&e.bytes)?;
    std::fs::write(&a.out, &e.bytes).with_context(|| format!("writing {}", a.out.display()))?;
    let offsets: Vec<String> = e.bias_offsets.iter().map(|o| format!("{o:.2}")).collect();
    println!(
        "wrote {} ({} bytes; the model's own scores, the count prior given at run time; objects: {}; calibrated \
         on {} captures of {} in {:.1} s; largest channel mean \
         offset from float in output steps, before and after each bias-correction sweep: {})",
        a.out.display(),
        e.bytes.len(),
        set.shape().map_or("not recorded (the calibration set's labels.csv names no shape)", |s| s.name()),
        e.captures,
        a.calibration.display(),
        t.elapsed().as_secs_f64(),
        offsets.join(" -> ")
    );
    let measured_on = a.familiarity_data.as_ref().unwrap_or(&a.calibration);
    match &e.net.familiarity {
        Some(f) => println!(
            "familiarity: each count's centroid over the captures of {}, of the {}; threshold {} (weighted squared \
             distance to the nearest, in int8 steps), beyond which {:.1} % of them lie{}: the core calls a capture \
             farther than that unfamiliar",
            measured_on.display(),
            match f.measured {
                handcount_core::blob::Measured::PooledFeatures => "pooled encoder features with a weight per feature",
                handcount_core::blob::Measured::ClassifierInput => "classifier input z'",
            },
            f.threshold,
            100.0 * a.unfamiliar_share,
            if a.familiarity_folds > 1 {
                format!(" by their distance from the statistics of the other {} folds", a.familiarity_folds - 1)
            } else {
                String::new()
            }
        ),
        None => println!(
            "familiarity: not measured ({} has captures without a count): this blob cannot tell an unfamiliar capture",
            measured_on.display()
        ),
    }
    Ok(())
}
