use anyhow::{Context, bail};
use handcount::dataset::{OutputError, simulate_to_dir};
use handcount::sim::{CountSpec, ObjectShape, Randomize, ShiftedParts, SimConfig, Style};
use std::path::PathBuf;

/// Simulate four-view captures of a hand holding 0..=max objects.
///
/// Each capture is a BarrettHand-like hand that has just lifted a grasp out of a
/// bin, settled so nothing interpenetrates and every object rests on the hand
/// or on another object, seen by four jittered cameras (back, front, left,
/// right) with randomised room, light and sensor noise. Output is the capture
/// format; the same seed and options give byte-identical files.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Object kind held.
    #[arg(long, value_enum, default_value = "sphere")]
    shape: ObjectShape,
    /// Number of captures.
    #[arg(long, default_value_t = 1000)]
    n: usize,
    /// Seed of the whole set.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output dataset folder.
    #[arg(long)]
    out: PathBuf,
    /// Side of each square view in pixels.
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Largest count drawn: at most 15 spheres, 12 cylinders or 7 cubes (what
    /// the simulated hand holds; `ObjectShape::max_count`).
    #[arg(long, default_value_t = 5)]
    max: usize,
    /// Count distribution: `paper` (the source paper's imbalance for the
    /// shape, 4+ split evenly over 4..=max), `balanced`, or weights `w0,w1,...`.
    #[arg(long, default_value = "paper")]
    counts: CountSpec,
    /// Worker threads (default: all cores). Output does not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// How the world looks: `standard` (what the models train on) or
    /// `shifted`, a look training never sees (objects like the paper's real
    /// ones, other surfaces and light, wider cameras, blur, JPEG views),
    /// standing in for a recorded set.
    #[arg(long, value_enum, default_value_t = Style::Standard)]
    style: Style,
    /// Domain randomisation, opt-in per kind: `none`, `all`, or a comma list
    /// of clutter (other objects in the bin below, not counted), texture
    /// (noise textures on the room), light (any colour, wider direction,
    /// intensity and exposure), camera (wider pose and field of view),
    /// material (matte to mirror-like), blur (on about half the views), noise
    /// (0.5-8 levels of sensor noise), jpeg (compression at quality 40-95),
    /// hand (another gripper's look: link thickness, palm shape, flange,
    /// each part's colour), framing (the lens zoomed out 1-2x, the grasp off
    /// centre, more roll), backdrop (a pale plain studio instead of the
    /// patterned room, on 60 % of captures).
    /// The shifted style's looks are never drawn by it.
    #[arg(long, default_value_t = Randomize::default())]
    randomize: Randomize,
    /// With `--style shifted`: which of its parts to show, `all` (the
    /// default) or a comma list of objects (the paper-like objects),
    /// surfaces (ring patterns), light (low tinted light, more noise), camera
    /// (15 % wider fields of view), blur, jpeg (PNG views without it). The
    /// random draws stay those of the full look, so sets differing only here
    /// hold the same grasps: a model scored on each finds which part costs it.
    #[arg(long, default_value_t = ShiftedParts::ALL)]
    shifted_parts: ShiftedParts,
    /// Print the occlusion statistics per count.
    #[arg(long)]
    stats: bool,
    /// Replace the dataset this command wrote into --out before (its captures,
    /// labels.csv and dataset.json are removed first). A folder holding
    /// anything else is never written into.
    #[arg(long)]
    force: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let config = SimConfig {
        shape: a.shape,
        n: a.n,
        seed: a.seed,
        size: a.size,
        max_count: a.max,
        counts: a.counts,
        style: a.style,
        randomize: a.randomize,
        shifted_parts: a.shifted_parts,
    };
    config.check()?;
    match handcount::dataset::prepare_output(&a.out, a.force) {
        Err(e @ OutputError::Simulated(_)) => bail!("{e}; pass --force to replace it"),
        r => r?,
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.threads.unwrap_or(0)).build()?;
    let bar = super::progress_bar(a.n as u64, "simulate");
    let report = pool
        .install(|| simulate_to_dir(&config, &a.out, &bar))
        .with_context(|| format!("writing {}", a.out.display()))?;
    bar.finish_and_clear();
    let secs = report.elapsed.as_secs_f64();
    println!(
        "wrote {} {} captures ({}x{} per view) to {} in {:.2} s ({:.0} captures/s)",
        report.captures,
        config.shape.name(),
        a.size,
        a.size,
        a.out.display(),
        secs,
        report.captures as f64 / secs.max(1e-9)
    );
    let hist: Vec<String> = report.per_count.iter().enumerate().map(|(c, n)| format!("{c}:{n}")).collect();
    println!("counts {}", hist.join(" "));
    if a.stats {
        println!("count  captures  object hidden in >=3 views");
        for (c, (&n, &k)) in report.per_count.iter().zip(&report.occluded_per_count).enumerate() {
            let share = if n == 0 { 0.0 } else { 100.0 * k as f64 / n as f64 };
            println!("{c:>5}  {n:>8}  {k:>6} ({share:5.1} %)");
        }
    }
    println!(
        "occlusion: some object hidden (<{:.0} % visible) in >=3 of 4 views in {:.1} % of captures with count >= 3 ({:.1} % of all)",
        100.0 * handcount::sim::HIDDEN_FRACTION,
        100.0 * report.occluded_share(3),
        100.0 * report.occluded_share(0)
    );
    Ok(())
}
