//! A second look: four-view captures from a renderer and scene built apart
//! from the simulator's, for testing how the models transfer to a cell they
//! never saw. Randomising the simulator only tests its own space; this look
//! has another gripper ([`scene`]: a round palm, three three-link fingers of
//! rounded boxes), other objects (ping-pong balls, pill bottles, gift boxes),
//! another camera rig (further away, aimed below the grasp so the hand sits
//! small and high in a 4:3 frame), plain studio scenes, another renderer
//! ([`render`]: signed distance fields, soft shadows), and its own sensor
//! (exposure, white balance, gamma, noise, JPEG at 160 x 120).
//!
//! Nothing trains on it: `handcount second-look` writes a set in the
//! capture format, and the seeds' roles (which set decides, which reports)
//! are in docs/SEEDS.md.

pub mod render;
pub mod scene;

use crate::sim::{CountSpec, ObjectShape, capture_rng};
use handcount_core::View;
use parry3d::math::{Mat3, Vec3};
use rand::Rng;
use rayon::prelude::*;
use render::{Camera, Scene, Stage};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::fmt::Write as _;
use std::path::Path;

/// The `generator` this look's `dataset.json` names.
pub const GENERATOR: &str = "handcount second-look";

/// The views' size: a 4:3 camera, as recorded cells often have.
pub const WIDTH: u32 = 160;
pub const HEIGHT: u32 = 120;

/// Options of a second-look set; with the seed they fix every byte.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SecondLook {
    pub shape: ObjectShape,
    pub n: usize,
    pub seed: u64,
    pub max_count: usize,
    pub counts: CountSpec,
}

/// One capture: four 4:3 views (RGB8, [`View::ALL`] order) and the count.
pub struct Capture {
    pub count: usize,
    pub views: [Vec<u8>; 4],
    /// Per view, per object: pixels where it shows.
    pub visible: [Vec<u32>; 4],
}

/// Azimuth (radians) of each camera round the hand, in [`View::ALL`] order
/// (back, front, left, right).
const AZIMUTH: [f32; 4] = [PI, 0.0, PI / 2.0, -PI / 2.0];

/// Keep drawing grasps until one fits in the hand (they nearly always do).
const GRASP_TRIES: usize = 500;

/// The random stream of capture `index` (its own salt: a second-look set
/// never shares draws with a simulated set of the same seed).
fn rng_of(seed: u64, index: usize) -> rand_chacha::ChaCha8Rng {
    capture_rng(seed ^ 0x5ec0_d100_c000_0000, index)
}

impl SecondLook {
    pub fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.n >= 1, "--n must be at least 1");
        anyhow::ensure!((1..=5).contains(&self.max_count), "--max {} is out of range 1..=5", self.max_count);
        Ok(())
    }

    /// Capture `index` of the set.
    pub fn capture(&self, index: usize) -> anyhow::Result<Capture> {
        let mut rng = rng_of(self.seed, index);
        // Counts are drawn as the simulator draws them (not scene code).
        let count = crate::sim::draw_count(&mut rng, &self.counts.probabilities(self.shape, self.max_count));
        let grasp = (0..GRASP_TRIES)
            .find_map(|_| scene::grasp(self.shape, count, &mut rng))
            .ok_or_else(|| anyhow::anyhow!("capture {index}: no grasp of {count} fits in {GRASP_TRIES} tries"))?;
        // The hand in the cell: palm down, turned and tilted a little.
        let rot = Mat3::from_rotation_z(rng.random_range(0.0..2.0 * PI))
            * Mat3::from_rotation_x(rng.random_range(-0.12..0.12))
            * Mat3::from_rotation_y(rng.random_range(-0.12..0.12));
        let scene = Scene::new(grasp.pieces.iter().map(|p| p.placed(rot, Vec3::ZERO)).collect());
        let stage = stage(&mut rng);
        let sensor = Sensor::draw(&mut rng);
        // The rig: further than the simulator's cameras, aimed below the
        // grasp, so the hand sits small and high in the frame.
        let aim = Vec3::new(0.0, 0.0, grasp.lowest * 0.5 - rng.random_range(0.01..0.04));
        let mut views: [Vec<u8>; 4] = Default::default();
        let mut visible: [Vec<u32>; 4] = Default::default();
        for v in View::ALL {
            let az = AZIMUTH[v.index()] + rng.random_range(-0.14..0.14);
            let el = rng.random_range(0.05..0.3f32);
            let dist = rng.random_range(0.40..0.50);
            let pos = aim + Vec3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()) * dist;
            let cam = Camera::look_at(
                pos,
                aim,
                rng.random_range(-0.08..0.08),
                rng.random_range(34f32..42.0).to_radians(),
                WIDTH,
                HEIGHT,
            );
            let (linear, seen) = scene.render(&stage, &cam, count);
            views[v.index()] = sensor.expose(&linear, &mut rng);
            visible[v.index()] = seen;
        }
        Ok(Capture { count, views, visible })
    }

    /// Write the set into `out` (an empty or new folder; with `replace`, a
    /// set this command wrote before is cleared first) in the capture
    /// format: JPEG views, `labels.csv`, `dataset.json`.
    pub fn write(&self, out: &Path, replace: bool, bar: &indicatif::ProgressBar) -> anyhow::Result<Vec<usize>> {
        self.check()?;
        prepare(out, replace)?;
        let counts: Vec<usize> = (0..self.n)
            .into_par_iter()
            .map(|i| -> anyhow::Result<usize> {
                let c = self.capture(i)?;
                let dir = out.join(crate::dataset::write::capture_name(i));
                std::fs::create_dir_all(&dir)?;
                let quality = rng_of(self.seed ^ 1, i).random_range(70..=92u8);
                for v in View::ALL {
                    let path = dir.join(format!("{}.jpg", v.name()));
                    std::fs::write(&path, jpeg(&c.views[v.index()], quality))
                        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                }
                bar.inc(1);
                Ok(c.count)
            })
            .collect::<anyhow::Result<_>>()
            // A failed set leaves nothing behind (no labels.csv was written yet).
            .inspect_err(|_| {
                for i in 0..self.n {
                    let _ = std::fs::remove_dir_all(out.join(crate::dataset::write::capture_name(i)));
                }
            })?;
        let mut labels = String::from("capture,count,shape\n");
        for (i, c) in counts.iter().enumerate() {
            let _ = writeln!(labels, "{},{c},{}", crate::dataset::write::capture_name(i), self.shape.name());
        }
        std::fs::write(out.join(crate::dataset::LABELS), labels)?;
        let meta = serde_json::json!({
            "format": 1,
            "generator": GENERATOR,
            "generator_version": env!("CARGO_PKG_VERSION"),
            "seed": self.seed,
            "options": self,
            "view_size": [WIDTH, HEIGHT],
        });
        std::fs::write(out.join(crate::dataset::METADATA), serde_json::to_string_pretty(&meta)? + "\n")?;
        Ok(counts)
    }
}

