//! The four-view grasp simulator: a hand that has just lifted a grasp out of a
//! bin ([`scene`]), seen by four jittered pinhole cameras ([`render`]), with
//! simulated tactile pads ([`tactile`]).
//!
//! Every capture draws from its own random stream, `ChaCha8(seed)` on stream
//! `index`, so a capture depends only on the seed, the options and its index:
//! output is byte-identical whatever the thread count.

pub mod geom;
pub mod randomize;
pub mod render;
pub mod scene;
pub mod tactile;

use geom::Solid;
use handcount_core::View;
use parry3d::math::{Mat3, Pose, Rot3 as Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
pub use randomize::Randomize;
use render::{Camera, Lighting, Material, ObjectInView, Part, Pattern, Room, World};
pub use scene::{Grasp, ObjectShape};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::fmt;
use std::str::FromStr;

/// How the counts of a simulated set are distributed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CountSpec {
    /// The imbalance of the source paper's data set for the shape.
    Paper,
    /// Every count from 0 to the maximum equally likely.
    Balanced,
    /// Explicit relative weights for counts 0, 1, 2, ...
    Weights(Vec<f64>),
}

impl FromStr for CountSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(CountSpec::Paper),
            // As a count prior, balanced counts are the uniform prior.
            "balanced" | "uniform" => Ok(CountSpec::Balanced),
            list => {
                let w: Result<Vec<f64>, _> = list.split(',').map(|x| x.trim().parse::<f64>()).collect();
                match w {
                    Ok(w)
                        if !w.is_empty()
                            && w.iter().all(|x| x.is_finite() && *x >= 0.0)
                            && w.iter().sum::<f64>() > 0.0 =>
                    {
                        Ok(CountSpec::Weights(w))
                    }
                    _ => Err(format!(
                        "`{s}`: expected `paper`, `balanced` (or `uniform`), or comma-separated weights >= 0 for counts 0,1,2,... (not all zero)"
                    )),
                }
            }
        }
    }
}

impl fmt::Display for CountSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CountSpec::Paper => f.write_str("paper"),
            CountSpec::Balanced => f.write_str("balanced"),
            CountSpec::Weights(w) => {
                let s: Vec<String> = w.iter().map(|x| x.to_string()).collect();
                f.write_str(&s.join(","))
            }
        }
    }
}

/// Captures per count (0, 1, 2, 3, 4+) in the source paper's simulated sets.
pub fn paper_histogram(shape: ObjectShape) -> [f64; 5] {
    match shape {
        ObjectShape::Sphere => [1211.0, 2674.0, 1752.0, 558.0, 105.0],
        ObjectShape::Cylinder => [5008.0, 3777.0, 1461.0, 380.0, 173.0],
        ObjectShape::Cube => [1221.0, 381.0, 140.0, 40.0, 18.0],
    }
}

impl CountSpec {
    /// Normalised probabilities of counts `0..=max`.
    pub fn probabilities(&self, shape: ObjectShape, max: usize) -> Vec<f64> {
        let mut w = vec![0.0; max + 1];
        match self {
            CountSpec::Paper => {
                let h = paper_histogram(shape);
                for (c, wc) in w.iter_mut().enumerate().take(4) {
                    *wc = h[c];
                }
                if max >= 4 {
                    let share = h[4] / (max - 3) as f64;
                    for wc in &mut w[4..] {
                        *wc = share;
                    }
                }
            }
            CountSpec::Balanced => w.iter_mut().for_each(|x| *x = 1.0),
            CountSpec::Weights(list) => {
                for (c, wc) in w.iter_mut().enumerate() {
                    *wc = list.get(c).copied().unwrap_or(0.0);
                }
            }
        }
        let total: f64 = w.iter().sum();
        if total > 0.0 {
            w.iter_mut().for_each(|x| *x /= total);
        } else {
            w.iter_mut().for_each(|x| *x = 1.0 / (max + 1) as f64);
        }
        w
    }
}

