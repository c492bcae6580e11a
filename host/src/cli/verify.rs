use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::quantize::{self, blob::from_blob};
use handcount::train::{Backend, load_model, predict, trained_run};
use std::path::PathBuf;

/// Check the no_std core against the host: the core's logits against the slow
/// reference forward pass (written from the numeric contract) bit for bit on
/// every capture of a dataset, simulated or recorded; with --float, also how
/// often the int8 count agrees with the float model's.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// An int8 blob (`.hcm`).
    #[arg(long)]
    model: PathBuf,
    /// Capture dataset.
    #[arg(long)]
    data: PathBuf,
    /// The float model the blob was exported from (`model.bpk`).
    #[arg(long)]
    float: Option<PathBuf>,
    /// Check only the first N captures.
    #[arg(long)]
    n: Option<usize>,
    /// Write the reference's logits per capture as JSON (golden vectors).
    #[arg(long)]
    write_logits: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = quantize::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let net = from_blob(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let set =
        load(&a.data, &LoadOptions { size: model.view_side as u32, require_counts: false, ..LoadOptions::default() })?;
    let idx: Vec<usize> = (0..a.n.unwrap_or(set.len()).min(set.len())).collect();
    let t = std::time::Instant::now();
    let core = quantize::core_logits(&model, &set, &idx).map_err(anyhow::Error::msg)?;
    let reference = quantize::reference_logits(&net, &set, &idx);
    let bad = quantize::mismatches(&idx, &core, &reference);
    println!(
        "core vs reference: {} of {} captures bit-exact ({:.1} s)",
        idx.len() - bad.len(),
        idx.len(),
        t.elapsed().as_secs_f64()
    );
    if let Some((i, core, reference)) = bad.first() {
        println!("first mismatch: capture {}: core {core:?}, reference {reference:?}", set.rows[*i].capture);
    }
    if let Some(path) = &a.write_logits {
        let golden: serde_json::Map<String, serde_json::Value> =
            idx.iter().zip(&reference).map(|(&i, r)| (set.rows[i].capture.clone(), serde_json::json!(r))).collect();
        let json = serde_json::json!({ "model": a.model, "logits": golden });
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    if let Some(float) = &a.float {
        let (config, _) = trained_run(float)?;
        let device = Backend::Flex.device();
        let fmodel = load_model(float, config.max_count + 1, &device)?;
        let fpred = predict(&fmodel, &set, &idx, &config, &device);
        let agree = core.iter().zip(&fpred).filter(|(l, p)| quantize::argmax(l) == **p).count();
        println!(
            "int8 count = float count on {agree} of {} captures ({:.2} %)",
            idx.len(),
            100.0 * agree as f64 / idx.len() as f64
        );
    }
    anyhow::ensure!(bad.is_empty(), "{} captures differ", bad.len());
    Ok(())
}
