//! Writing simulated captures in the capture format, in parallel.
//!
//! Besides the four views, each capture folder gets the format's optional
//! `tactile.csv` and `boxes.csv`, and `objects.csv` with the simulator's full
//! ground truth per view and object (see `docs/CAPTURE_FORMAT.md`).

use super::{LABELS, METADATA};
use crate::sim::{self, Capture, SimConfig, tactile};
use handcount_core::View;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Encode an RGB8 image as PNG (fast deflate: these are small, noisy images).
pub fn encode_png(rgb: &[u8], size: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len() + 1024);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(rgb, size, size, ExtendedColorType::Rgb8)
        .expect("encoding to memory cannot fail");
    out
}

pub use crate::codec::encode_jpeg;

fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    std::fs::write(path, bytes).map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))
}

/// The `generator` that `dataset.json` names for a simulated dataset.
pub const GENERATOR: &str = "handcount simulate";

/// Why [`prepare_output`] will not write into a folder.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{0} already holds a simulated dataset")]
    Simulated(PathBuf),
    #[error(
        "{path} is not empty and is not a dataset this simulator wrote (it holds {entry}): choose an empty or new folder"
    )]
    Foreign { path: PathBuf, entry: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Make `out` ready for a simulation without losing anyone's data. An absent
/// or empty folder is used as it is. A dataset this simulator wrote
/// (`dataset.json` names [`GENERATOR`], and the folder holds nothing but its
/// capture folders, `labels.csv` and `dataset.json`) is cleared when
/// `replace`, so no stale capture is left behind that the new labels.csv
/// does not list; without `replace` it is refused. Anything else is refused.
pub fn prepare_output(out: &Path, replace: bool) -> Result<(), OutputError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| OutputError::Io { path, source }
    };
    let entries: Vec<std::fs::DirEntry> = match std::fs::read_dir(out) {
        Ok(d) => d.collect::<std::io::Result<_>>().map_err(io(out))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io(out)(e)),
    };
    if entries.is_empty() {
        return Ok(());
    }
    let simulated = std::fs::read(out.join(METADATA))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .is_some_and(|m| m["generator"] == GENERATOR);
    let ours = |e: &std::fs::DirEntry| {
        let name = e.file_name().to_string_lossy().into_owned();
        let capture = name.len() == 7 && name.starts_with('c') && name[1..].bytes().all(|b| b.is_ascii_digit());
        (capture && e.path().is_dir()) || name == LABELS || name == METADATA
    };
    if let Some(other) = entries.iter().find(|e| !simulated || !ours(e)) {
        let entry = other.file_name().to_string_lossy().into_owned();
        return Err(OutputError::Foreign { path: out.to_owned(), entry });
    }
    if !replace {
        return Err(OutputError::Simulated(out.to_owned()));
    }
    for e in entries {
        let path = e.path();
        if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) }.map_err(io(&path))?;
    }
    Ok(())
}

/// The capture's folder name for index `i`.
pub fn capture_name(i: usize) -> String {
    format!("c{i:06}")
}

/// Write one capture into `dir` (created if needed): PNG views, or JPEG
/// where `jpeg` (the shifted style's, [`sim::SimConfig::jpeg_views`]: the
/// stand-in for a recorded set).
pub fn write_capture(dir: &Path, capture: &Capture, jpeg: bool) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for v in View::ALL {
        let rgb = &capture.views[v.index()];
        if jpeg {
            write(&dir.join(format!("{}.jpg", v.name())), &encode_jpeg(rgb, capture.size, sim::SHIFTED_JPEG_QUALITY))?;
        } else {
            write(&dir.join(format!("{}.png", v.name())), &encode_png(rgb, capture.size))?;
        }
    }
    let mut t = String::with_capacity(tactile::TAXELS * 7);
    for (i, x) in capture.tactile.iter().enumerate() {
        let _ = write!(t, "{}{x:.3}", if i == 0 { "" } else { "," });
    }
    t.push('\n');
    write(&dir.join("tactile.csv"), t.as_bytes())?;

    let mut boxes = String::from("view,x0,y0,x1,y1,object\n");
    let mut objects =
        String::from("view,object,visible_pixels,footprint_pixels,visible_fraction,centre_x,centre_y,x0,y0,x1,y1\n");
    for v in View::ALL {
        for (k, o) in capture.objects[v.index()].iter().enumerate() {
            let b = o.bbox.map(|[a, b, c, d]| format!("{a},{b},{c},{d}")).unwrap_or_else(|| ",,,".into());
            if o.bbox.is_some() {
                let _ = writeln!(boxes, "{},{b},{k}", v.name());
            }
            let _ = writeln!(
                objects,
                "{},{k},{},{},{:.4},{:.2},{:.2},{b}",
                v.name(),
                o.visible_pixels,
                o.footprint_pixels,
                o.visible_fraction(),
                o.centre[0],
                o.centre[1]
            );
        }
    }
    write(&dir.join("boxes.csv"), boxes.as_bytes())?;
    write(&dir.join("objects.csv"), objects.as_bytes())
}