/// How the simulated world looks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    /// What every model trains on: random object colours and materials,
    /// striped, checked or plain room surfaces, a warm-to-cool light.
    #[default]
    Standard,
    /// A look training never sees, standing in for a recorded cell: objects
    /// like the paper's real ones (white or orange matte balls, amber bottles
    /// with a white cap, coloured boxes with a ribbon), ring-patterned room
    /// surfaces, a low, green- or magenta-tinted light, wider cameras, a
    /// slight blur and more sensor noise; views written as JPEG at quality 80
    /// (`SHIFTED_JPEG_QUALITY`).
    Shifted,
}

/// JPEG quality of the [`Style::Shifted`] views.
pub const SHIFTED_JPEG_QUALITY: u8 = 80;

/// Which parts of the [`Style::Shifted`] look a shifted set shows (all of
/// them unless asked), to find which part costs a model its accuracy. Every
/// random draw of the full look is still made, so sets that differ only
/// here hold the same grasps, hands and objects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShiftedParts {
    /// The objects' look (balls, bottles with a cap, boxes with a ribbon).
    pub objects: bool,
    /// Ring patterns on the table and walls.
    pub surfaces: bool,
    /// The low, tinted light and its stronger sensor noise.
    pub light: bool,
    /// 15 % wider fields of view.
    pub camera: bool,
    /// The [1 2 1] blur of every view.
    pub blur: bool,
    /// Views written as JPEG (PNG otherwise).
    pub jpeg: bool,
}

impl ShiftedParts {
    /// The parts by name, in the order `--shifted-parts` lists them.
    pub const KINDS: [&str; 6] = ["objects", "surfaces", "light", "camera", "blur", "jpeg"];
    pub const ALL: ShiftedParts =
        ShiftedParts { objects: true, surfaces: true, light: true, camera: true, blur: true, jpeg: true };

    fn flags(&self) -> [bool; 6] {
        [self.objects, self.surfaces, self.light, self.camera, self.blur, self.jpeg]
    }

    fn is_all(&self) -> bool {
        *self == ShiftedParts::ALL
    }
}

impl Default for ShiftedParts {
    fn default() -> Self {
        ShiftedParts::ALL
    }
}

/// `all`, `none`, or parts separated by commas (`objects,light`).
impl std::str::FromStr for ShiftedParts {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let [objects, surfaces, light, camera, blur, jpeg] = randomize::parse_kinds(s, ShiftedParts::KINDS)?;
        Ok(ShiftedParts { objects, surfaces, light, camera, blur, jpeg })
    }
}

impl std::fmt::Display for ShiftedParts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&randomize::show_kinds(self.flags(), ShiftedParts::KINDS))
    }
}

/// Options of a simulated data set; together with the seed they fix every byte.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    pub shape: ObjectShape,
    pub n: usize,
    pub seed: u64,
    /// Side of each square view, in pixels.
    pub size: u32,
    /// Largest count drawn.
    pub max_count: usize,
    pub counts: CountSpec,
    #[serde(default)]
    pub style: Style,
    /// Domain randomisation, per kind ([`Randomize`]; none by default).
    #[serde(default, skip_serializing_if = "is_none")]
    pub randomize: Randomize,
    /// The parts of the shifted style shown ([`ShiftedParts`]; all by default).
    #[serde(default, skip_serializing_if = "ShiftedParts::is_all")]
    pub shifted_parts: ShiftedParts,
}

fn is_none(r: &Randomize) -> bool {
    !r.any()
}

impl SimConfig {
    /// Whether the set's views are written as JPEG (the shifted style's).
    pub fn jpeg_views(&self) -> bool {
        self.style == Style::Shifted && self.shifted_parts.jpeg
    }

    /// Options the simulator can honour: a view side in
    /// [`crate::codec::VIEW_SIDES`], `max_count` within what the hand holds
    /// ([`ObjectShape::max_count`]), no more count weights than counts.
    pub fn check(&self) -> anyhow::Result<()> {
        let sides = crate::codec::VIEW_SIDES;
        anyhow::ensure!(sides.contains(&self.size), "--size {} is out of range {sides:?}", self.size);
        self.shape.check_max_count(self.max_count)?;
        anyhow::ensure!(
            self.shifted_parts.is_all() || self.style == Style::Shifted,
            "--shifted-parts picks parts of --style shifted; this set is --style standard"
        );
        if let CountSpec::Weights(w) = &self.counts {
            anyhow::ensure!(
                w.len() <= self.max_count + 1,
                "--counts gives {} weights but --max {} allows counts 0..={} only",
                w.len(),
                self.max_count,
                self.max_count
            );
        }
        Ok(())
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            shape: ObjectShape::Sphere,
            n: 100,
            seed: 0,
            size: 64,
            max_count: 5,
            counts: CountSpec::Paper,
            style: Style::Standard,
            randomize: Randomize::default(),
            shifted_parts: ShiftedParts::ALL,
        }
    }
}

