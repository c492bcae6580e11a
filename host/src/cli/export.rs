use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::quantize::{export, float::FloatNet, parse};
use handcount::train::{Backend, HeldOut, load_model, trained_run};
use std::path::PathBuf;

/// Quantize a trained float model to an int8 blob (`.hcm`) for the core.
///
/// Batch norm is folded into the layers, activation ranges are taken on
/// calibration captures (by default the model's own training data, its
/// held-out split left out), weights are quantized per output channel, and the
/// blob is written with a CRC (layout: the `handcount_core::blob` docs; numeric contract:
/// the `handcount_core::quant` docs). The blob is parsed back by the core
/// before the command reports success.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A float model (`model.bpk`, `train.json` beside it).
    #[arg(long)]
    model: PathBuf,
    /// Capture dataset to calibrate on.
    #[arg(long)]
    calibration: PathBuf,
    /// Calibration captures, spread evenly over the dataset.
    #[arg(long, default_value_t = 256)]
    captures: usize,
    /// Each activation range is this quantile of the per-capture extremes
    /// (1 = the widest seen).
    #[arg(long, default_value_t = 1.0)]
    quantile: f64,
    /// How each activation range is narrowed inside that: `least-squares`
    /// picks the range with the least mean square quantization error on the
    /// calibration values (clipping the rare tail), `none` keeps it.
    #[arg(long, value_enum, default_value_t = Clip::LeastSquares)]
    clip: Clip,
    /// Where to write the blob.
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clip {
    LeastSquares,
    None,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let (config, held_out) = trained_run(&a.model)?;
    anyhow::ensure!(
        config.views == handcount::train::data::Views::Tiled,
        "only tiled-input models can be exported (this one reads single views)"
    );
    let device = Backend::Flex.device();
    let model = load_model(&a.model, config.max_count + 1, &device)?;
    let set = load(&a.calibration, &LoadOptions { size: config.view_size, require_counts: false, skip_bad: false })?;
    let exclude = match held_out {
        HeldOut::Names(n) => n,
        HeldOut::Indices(_) => vec![],
    };
    let net = FloatNet::fold(&model, config.fourier_weight);
    let t = std::time::Instant::now();
    let (_, bytes, calibrated) = export(&net, &set, a.captures, a.quantile, a.clip == Clip::LeastSquares, &exclude)
        .map_err(anyhow::Error::msg)?;
    parse(&bytes).map_err(anyhow::Error::msg)?;
    std::fs::write(&a.out, &bytes).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "wrote {} ({} bytes; calibrated on {} captures of {} in {:.1} s)",
        a.out.display(),
        bytes.len(),
        calibrated,
        a.calibration.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
