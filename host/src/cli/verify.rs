use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::eval::inference;
use handcount::quantize::{self, blob::from_blob};
use handcount::sim::CountSpec;
use handcount::train::{Backend, load_with_prior, predict, trained_run};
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
    /// With --float: the count prior both are compared under (`paper`,
    /// `uniform`, weights `W0,W1,...`; `handcount count --help`): the blob's
    /// scores weighed by it as the core decides, the float model's
    /// classifier corrected for it.
    #[arg(long, requires = "float")]
    prior: Option<CountSpec>,
    /// Check only the first N captures.
    #[arg(long)]
    n: Option<usize>,
    /// With --float: each layer's int8 output (dequantized, the blob's range
    /// equalization undone per channel) against the float network's, as
    /// relative RMS error, and the count when int8 runs up to a layer and
    /// float after it: where int8 loses the count.
    #[arg(long, requires = "float")]
    layers: bool,
    /// Write the figures (captures, bit-exact captures, int8/float agreement)
    /// as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the reference's logits per capture as JSON (golden vectors).
    #[arg(long)]
    write_logits: Option<PathBuf>,
    /// Kernel sets the core runs the captures with, each checked against the
    /// reference: `best` (the fastest this CPU runs), `all` (every one it
    /// runs), or one of `portable`, `avx2`, `avx512-vnni`.
    #[arg(long, default_value = "best")]
    kernels: String,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let net = from_blob(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let set =
        load(&a.data, &LoadOptions { size: model.view_side as u32, require_counts: false, ..LoadOptions::default() })?;
    let idx: Vec<usize> = (0..a.n.unwrap_or(set.len()).min(set.len())).collect();
    anyhow::ensure!(!idx.is_empty(), "no captures to check in {} (--n {:?})", a.data.display(), a.n);
    let kernel_sets = super::bench::kernel_sets(&a.kernels)?;
    let t = std::time::Instant::now();
    let outputs = quantize::reference_outputs(&net, &set, &idx);
    let reference: Vec<Vec<i32>> = outputs.iter().map(|o| o.logits.clone()).collect();
    let statistics = model.statistics();
    // Each kernel set against the reference: its logits and, where the blob
    // has the statistics, its familiarity distance (the same contract, the same check).
    let (mut core_out, mut bad, mut per_set) = (Vec::new(), Vec::new(), Vec::new());
    // The worst set's figures.
    let (mut bit_exact, mut distances_equal) = (idx.len(), idx.len());
    for &kernels in &kernel_sets {
        let out = inference::core_run(&model, &set, &idx, kernels)?;
        let core: Vec<Vec<i32>> = out.iter().map(|l| l.values.to_vec()).collect();
        let differ = quantize::mismatches(&idx, &core, &reference);
        let equal = out.iter().zip(&outputs).filter(|(c, o)| c.familiarity.map(|f| f.distance) == o.distance).count();
        println!(
            "core ({}) vs reference: {} of {} captures bit-exact ({:.1} s)",
            kernels.name(),
            idx.len() - differ.len(),
            idx.len(),
            t.elapsed().as_secs_f64()
        );
        per_set.push(serde_json::json!({
            "kernels": kernels.name(), "bit_exact": idx.len() - differ.len(),
            "familiarity_distances_equal": statistics.map(|_| equal),
        }));
        bit_exact = bit_exact.min(idx.len() - differ.len());
        distances_equal = distances_equal.min(equal);
        if bad.is_empty() {
            bad = differ;
        }
        core_out = out;
    }
    match statistics {
        Some(s) => {
            let unfamiliar = core_out.iter().filter(|l| l.familiarity.is_some_and(|f| f.unfamiliar())).count();
            println!(
                "familiarity distance, core vs reference: {distances_equal} of {} equal; {unfamiliar} captures \
                 unfamiliar (distance > {})",
                idx.len(),
                s.threshold
            );
        }
        None => println!("familiarity: this blob carries no statistics (it cannot tell an unfamiliar capture)"),
    }
    if let Some((i, core, reference)) = bad.first() {
        println!("first mismatch: capture {}: core {core:?}, reference {reference:?}", set.rows[*i].capture);
    }
    if let Some(path) = &a.write_logits {
        let golden: serde_json::Map<String, serde_json::Value> =
            idx.iter().zip(&reference).map(|(&i, r)| (set.rows[i].capture.clone(), serde_json::json!(r))).collect();
        let mut json = serde_json::json!({ "model": a.model, "logits": golden });
        if let Some(s) = statistics {
            let far: serde_json::Map<String, serde_json::Value> = idx
                .iter()
                .zip(&outputs)
                .map(|(&i, o)| (set.rows[i].capture.clone(), serde_json::json!(o.distance)))
                .collect();
            json["familiarity"] = serde_json::json!({ "threshold": s.threshold, "distance": far });
        }
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    let names: Vec<&str> = kernel_sets.iter().map(|k| k.name()).collect();
    let mut report = serde_json::json!({
        "model": a.model, "data": a.data, "captures": idx.len(), "bit_exact": bit_exact,
        "kernels": names.join(","),
        "familiarity_distances_equal": statistics.map(|_| distances_equal),
    });
    if per_set.len() > 1 {
        report["kernel_sets"] = serde_json::json!(per_set);
    }
    if let Some(float) = &a.float {
        let (config, _) = trained_run(float)?;
        let device = Backend::Flex.device();
        let fmodel = load_with_prior(float, &config, a.prior.as_ref(), set.shape(), &device)?;
        let fpred = predict(&fmodel, &set, &idx, &config, &device);
        if a.layers {
            layer_errors(&fmodel, &net, &set, &idx)?;
        }
        let spec = a.prior.clone().unwrap_or(CountSpec::Balanced);
        let prior = handcount::eval::prior::for_blob(&spec, &model, set.shape())?;
        let costs = handcount_core::decide::CostModel::default();
        let int8_count = |l| handcount_core::decide::decide(l, &costs, &prior).most_probable as u32;
        let agree = core_out.iter().zip(&fpred).filter(|(l, p)| int8_count(l) == **p).count();
        println!(
            "int8 count = float count on {agree} of {} captures ({:.2} %)",
            idx.len(),
            100.0 * agree as f64 / idx.len() as f64
        );
        report["float"] = serde_json::json!(float);
        report["prior"] = serde_json::json!(spec.to_string());
        report["int8_float_agreement"] = serde_json::json!(agree as f64 / idx.len() as f64);
    }
    if let Some(path) = &a.report {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    anyhow::ensure!(bit_exact == idx.len(), "{} captures differ", idx.len() - bit_exact);
    anyhow::ensure!(distances_equal == idx.len(), "{} familiarity distances differ", idx.len() - distances_equal);
    Ok(())
}

/// Print where int8 loses the count ([`handcount::eval::layers`]).
fn layer_errors(
    fmodel: &handcount::train::model::CountModel,
    net: &handcount::quantize::net::QuantNet,
    set: &handcount::dataset::Dataset,
    idx: &[usize],
) -> anyhow::Result<()> {
    let float = handcount::quantize::float::FloatNet::fold(fmodel);
    let report = handcount::eval::layers::layer_errors(&float, net, set, idx)?;
    for (tensor, share) in &report.hybrid {
        println!("int8 up to {:<13} float after: count = float count on {:.2} %", format!("{tensor},"), 100.0 * share);
    }
    println!("{:<14} {:>12}", "layer", "rel. RMS err");
    for (layer, err) in &report.relative_rms {
        println!("{layer:<14} {:>11.2} %", 100.0 * err);
    }
    Ok(())
}