/// One simulated capture: four views and the ground truth behind them.
#[derive(Clone, Debug)]
pub struct Capture {
    pub index: usize,
    pub shape: ObjectShape,
    pub count: usize,
    pub size: u32,
    /// RGB8, row-major, in [`View::ALL`] order.
    pub views: [Vec<u8>; 4],
    /// Per view, per object.
    pub objects: [Vec<ObjectInView>; 4],
    /// [`tactile::TAXELS`] readings.
    pub tactile: Vec<f32>,
    /// The settled grasp, in the hand frame.
    pub grasp: Grasp,
    /// Per object, its centre from the point the four cameras aim at, in
    /// the cameras' frame (metres; x towards the front camera, y towards the
    /// left one, z up): where it is in the scene the views show, which the
    /// views must be associated to tell (the training's `--density-mass scene`).
    pub places: Vec<[f32; 3]>,
}

/// An object counts as hidden in a view when less than this share of its
/// unoccluded footprint is visible.
pub const HIDDEN_FRACTION: f32 = 0.25;

impl Capture {
    /// How many views hide object `k` (see [`HIDDEN_FRACTION`]).
    pub fn hidden_views(&self, k: usize) -> usize {
        self.objects.iter().filter(|v| v[k].visible_fraction() < HIDDEN_FRACTION).count()
    }

    /// Whether some held object is hidden in three or more views.
    pub fn heavily_occluded(&self) -> bool {
        (0..self.count).any(|k| self.hidden_views(k) >= 3)
    }
}

/// The random stream of capture `index`.
pub fn capture_rng(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

pub(crate) fn draw_count<R: Rng>(rng: &mut R, probs: &[f64]) -> usize {
    let u: f64 = rng.random();
    let mut acc = 0.0;
    for (c, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return c;
        }
    }
    probs.iter().rposition(|&p| p > 0.0).unwrap_or(0)
}

/// Simulate capture `index` of the set described by `config`.
pub fn simulate_capture(config: &SimConfig, index: usize) -> Result<Capture, scene::SettleError> {
    let mut rng = capture_rng(config.seed, index);
    let probs = config.counts.probabilities(config.shape, config.max_count);
    let count = draw_count(&mut rng, &probs);
    simulate_with_count(config, index, count, &mut rng)
}

/// Simulate one capture holding exactly `count` objects.
pub fn simulate_with_count<R: Rng>(
    config: &SimConfig,
    index: usize,
    count: usize,
    rng: &mut R,
) -> Result<Capture, scene::SettleError> {
    // The wrist: palm down, turned and tilted at random.
    let yaw = rng.random_range(0.0..2.0 * PI);
    let tilt_axis = rng.random_range(0.0..2.0 * PI);
    let tilt = rng.random_range(0.0..15.0f32.to_radians());
    let wrist_rot = Quat::from_rotation_z(yaw)
        * Quat::from_axis_angle(Vec3::new(tilt_axis.cos(), tilt_axis.sin(), 0.0), tilt)
        * Quat::from_rotation_x(PI);
    let grasp_centre =
        Vec3::new(rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02), 0.27 + rng.random_range(-0.02..0.02));
    let wrist = Pose::from_parts(grasp_centre - wrist_rot * Vec3::new(0.0, 0.0, 0.05), wrist_rot);
    let gravity = wrist_rot.inverse() * Vec3::NEG_Z;

    let grasp = scene::settle(rng, config.shape, count, gravity)?;
    let shifted = config.style == Style::Shifted;
    let parts = config.shifted_parts;
    let mut world = build_world(&grasp, &wrist, rng);
    if shifted {
        let standard = (!parts.objects || !parts.surfaces || !parts.light).then(|| world.clone());
        shift_style(&mut world, &grasp, rng);
        if let Some(standard) = standard {
            if !parts.objects {
                world.parts = standard.parts;
            }
            if !parts.surfaces {
                world.room = standard.room;
            }
            if !parts.light {
                world.light = standard.light;
            }
        }
    }
    let r = config.randomize;
    randomize::world(&mut world, config.shape, r, rng);
    // The shifted style's cameras see more of the cell: objects come out smaller.
    let fov_scale = if shifted && parts.camera { 1.15 } else { 1.0 };
    let mut cameras = place_cameras(grasp_centre, config.size, &STANDARD_CAMERAS, fov_scale, rng);
    if r.camera {
        cameras = place_cameras(grasp_centre, config.size, &randomize::CAMERAS, 1.0, rng);
    }
    if r.framing {
        for camera in &mut cameras {
            randomize::frame(camera, rng);
        }
    }
    let mut views: [Vec<u8>; 4] = Default::default();
    let mut objects: [Vec<ObjectInView>; 4] = Default::default();
    for v in View::ALL {
        let (mut img, obj) = world.render(&cameras[v.index()], rng);
        if shifted && parts.blur {
            blur(&mut img, config.size as usize);
        }
        randomize::view(&mut img, config.size, r, rng);
        views[v.index()] = img;
        objects[v.index()] = obj;
    }
    let tactile = tactile::read(&grasp, rng);
    let places = grasp.objects.iter().map(|p| (wrist * p.translation - grasp_centre).to_array()).collect();
    Ok(Capture { index, shape: config.shape, count, size: config.size, views, objects, tactile, grasp, places })
}

