//! Which rounding costs the int8 logits the most ([`budget::error_budget`]):
//! the mean square logit error against float with only the weights rounded,
//! only one activation tensor at a time, all but one, and everything, on the
//! int8 grid `handcount export` calibrates with its defaults (the same
//! captures, equalized alike). The weights are rounded with the biases the
//! export's bias correction gives them (`SWEEPS` empirical sweeps after the
//! analytic correction, default as the export: 1).
//!
//!     cargo run --release -p handcount --example int8_budget -- MODEL.bpk CALIBRATION_SET EVAL_SET [N]
use handcount::dataset::{LoadOptions, load};
use handcount::quantize::{self, Trained, int8::Calibration, net::QuantNet};
use handcount::research::budget;
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 3, "usage: int8_budget MODEL.bpk CALIBRATION_SET EVAL_SET [N]");
    let model = Path::new(&args[0]);
    let Trained { config, net, held_out: exclude } = Trained::load(model)?;
    let options = LoadOptions { size: config.view_size(), require_counts: false, skip_bad: false };
    let calibration = load(Path::new(&args[1]), &options)?;
    let set = load(Path::new(&args[2]), &options)?;
    let n: usize = args.get(3).map_or(Ok(500), |s| s.parse())?;
    let c = Calibration::default();
    let picked = quantize::calibration_captures(&calibration, c.captures, &exclude).map_err(anyhow::Error::msg)?;
    let side = config.view_size() as usize;
    let eq = QuantNet::equalized(&net, &picked, side, c.equalize);
    let sweeps: usize = std::env::var("SWEEPS").map_or(Ok(c.bias_passes), |s| s.parse())?;
    let ptq = Calibration { equalize: 0.0, bias_passes: sweeps, ..c };
    let q = QuantNet::quantize(&eq, &picked, side, &ptq).map_err(anyhow::Error::msg)?.0;
    let grid = q.grid();
    let corrected = budget::with_int8_biases(&eq, &q).map_err(anyhow::Error::msg)?;
    let idx: Vec<usize> = (0..n.min(set.len())).collect();
    for (name, mse) in budget::error_budget(&eq, &corrected, &grid, &set, &idx).map_err(anyhow::Error::msg)? {
        println!("{name:>26}: logit MSE {mse:.6}");
    }
    Ok(())
}
