use anyhow::Context;
use handcount::dataset::read::{decode_view_fitted, find_view};
use handcount::eval::inference;
use handcount_core::View;
use handcount_core::decide::{CostModel, Report, decide};
use handcount_core::forward::Arena;
use std::path::PathBuf;

/// Count the objects in one capture folder (four view images) with an int8
/// blob, run by the no_std core: the count, the probabilities under the
/// task's count prior, and the decision the robot should act on
/// (over-counting costs more than under-counting; below the confidence
/// threshold it should look again).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// An int8 blob (`.hcm`), e.g. models/sphere.hcm.
    #[arg(long)]
    model: PathBuf,
    /// A capture folder: back, front, left and right views (PNG or JPEG).
    capture: PathBuf,
    /// Cost of one object too many, relative to one too few (above 0, at
    /// most 1e6).
    #[arg(long, default_value_t = CostModel::default().over_cost(), value_parser = over_cost)]
    over_cost: f32,
    /// Below this probability of the chosen count, the decision is
    /// "uncertain" (above 0, at most 1; 1 always looks again).
    #[arg(long, default_value_t = CostModel::default().min_confidence(), value_parser = min_confidence)]
    min_confidence: f32,
    /// The task's count prior: how often each count is met in this cell.
    /// `uniform` (the default) assumes nothing about the bin; `paper` is the
    /// source paper's bin for the objects the blob was trained on (mostly
    /// ones and twos); `W0,W1,...` one weight per count (a cell asked for
    /// four objects meets many fours). The blob's scores are its own,
    /// trained on balanced counts; the prior weighs them here, as the
    /// images' `prior=` word does (the line `prior ...` prints the weights
    /// to give them).
    #[arg(long, default_value = "uniform")]
    prior: handcount::sim::CountSpec,
    #[command(flatten)]
    zoom: super::ZoomArg,
}

fn over_cost(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e| format!("{e}"))?;
    CostModel::new(v, CostModel::default().min_confidence()).map(|c| c.over_cost()).map_err(|e| e.to_string())
}

fn min_confidence(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e| format!("{e}"))?;
    CostModel::new(CostModel::default().over_cost(), v).map(|c| c.min_confidence()).map_err(|e| e.to_string())
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let kernels = handcount_core::forward::Kernels::best();
    let packed = inference::packed_weights(&model).map_err(|e| anyhow::anyhow!(e))?;
    let plan = inference::plan(&model, kernels, &packed).map_err(|e| anyhow::anyhow!(e))?;
    let prior = handcount::eval::prior::for_blob(&a.prior, &model, None)?;
    let costs = CostModel::new(a.over_cost, a.min_confidence).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut arena = Box::new(Arena::new());
    let framing = a.zoom.framing()?;
    for v in View::ALL {
        let path = find_view(&a.capture, v)?;
        // The capture format's policy (`ViewFit`): say what was done to a
        // view of another size.
        let (rgb, fit) = decode_view_fitted(&path, model.view_side as u32, framing.fit(v))?;
        if fit.cropped || fit.resized {
            let ((w, h), side) = (fit.from, model.view_side);
            let mut done = Vec::new();
            if fit.cropped {
                done.push(match framing.crops {
                    Some(_) => {
                        format!("cropped to the {0}x{0} at ({1}, {2})", fit.window.2, fit.window.0, fit.window.1)
                    }
                    None => format!("cut to its centred {0}x{0}", fit.window.2),
                });
            }
            if fit.resized {
                done.push(format!("resized to the model's {side}x{side}"));
            }
            println!("note: {} is {w}x{h} px, {}", path.display(), done.join(", "));
        }
        arena.put_view(&plan, v, &rgb).map_err(|e| anyhow::anyhow!("{}: {e:?}", v.name()))?;
    }
    let logits = arena.infer(&plan).map_err(|e| anyhow::anyhow!("inference: {e:?}"))?;
    let d = decide(&logits, &costs, &prior);
    // The same two lines the firmware image prints (`decide::Report`).
    println!("{}", Report { decision: &d, costs: &costs });
    let probs: Vec<String> = d.probabilities.iter().enumerate().map(|(c, p)| format!("{c}: {p:.3}")).collect();
    println!("probabilities {}", probs.join("  "));
    let logits_text: Vec<String> = logits.values.iter().map(i32::to_string).collect();
    println!("logits {} (scale {:e})", logits_text.join(" "), logits.scale);
    match logits.familiarity {
        Some(f) if f.unfamiliar() => println!(
            "familiarity {} (threshold {}): unfamiliar, unlike the captures the blob was made on; do not trust the \
             count, record captures of this cell and fine-tune",
            f.distance, f.threshold
        ),
        Some(f) => println!("familiarity {} (threshold {}): familiar", f.distance, f.threshold),
        None => println!("familiarity unknown (the blob carries no statistics)"),
    }
    match model.scores.takes_a_prior() {
        true => println!("prior {} ({})", handcount::eval::prior::weights_text(&prior), a.prior),
        false => println!("note: {}", handcount::eval::prior::scores_note(&model)),
    }
    Ok(())
}