/// Azimuth (radians) of each camera around the cell, in [`View::ALL`] order.
const CAMERA_AZIMUTH: [f32; 4] = [PI, 0.0, PI / 2.0, -PI / 2.0];

/// How far each camera's pose is drawn from its nominal place: half-widths
/// in degrees and metres, and ranges.
pub(crate) struct CameraJitter {
    pub azimuth: f32,
    pub distance: std::ops::Range<f32>,
    pub elevation: std::ops::Range<f32>,
    pub aim: f32,
    pub roll: f32,
    pub fov: std::ops::Range<f32>,
}

/// The standard cameras: framed on the grasp so a 40 mm sphere spans about
/// 15 px of a 64 px view (docs/SIMULATOR.md).
pub(crate) const STANDARD_CAMERAS: CameraJitter =
    CameraJitter { azimuth: 5.0, distance: 0.29..0.35, elevation: -5.0..20.0, aim: 0.01, roll: 3.0, fov: 28.0..33.0 };

/// The four cameras around `centre`, each drawn within `jitter`, their field
/// of view times `fov_scale`.
pub(crate) fn place_cameras<R: Rng>(
    centre: Vec3,
    size: u32,
    jitter: &CameraJitter,
    fov_scale: f32,
    rng: &mut R,
) -> [Camera; 4] {
    let j = jitter;
    CAMERA_AZIMUTH.map(|az| {
        let az = az + rng.random_range(-j.azimuth..j.azimuth).to_radians();
        let dist = rng.random_range(j.distance.clone());
        let elev = rng.random_range(j.elevation.clone()).to_radians();
        let pos = centre + Vec3::new(az.cos() * elev.cos(), az.sin() * elev.cos(), elev.sin()) * dist;
        let target = centre
            + Vec3::new(
                rng.random_range(-j.aim..j.aim),
                rng.random_range(-j.aim..j.aim),
                rng.random_range(-j.aim..j.aim),
            );
        let roll = rng.random_range(-j.roll..j.roll).to_radians();
        let fov = rng.random_range(j.fov.clone()).to_radians() * fov_scale;
        Camera::look_at(pos, target, roll, fov, size)
    })
}