/// Refuse to write into a folder holding anything but a set this command
/// wrote; clear such a set only when `replace`.
fn prepare(out: &Path, replace: bool) -> anyhow::Result<()> {
    let Ok(entries) = std::fs::read_dir(out) else { return Ok(()) };
    let entries: Vec<_> = entries.collect::<std::io::Result<_>>()?;
    if entries.is_empty() {
        return Ok(());
    }
    let ours = std::fs::read(out.join(crate::dataset::METADATA))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .is_some_and(|m| m["generator"] == GENERATOR);
    anyhow::ensure!(ours, "{} is not empty and holds no second-look set: choose an empty or new folder", out.display());
    anyhow::ensure!(replace, "{} already holds a second-look set; pass --force to replace it", out.display());
    for e in entries {
        let path = e.path();
        if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) }?;
    }
    Ok(())
}

fn jpeg(rgb: &[u8], quality: u8) -> Vec<u8> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(rgb, WIDTH, HEIGHT, image::ExtendedColorType::Rgb8)
        .expect("encoding to memory cannot fail");
    out
}

/// A plain studio: one floor colour, one backdrop, one light.
fn stage<R: Rng>(rng: &mut R) -> Stage {
    let grey = |v: f32| Vec3::splat(v);
    let floors =
        [grey(0.35), grey(0.12), Vec3::new(0.42, 0.36, 0.28), Vec3::new(0.12, 0.2, 0.32), Vec3::new(0.2, 0.3, 0.18)];
    let floor = floors[rng.random_range(0..floors.len())] * rng.random_range(0.7..1.2);
    let backdrops = [grey(0.6), grey(0.2), Vec3::new(0.55, 0.6, 0.7), Vec3::new(0.65, 0.6, 0.5)];
    let horizon = backdrops[rng.random_range(0..backdrops.len())] * rng.random_range(0.6..1.1);
    let el = rng.random_range(0.6..1.4f32);
    let az = rng.random_range(0.0..2.0 * PI);
    let tints = [Vec3::new(1.0, 0.92, 0.8), Vec3::ONE, Vec3::new(0.85, 0.92, 1.05)];
    let light = tints[rng.random_range(0..tints.len())] * rng.random_range(0.8..1.4);
    Stage {
        floor_z: -rng.random_range(0.35..0.6),
        floor,
        horizon,
        zenith: horizon * 1.15,
        light_dir: Vec3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()),
        light,
        ambient: Vec3::splat(rng.random_range(0.15..0.4)),
        shadow_hardness: rng.random_range(6.0..24.0),
    }
}

/// The camera's electronics: exposure, white balance, gamma, noise, a
/// slight optical blur on some cameras.
struct Sensor {
    exposure: f32,
    balance: Vec3,
    gamma: f32,
    noise: f32,
    blur: bool,
}

impl Sensor {
    fn draw<R: Rng>(rng: &mut R) -> Sensor {
        let mut wb = || rng.random_range(0.92..1.08f32);
        let balance = Vec3::new(wb(), wb(), wb());
        Sensor {
            exposure: rng.random_range(0.8..1.3),
            balance,
            gamma: rng.random_range(2.0..2.5),
            noise: rng.random_range(1.0..3.5),
            blur: rng.random_bool(0.3),
        }
    }

    fn expose<R: Rng>(&self, linear: &[Vec3], rng: &mut R) -> Vec<u8> {
        let (w, h) = (WIDTH as usize, HEIGHT as usize);
        let src: Vec<Vec3> = if self.blur {
            // A 3x3 binomial blur.
            let at = |x: isize, y: isize| {
                linear[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize]
            };
            (0..h * w)
                .map(|i| {
                    let (x, y) = ((i % w) as isize, (i / w) as isize);
                    let mut s = Vec3::ZERO;
                    for (dy, wy) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                        for (dx, wx) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                            s += at(x + dx, y + dy) * (wx * wy);
                        }
                    }
                    s / 16.0
                })
                .collect()
        } else {
            linear.to_vec()
        };
        let mut out = Vec::with_capacity(w * h * 3);
        for c in src {
            let c = c * self.balance * self.exposure;
            for k in 0..3 {
                // Box-Muller: one normal draw per channel.
                let (u1, u2): (f32, f32) = (rng.random_range(1e-6..1.0), rng.random());
                let n = (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos();
                let v = 255.0 * c[k].clamp(0.0, 1.0).powf(1.0 / self.gamma) + n * self.noise;
                out.push(v.round().clamp(0.0, 255.0) as u8);
            }
        }
        out
    }
}
