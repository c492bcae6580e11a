use anyhow::{Context, bail};
use handcount::dataset::Zoom;
use handcount::dataset::read::{decode_view, find_view};
use handcount::eval::inference;
use handcount_core::View;
use handcount_core::forward::{Arena, Kernels, Plan};
use std::path::PathBuf;
use std::time::Instant;

/// Time the no_std core on this machine: one four-view inference of an int8
/// blob (views put in, planned layers run, logits), repeated, with each
/// kernel set asked for. Prints the median, 10th and 90th percentile,
/// multiply-accumulates per second and the kernels used; `--layers` adds
/// where the time goes, step by step.
///
/// One thread. For figures to compare, pin it to a quiet core (`taskset -c 1
/// handcount bench ...`) and compare medians from the same run. The time
/// does not depend on the pixels (no data-dependent branches), so without
/// `--capture` a fixed pseudo-random capture is used.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// An int8 blob (`.hcm`), e.g. models/sphere.hcm.
    #[arg(long)]
    model: PathBuf,
    /// Kernel sets: `best` (the fastest this CPU runs), `all` (every one it
    /// runs, side by side), or one of `portable`, `avx2`, `avx512-vnni`.
    #[arg(long, default_value = "all")]
    kernels: String,
    /// Timed inferences per kernel set (after 10 % as many to warm up).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    runs: u32,
    /// A capture folder (four views) to run on instead of the fixed one.
    #[arg(long)]
    capture: Option<PathBuf>,
    /// Also time each planned step (median per step over the runs).
    #[arg(long)]
    layers: bool,
    /// Write the figures as JSON here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Time the blob stored packed, as the x86 firmware image embeds it
    /// (`blob::pack_blob`): the SIMD kernels read the same bytes as from
    /// the packed copy, the portable ones copy each channel's row out first.
    #[arg(long)]
    stored_packed: bool,
}

/// The kernel sets `name` asks for, all of which this CPU runs.
pub(super) fn kernel_sets(name: &str) -> anyhow::Result<Vec<Kernels>> {
    let here = Kernels::available();
    let runs: Vec<&str> = here.iter().map(|k| k.name()).collect();
    match name {
        "all" => Ok(here.to_vec()),
        "best" => Ok(vec![Kernels::best()]),
        _ => match here.iter().find(|k| k.name() == name) {
            Some(&k) => Ok(vec![k]),
            None if ["portable", "avx2", "avx512-vnni"].contains(&name) => {
                bail!("this CPU does not run the {name} kernels (it runs: {})", runs.join(", "))
            }
            None => bail!("unknown kernel set {name:?}: use best, all, portable, avx2 or avx512-vnni"),
        },
    }
}