/// Give `world` the [`Style::Shifted`] look: new materials for the held
/// objects (with a cap or ribbon as extra parts of the same object), ring
/// patterns on the room's surfaces, and a low tinted light with more noise.
/// Drawn after the standard world, so the standard style's stream is untouched.
fn shift_style<R: Rng>(world: &mut World, grasp: &Grasp, rng: &mut R) {
    let matte = |albedo: Vec3| Material { albedo, specular: 0.05, shininess: 8.0 };
    let glossy = |albedo: Vec3| Material { albedo, specular: 0.6, shininess: 90.0 };
    let white = Vec3::splat(linear(0.92));
    let mut extra = Vec::new();
    for part in world.parts.iter_mut() {
        let Some(k) = part.object else { continue };
        match (grasp.shape, part.solid) {
            (ObjectShape::Sphere, _) => {
                part.material =
                    matte(if rng.random_bool(0.5) { white } else { Vec3::new(linear(1.0), linear(0.5), linear(0.08)) });
            }
            (ObjectShape::Cylinder, Solid::Cylinder { a, b, radius }) => {
                // An amber bottle with a white cap over a quarter of its length.
                let amber = Vec3::new(linear(0.85), linear(0.42), linear(0.06)) * rng.random_range(0.7..1.0);
                part.material = glossy(amber);
                let (from, end) = if rng.random_bool(0.5) { (a, b) } else { (b, a) };
                let cap_start = from + (end - from) * 0.75;
                let cap = Solid::Cylinder { a: cap_start, b: end + (end - cap_start) * 0.02, radius: radius * 1.08 };
                extra.push(Part { solid: cap, material: matte(white), object: Some(k) });
            }
            (ObjectShape::Cube, Solid::Cuboid { center, axes, half }) => {
                // A coloured box with a ribbon around it both ways.
                let colours = [[0.8, 0.08, 0.1], [0.1, 0.25, 0.75], [0.1, 0.55, 0.2], [0.85, 0.65, 0.1]];
                let [r, g, b] = colours[rng.random_range(0..colours.len())];
                part.material = glossy(Vec3::new(linear(r), linear(g), linear(b)));
                let ribbon =
                    matte(if rng.random_bool(0.5) { white } else { Vec3::new(linear(0.9), linear(0.75), 0.1) });
                let band = half.x * 0.18;
                for thin in [0, 1] {
                    let mut h = half * 1.03;
                    h[thin] = band;
                    extra.push(Part {
                        solid: Solid::Cuboid { center, axes, half: h },
                        material: ribbon,
                        object: Some(k),
                    });
                }
            }
            _ => {}
        }
    }
    world.parts.extend(extra);
    let room = &mut world.room;
    for p in std::iter::once(&mut room.table).chain(room.wall.iter_mut()) {
        p.rings = true;
        p.frequency = rng.random_range(6.0..20.0);
    }
    let el = rng.random_range(15.0f32..35.0).to_radians();
    let az = rng.random_range(0.0..2.0 * PI);
    let tint = if rng.random_bool(0.5) { Vec3::new(0.8, 1.0, 0.8) } else { Vec3::new(1.0, 0.8, 1.0) };
    let light = &mut world.light;
    light.direction = Vec3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin());
    light.colour = tint * rng.random_range(0.8..1.4);
    light.noise = rng.random_range(3.0..6.0);
}

/// A [1 2 1] / 4 blur across and down an RGB8 `side` x `side` image (the
/// shifted style's softer optics).
fn blur(img: &mut [u8], side: usize) {
    let src = img.to_vec();
    let at = |x: usize, y: usize, c: usize| src[(y * side + x) * 3 + c] as u32;
    for y in 0..side {
        for x in 0..side {
            let (xl, xr, yu, yd) =
                (x.saturating_sub(1), (x + 1).min(side - 1), y.saturating_sub(1), (y + 1).min(side - 1));
            for c in 0..3 {
                let row = |y| at(xl, y, c) + 2 * at(x, y, c) + at(xr, y, c);
                img[(y * side + x) * 3 + c] = ((row(yu) + 2 * row(y) + row(yd) + 8) / 16) as u8;
            }
        }
    }
}

fn linear(c: f32) -> f32 {
    c.powf(2.2)
}

fn random_colour<R: Rng>(rng: &mut R) -> Vec3 {
    Vec3::new(linear(rng.random()), linear(rng.random()), linear(rng.random()))
}

fn random_pattern<R: Rng>(rng: &mut R, dim: f32) -> Pattern {
    let a = random_colour(rng) * dim;
    let b = a * rng.random_range(0.5..0.9) + random_colour(rng) * 0.1;
    let kind = rng.random_range(0..4);
    let (sin, cos) = rng.random_range(0.0..PI).sin_cos();
    Pattern {
        a,
        b,
        frequency: if kind == 0 { 0.0 } else { rng.random_range(4.0..30.0) },
        checker: kind == 3,
        rings: false,
        noise: false,
        sin,
        cos,
    }
}

