use handcount::second_look::{HEIGHT, SecondLook, WIDTH};
use handcount::sim::{CountSpec, ObjectShape};
use std::path::PathBuf;

/// Write captures of a second look: another renderer, gripper, camera rig,
/// objects and light than the simulator's, for testing transfer.
///
/// Randomising the simulator tests only its own space. This look is built
/// apart from the simulator's scene code (host/src/second_look/): a round
/// palm with three three-link fingers, ping-pong balls / pill bottles / gift
/// boxes, cameras further away aimed below the grasp (the hand small and
/// high in a 160 x 120 frame), plain studio scenes, soft shadows, its own
/// exposure, white balance, gamma, noise and JPEG. No model trains on it;
/// docs/SEEDS.md says which seeds decide and which report.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Object kind held: `sphere` (ping-pong balls), `cylinder` (pill
    /// bottles), `cube` (gift boxes).
    #[arg(long, value_enum, default_value = "sphere")]
    shape: ObjectShape,
    /// Number of captures.
    #[arg(long, default_value_t = 300)]
    n: usize,
    /// Seed of the whole set (docs/SEEDS.md: 71-74 are taken).
    #[arg(long)]
    seed: u64,
    /// Output dataset folder.
    #[arg(long)]
    out: PathBuf,
    /// Largest count drawn (at most 5).
    #[arg(long, default_value_t = 5)]
    max: usize,
    /// Count distribution: `paper`, `balanced`, or weights `w0,w1,...`.
    #[arg(long, default_value = "paper")]
    counts: CountSpec,
    /// Replace the second-look set this command wrote into --out before.
    #[arg(long)]
    force: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let look = SecondLook { shape: a.shape, n: a.n, seed: a.seed, max_count: a.max, counts: a.counts };
    let bar = super::progress_bar(a.n as u64, "render");
    let t = std::time::Instant::now();
    let counts = look.write(&a.out, a.force, &bar)?;
    bar.finish_and_clear();
    let mut hist = vec![0usize; a.max + 1];
    counts.iter().for_each(|&c| hist[c] += 1);
    let hist: Vec<String> = hist.iter().enumerate().map(|(c, n)| format!("{c}:{n}")).collect();
    println!(
        "wrote {} {} captures ({WIDTH}x{HEIGHT} JPEG per view) to {} in {:.1} s; counts {}",
        a.n,
        a.shape.name(),
        a.out.display(),
        t.elapsed().as_secs_f64(),
        hist.join(" ")
    );
    Ok(())
}