/// What a simulation run produced.
#[derive(Clone, Debug, Serialize)]
pub struct SimulationReport {
    pub captures: usize,
    /// Captures per count.
    pub per_count: Vec<usize>,
    /// Per count: captures in which some object is hidden in >= 3 views.
    pub occluded_per_count: Vec<usize>,
    #[serde(skip)]
    pub elapsed: Duration,
}

impl SimulationReport {
    /// Share of captures with count >= `min` in which some object is hidden in 3+ views.
    pub fn occluded_share(&self, min: usize) -> f64 {
        let n: usize = self.per_count.iter().skip(min).sum();
        let k: usize = self.occluded_per_count.iter().skip(min).sum();
        if n == 0 { 0.0 } else { k as f64 / n as f64 }
    }
}

#[derive(Serialize)]
struct Metadata<'a> {
    format: u32,
    generator: &'a str,
    generator_version: &'a str,
    seed: u64,
    options: &'a SimConfig,
    count_probabilities: Vec<f64>,
    hidden_fraction: f32,
    report: &'a SimulationReport,
}

/// Simulate `config.n` captures into `out` in the capture format, in
/// parallel on the current rayon pool, ticking `progress` once per capture.
pub fn simulate_to_dir(config: &SimConfig, out: &Path, progress: &ProgressBar) -> std::io::Result<SimulationReport> {
    let start = Instant::now();
    std::fs::create_dir_all(out)?;
    let stats: std::io::Result<Vec<(usize, bool)>> = (0..config.n)
        .into_par_iter()
        .map(|i| {
            let capture =
                sim::simulate_capture(config, i).map_err(|e| std::io::Error::other(format!("capture {i}: {e}")))?;
            write_capture(&out.join(capture_name(i)), &capture, config.jpeg_views())?;
            progress.inc(1);
            Ok((capture.count, capture.heavily_occluded()))
        })
        .collect();
    // A failed simulation leaves no partial dataset behind (no labels.csv was
    // written yet; the captures it wrote go).
    let stats = stats.inspect_err(|_| {
        for i in 0..config.n {
            let _ = std::fs::remove_dir_all(out.join(capture_name(i)));
        }
    })?;

    let mut labels = String::from("capture,count,shape\n");
    let mut per_count = vec![0; config.max_count + 1];
    let mut occluded_per_count = vec![0; config.max_count + 1];
    for (i, &(count, occluded)) in stats.iter().enumerate() {
        let _ = writeln!(labels, "{},{count},{}", capture_name(i), config.shape.name());
        per_count[count] += 1;
        occluded_per_count[count] += occluded as usize;
    }
    write(&out.join(LABELS), labels.as_bytes())?;
    let report = SimulationReport { captures: config.n, per_count, occluded_per_count, elapsed: start.elapsed() };
    let meta = Metadata {
        format: 1,
        generator: GENERATOR,
        generator_version: env!("CARGO_PKG_VERSION"),
        seed: config.seed,
        options: config,
        count_probabilities: config.counts.probabilities(config.shape, config.max_count),
        hidden_fraction: sim::HIDDEN_FRACTION,
        report: &report,
    };
    let mut f = std::fs::File::create(out.join(METADATA))?;
    serde_json::to_writer_pretty(&mut f, &meta)?;
    f.write_all(b"\n")?;
    Ok(SimulationReport { elapsed: start.elapsed(), ..report })
}
