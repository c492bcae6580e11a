//! Int8/float count agreement and the int8 logits' relative RMS error of
//! several export settings on fresh capture sets, without the slow reference
//! check (the core counts; float counts from the host's folded network). For
//! choosing calibration settings on validation sets, not the test set.
//!
//!     cargo run --release -p handcount --example ptq_sweep -- MODEL.bpk CALIBRATION_SET FRESH_SET...
//!
//! `CONFIGS=0:0,1:0.5` (default): comma-separated `bias_sweeps:equalize`
//! settings. `FLIPS=1`: also list every capture whose count flips, with the
//! float top-2 margin and the int8 logit error and their ranks among all
//! captures (near-ties or large errors?).
use handcount::dataset::{Dataset, LoadOptions, load};
use handcount::eval::inference;
use handcount::quantize::{self, Trained, float::tiled_input, int8::Calibration};
use rayon::prelude::*;
use std::path::Path;

/// Index of the largest value.
fn argmax(v: &[f32]) -> u32 {
    (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b }) as u32
}

/// Largest minus second-largest value.
fn margin(v: &[f32]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| b.total_cmp(a));
    (v[0] - v[1]) as f64
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 3, "usage: ptq_sweep MODEL.bpk CALIBRATION_SET FRESH_SET...");
    let model = Path::new(&args[0]);
    let Trained { config, net, held_out: exclude } = Trained::load(model)?;
    let options = LoadOptions { size: config.view_size(), require_counts: false, skip_bad: false };
    let calibration = load(Path::new(&args[1]), &options)?;
    let mut sets: Vec<(String, Dataset, Vec<Vec<f32>>)> = vec![];
    for f in &args[2..] {
        let set = load(Path::new(f), &options)?;
        let float = (0..set.len())
            .into_par_iter()
            .map(|i| net.trace(&tiled_input(&set.pixels[i], set.size as usize)).logits().to_vec())
            .collect();
        sets.push((f.rsplit('/').next().unwrap_or(f).to_string(), set, float));
    }
    let flips = std::env::var_os("FLIPS").is_some();
    for setting in std::env::var("CONFIGS").unwrap_or("0:0,1:0.5".into()).split(',') {
        let (sweeps, alpha) = setting.split_once(':').unwrap_or((setting, "0"));
        let c = Calibration { bias_passes: sweeps.parse()?, equalize: alpha.parse()?, ..Calibration::default() };
        let t = std::time::Instant::now();
        let e = quantize::export(&net, &calibration, &c, &exclude, None).map_err(anyhow::Error::msg)?;
        let m = inference::parse(&e.bytes).map_err(anyhow::Error::msg)?;
        let mut line = format!("bias sweeps {sweeps}, equalize {alpha}: export {:.1} s", t.elapsed().as_secs_f64());
        let scale = e.net.layers.last().map_or(1.0, |l| l.scale_out as f64);
        for (name, set, float) in &sets {
            let idx: Vec<usize> = (0..set.len()).collect();
            let int8 = inference::core_logits(&m, set, &idx).map_err(anyhow::Error::msg)?;
            let errors: Vec<f64> = int8
                .iter()
                .zip(float)
                .map(|(q, f)| q.iter().zip(f).map(|(a, b)| (*a as f64 * scale - *b as f64).powi(2)).sum::<f64>().sqrt())
                .collect();
            let norm: f64 = float.iter().flatten().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
            let error = errors.iter().map(|e| e * e).sum::<f64>().sqrt() / norm;
            let agree = int8.iter().zip(float).filter(|(q, f)| inference::argmax(q) == argmax(f)).count();
            line += &format!(
                "  {name}: agreement {:.2} %, logit error {:.3} %",
                100.0 * agree as f64 / set.len() as f64,
                100.0 * error
            );
            if flips {
                let margins: Vec<f64> = float.iter().map(|f| margin(f)).collect();
                let rank = |v: &[f64], x: f64| v.iter().filter(|m| **m < x).count();
                for (i, (q, f)) in
                    int8.iter().zip(float).enumerate().filter(|(_, (q, f))| inference::argmax(q) != argmax(f))
                {
                    println!(
                        "  {name} capture {i}: float {} -> int8 {}, float margin {:.4} (rank {} of {}), \
                         int8 logit error {:.4} (rank {})",
                        argmax(f),
                        inference::argmax(q),
                        margins[i],
                        rank(&margins, margins[i]),
                        set.len(),
                        errors[i],
                        rank(&errors, errors[i])
                    );
                }
            }
        }
        println!("{line}");
    }
    Ok(())
}
