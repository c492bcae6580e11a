use anyhow::Context;
use handcount::dataset::read::{decode_view, find_view};
use handcount::quantize;
use handcount_core::View;
use handcount_core::decide::{CostModel, decide};
use handcount_core::forward::Arena;
use std::path::PathBuf;

/// Count the objects in one capture folder (four view images) with an int8
/// blob, run by the no_std core: the count, the probabilities, and the
/// decision the robot should act on (over-counting costs more than
/// under-counting; below the confidence threshold it should look again).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// An int8 blob (`.hcm`), e.g. models/sphere.hcm.
    #[arg(long)]
    model: PathBuf,
    /// A capture folder: back, front, left and right views (PNG or JPEG).
    capture: PathBuf,
    /// Cost of one object too many, relative to one too few.
    #[arg(long, default_value_t = CostModel::default().over_cost)]
    over_cost: f32,
    /// Below this probability of the chosen count, the decision is "uncertain".
    #[arg(long, default_value_t = CostModel::default().min_confidence)]
    min_confidence: f32,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = quantize::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let mut arena = Box::new(Arena::new());
    for v in View::ALL {
        let rgb = decode_view(&find_view(&a.capture, v)?, model.view_side as u32)?;
        arena.put_view(&model, v, &rgb).map_err(|e| anyhow::anyhow!("{}: {e:?}", v.name()))?;
    }
    let logits = arena.infer(&model).map_err(|e| anyhow::anyhow!("inference: {e:?}"))?;
    let d = decide(&logits, &CostModel { over_cost: a.over_cost, min_confidence: a.min_confidence });
    println!("count {} (most probable {}, p = {:.3})", d.count, d.most_probable, d.confidence);
    let probs: Vec<String> = (0..d.classes).map(|c| format!("{c}: {:.3}", d.probabilities[c])).collect();
    println!("probabilities {}", probs.join("  "));
    println!("logits {:?} x {:e}", &logits.values[..logits.classes], logits.scale);
    println!(
        "decision: {}",
        if d.uncertain {
            format!("uncertain (p = {:.2} < {}): look again before dropping", d.confidence, a.min_confidence)
        } else {
            format!("act on {}", d.count)
        }
    );
    Ok(())
}
