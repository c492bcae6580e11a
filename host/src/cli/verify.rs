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
    /// With --float: correct the float model for this count prior first, as
    /// the blob was with `handcount export --prior` (`paper`, `balanced`,
    /// weights `w0,w1,...`).
    #[arg(long, requires = "float")]
    prior: Option<CountSpec>,
    /// Check only the first N captures.
    #[arg(long)]
    n: Option<usize>,
    /// With --float: each layer's int8 output (dequantized) against the float
    /// network's, as relative RMS error, to find where int8 loses the count.
    #[arg(long, requires = "float")]
    layers: bool,
    /// Write the figures (captures, bit-exact captures, int8/float agreement)
    /// as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the reference's logits per capture as JSON (golden vectors).
    #[arg(long)]
    write_logits: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let net = from_blob(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let set =
        load(&a.data, &LoadOptions { size: model.view_side as u32, require_counts: false, ..LoadOptions::default() })?;
    let idx: Vec<usize> = (0..a.n.unwrap_or(set.len()).min(set.len())).collect();
    anyhow::ensure!(!idx.is_empty(), "no captures to check in {} (--n {:?})", a.data.display(), a.n);
    let t = std::time::Instant::now();
    let core = inference::core_logits(&model, &set, &idx).map_err(anyhow::Error::msg)?;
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
    let mut report = serde_json::json!({
        "model": a.model, "data": a.data, "captures": idx.len(), "bit_exact": idx.len() - bad.len(),
        "kernels": handcount_core::forward::Kernels::best().name(),
    });
    if let Some(float) = &a.float {
        let (config, _) = trained_run(float)?;
        let device = Backend::Flex.device();
        let fmodel = load_with_prior(float, &config, a.prior.as_ref(), set.shape(), &device)?;
        let fpred = predict(&fmodel, &set, &idx, &config, &device);
        if a.layers {
            layer_errors(&fmodel, &config, &net, &set, &idx);
        }
        let agree = core.iter().zip(&fpred).filter(|(l, p)| inference::argmax(l) == **p).count();
        println!(
            "int8 count = float count on {agree} of {} captures ({:.2} %)",
            idx.len(),
            100.0 * agree as f64 / idx.len() as f64
        );
        report["float"] = serde_json::json!(float);
        report["int8_float_agreement"] = serde_json::json!(agree as f64 / idx.len() as f64);
    }
    if let Some(path) = &a.report {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    anyhow::ensure!(bad.is_empty(), "{} captures differ", bad.len());
    Ok(())
}

/// Print the relative RMS error `||int8 - float|| / ||float||` of every layer,
/// pooled over the captures, and the fraction of captures where the float
/// model's top-2 logit margin is below the int8 logits' error.
fn layer_errors(
    fmodel: &handcount::train::model::CountModel,
    config: &handcount::train::TrainConfig,
    net: &handcount::quantize::int8::QuantNet,
    set: &handcount::dataset::Dataset,
    idx: &[usize],
) {
    use handcount::quantize::float::{FloatNet, tiled_input};
    use rayon::prelude::*;
    let float = FloatNet::fold(fmodel, config.fourier_weight);
    let argmax = |v: &[f32]| (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b });
    // int8 up to a point, float after it: which part of the network loses counts.
    let stages = ["the stem", "block 1", "block 2", "block 3", "the pool", "z'", "the logits"];
    let hybrid: Vec<Vec<bool>> = idx
        .par_iter()
        .map(|&i| {
            let t = float.trace(&tiled_input(&set.pixels[i], set.size as usize));
            let (logits, q) = quantize::reference::trace(net, &set.pixels[i]);
            let want = argmax(&t.logits);
            let mut agree = vec![];
            let mut side = 2 * set.size as usize;
            for (b, conv) in [&float.stem].into_iter().chain(float.blocks.iter().map(|b| &b.conv2)).enumerate() {
                side = conv.out_side(if b == 0 { side } else { float.blocks[b - 1].conv1.out_side(side) });
                let out = &q[if b == 0 { 0 } else { 2 * b }];
                let mut h = t.clone();
                let y = handcount::quantize::float::Map { side, c: conv.c_out, data: out.clone() };
                float.blocks_from(b, y, &mut h);
                agree.push(argmax(&h.logits) == want);
            }
            let mut a = t.clone();
            float.head(q[q.len() - 6].clone(), &mut a);
            let mut b = t.clone();
            float.classify(q[q.len() - 3].clone(), &mut b);
            agree.extend([
                argmax(&a.logits) == want,
                argmax(&b.logits) == want,
                inference::argmax(&logits) as usize == want,
            ]);
            agree
        })
        .collect();
    for (k, stage) in stages.iter().enumerate() {
        let what = format!("int8 to {stage}, float after");
        let n = hybrid.iter().filter(|h| h[k]).count();
        println!("{what}: count = float count on {:.2} %", 100.0 * n as f64 / hybrid.len() as f64);
    }
    let per_capture: Vec<Vec<(String, f64, f64)>> = idx
        .par_iter()
        .map(|&i| {
            let t = float.trace(&tiled_input(&set.pixels[i], set.size as usize));
            let (_, q) = quantize::reference::trace(net, &set.pixels[i]);
            t.layers()
                .into_iter()
                .zip(&q)
                .map(|((name, f), q)| {
                    let err: f64 = f.iter().zip(q).map(|(f, q)| ((f - q) as f64).powi(2)).sum();
                    let norm: f64 = f.iter().map(|f| (*f as f64).powi(2)).sum();
                    (name, err, norm)
                })
                .collect()
        })
        .collect();
    println!("{:<14} {:>12}", "layer", "rel. RMS err");
    for l in 0..per_capture.first().map_or(0, Vec::len) {
        let (err, norm) = per_capture.iter().fold((0.0, 0.0), |(e, n), c| (e + c[l].1, n + c[l].2));
        println!("{:<14} {:>11.2} %", per_capture[0][l].0, 100.0 * (err / norm.max(1e-30)).sqrt());
    }
}