fn build_world<R: Rng>(grasp: &Grasp, wrist: &Pose, rng: &mut R) -> World {
    let rot = Mat3::from_quat(wrist.rotation);
    let to_world = |p: Vec3| *wrist * p;
    let metal = if rng.random_bool(0.7) {
        Vec3::splat(rng.random_range(0.02..0.08)) + random_colour(rng) * 0.01
    } else {
        Vec3::splat(rng.random_range(0.25..0.5))
    };
    let hand_mat =
        Material { albedo: metal, specular: rng.random_range(0.2..0.5), shininess: rng.random_range(20.0..60.0) };
    let arm_mat =
        Material { albedo: Vec3::new(0.45, 0.5, 0.55) * rng.random_range(0.6..1.1), specular: 0.2, shininess: 20.0 };
    let mut parts = vec![
        Part {
            solid: Solid::Cuboid {
                center: to_world(scene::palm_pose().translation),
                axes: rot,
                half: scene::PALM_HALF,
            },
            material: hand_mat,
            object: None,
        },
        Part {
            solid: Solid::Cylinder {
                a: to_world(Vec3::new(0.0, 0.0, -0.04)),
                b: to_world(Vec3::new(0.0, 0.0, -0.3)),
                radius: 0.038,
            },
            material: arm_mat,
            object: None,
        },
    ];
    for links in grasp.hand.links() {
        for l in links {
            parts.push(Part {
                solid: Solid::Capsule { a: to_world(l.a), b: to_world(l.b), radius: l.radius },
                material: hand_mat,
                object: None,
            });
        }
    }
    for (k, pose) in grasp.objects.iter().enumerate() {
        let world = *wrist * *pose;
        let material = Material {
            albedo: random_colour(rng),
            specular: rng.random_range(0.1..0.6),
            shininess: rng.random_range(10.0..80.0),
        };
        let solid = match grasp.shape {
            ObjectShape::Sphere => Solid::Sphere { center: world.translation, radius: 0.020 },
            ObjectShape::Cylinder => {
                let axis = world.rotation * Vec3::Y * 0.0305;
                Solid::Cylinder { a: world.translation - axis, b: world.translation + axis, radius: 0.0115 }
            }
            ObjectShape::Cube => Solid::Cuboid {
                center: world.translation,
                axes: Mat3::from_quat(world.rotation),
                half: Vec3::splat(0.0254),
            },
        };
        parts.push(Part { solid, material, object: Some(k) });
    }

    let bin = Material { albedo: random_colour(rng) * 0.8, specular: 0.1, shininess: 15.0 };
    let room = Room {
        table: random_pattern(rng, 0.8),
        bin_half: [rng.random_range(0.15..0.25), rng.random_range(0.12..0.2)],
        bin_height: rng.random_range(0.06..0.16),
        bin_centre: [rng.random_range(-0.03..0.03), rng.random_range(-0.03..0.03)],
        bin,
        walls: [
            rng.random_range(0.6..1.5),
            rng.random_range(0.6..1.5),
            rng.random_range(0.6..1.5),
            rng.random_range(0.6..1.5),
        ],
        wall: [random_pattern(rng, 0.9), random_pattern(rng, 0.9), random_pattern(rng, 0.9), random_pattern(rng, 0.9)],
    };
    let el = rng.random_range(30.0f32..80.0).to_radians();
    let az = rng.random_range(0.0..2.0 * PI);
    let warm = rng.random::<f32>();
    let tint = Vec3::new(1.0, 0.85, 0.7) * warm + Vec3::new(0.8, 0.9, 1.0) * (1.0 - warm);
    let light = Lighting {
        direction: Vec3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()),
        colour: tint * rng.random_range(0.7..1.3),
        ambient: (Vec3::splat(0.7) + random_colour(rng) * 0.3) * rng.random_range(0.15..0.4),
        exposure: rng.random_range(0.7..1.4),
        noise: rng.random_range(1.0..4.0),
    };
    World { parts, room, light, object_count: grasp.objects.len() }
}