/// `q`-quantile (0..=1) of sorted `v`, nearest rank.
fn quantile(v: &[f64], q: f64) -> f64 {
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The figures of one kernel set.
struct Timing {
    kernels: Kernels,
    /// Seconds per inference, sorted.
    seconds: Vec<f64>,
    /// Median seconds per planned step.
    steps: Vec<f64>,
}

fn time(plan: &Plan, views: &[Vec<u8>; 4], runs: u32, layers: bool) -> Timing {
    let mut arena = Box::new(Arena::new());
    let n = plan.steps();
    let mut per_step: Vec<Vec<f64>> = vec![Vec::with_capacity(runs as usize); n];
    let mut seconds = Vec::with_capacity(runs as usize);
    let warmup = (runs / 10).max(1);
    for r in 0..warmup + runs {
        arena.clear();
        let t = Instant::now();
        let mut last = t;
        let mut marks = [0f64; 64];
        let mut on_step = |i: usize| {
            if layers {
                let now = Instant::now();
                if i < marks.len() {
                    marks[i] = (now - last).as_secs_f64();
                }
                last = now;
            }
        };
        for v in View::ALL {
            arena.put_view(plan, v, &views[v.index()]).expect("views of the model's size");
        }
        std::hint::black_box(arena.infer_observed(plan, &mut on_step).expect("a planned model runs"));
        let dt = t.elapsed().as_secs_f64();
        if r >= warmup {
            seconds.push(dt);
            for (s, &m) in per_step.iter_mut().zip(&marks) {
                s.push(m);
            }
        }
    }
    seconds.sort_by(f64::total_cmp);
    let steps = per_step
        .into_iter()
        .map(|mut v| {
            v.sort_by(f64::total_cmp);
            if v.is_empty() { 0.0 } else { quantile(&v, 0.5) }
        })
        .collect();
    Timing { kernels: plan.kernels(), seconds, steps }
}

/// A fixed capture of the model's view size (xorshift bytes).
fn fixed_views(side: usize) -> [Vec<u8>; 4] {
    let mut state = 0x2545_f491u32;
    std::array::from_fn(|_| {
        (0..side * side * 3)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                state as u8
            })
            .collect()
    })
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    if a.stored_packed {
        let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
        bytes = inference::stored_packed(&model).map_err(|e| anyhow::anyhow!("packing: {e}"))?;
    }
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let sets = kernel_sets(&a.kernels)?;
    let views: [Vec<u8>; 4] = match &a.capture {
        Some(dir) => {
            let mut v: [Vec<u8>; 4] = Default::default();
            for view in View::ALL {
                // The pixels do not change the time: no zoom.
                v[view.index()] = decode_view(&find_view(dir, view)?, model.view_side as u32, Zoom::NONE)?;
            }
            v
        }
        None => fixed_views(model.view_side),
    };
    let packed = inference::packed_weights(&model).map_err(|e| anyhow::anyhow!(e))?;
    println!(
        "{}{}: {} px views, {} layers; {} inferences per kernel set, one thread{}",
        a.model.display(),
        if a.stored_packed { format!(" (stored packed: {} bytes)", bytes.len()) } else { String::new() },
        model.view_side,
        model.layers,
        a.runs,
        match &a.capture {
            Some(c) => format!(", capture {}", c.display()),
            None => ", a fixed capture".into(),
        }
    );
    let mut timings = Vec::new();
    let mut macs = 0;
    let mut plans = Vec::new();
    for &k in &sets {
        let plan = inference::plan(&model, k, &packed).map_err(|e| anyhow::anyhow!(e))?;
        macs = plan.macs();
        let t = time(&plan, &views, a.runs, a.layers);
        timings.push(t);
        plans.push(plan);
    }
    let portable = timings.iter().find(|t| t.kernels == Kernels::Portable).map(|t| quantile(&t.seconds, 0.5));
    println!("{:.2} M multiply-accumulates per inference", macs as f64 / 1e6);
    println!("{:<12} {:>10} {:>10} {:>10} {:>9} {:>12}", "kernels", "median", "p10", "p90", "GMAC/s", "vs portable");
    for t in &timings {
        let (med, p10, p90) = (quantile(&t.seconds, 0.5), quantile(&t.seconds, 0.1), quantile(&t.seconds, 0.9));
        let ratio = portable.map_or("-".into(), |p| format!("{:.2}x", p / med));
        println!(
            "{:<12} {:>7.1} us {:>7.1} us {:>7.1} us {:>9.1} {:>12}",
            t.kernels.name(),
            med * 1e6,
            p10 * 1e6,
            p90 * 1e6,
            macs as f64 / med / 1e9,
            ratio
        );
    }
    if a.layers {
        for (t, plan) in timings.iter().zip(&plans) {
            println!("\n{} kernels, per step (median):", t.kernels.name());
            println!("{:>5}  {:<20} {:>12} {:>10} {:>9} {:>7}", "layer", "step", "shape", "time", "GMAC/s", "share");
            let total: f64 = t.steps.iter().sum();
            for (i, &s) in t.steps.iter().enumerate() {
                let Some(info) = plan.step(i) else { continue };
                let shape = format!("{}px {}->{} k{}", info.in_side, info.c_in, info.c_out, info.k);
                println!(
                    "{:>5}  {:<20} {:>12} {:>7.1} us {:>9.1} {:>6.1}%",
                    info.layer,
                    info.kind,
                    shape,
                    s * 1e6,
                    if s > 0.0 { info.macs as f64 / s / 1e9 } else { 0.0 },
                    100.0 * s / total.max(1e-12)
                );
            }
        }
    }
    if let Some(path) = &a.report {
        let rows: Vec<serde_json::Value> = timings
            .iter()
            .map(|t| {
                serde_json::json!({
                    "kernels": t.kernels.name(),
                    "median_us": quantile(&t.seconds, 0.5) * 1e6,
                    "p10_us": quantile(&t.seconds, 0.1) * 1e6,
                    "p90_us": quantile(&t.seconds, 0.9) * 1e6,
                    "gmac_per_s": macs as f64 / quantile(&t.seconds, 0.5) / 1e9,
                    "steps_us": t.steps.iter().map(|s| s * 1e6).collect::<Vec<_>>(),
                })
            })
            .collect();
        let json = serde_json::json!({ "model": a.model, "runs": a.runs, "macs": macs, "timings": rows });
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
