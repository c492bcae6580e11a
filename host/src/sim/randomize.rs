//! Domain randomisation, opt-in per kind (`--randomize`): wider ranges and
//! more kinds of what the standard style draws, for models that must meet
//! other cells than the simulator's. What [`super::Style::Shifted`] shows
//! (ring patterns, its light tints, caps and ribbons) stays out of it, so
//! that style remains a test of looks no training run has seen.
//!
//! Every draw here comes after the standard world's and only for the kinds
//! asked for, so with none asked the simulator's output is byte for byte
//! what it was.

use super::render::{Material, Part, World};
use super::{ObjectShape, geom::Solid, random_colour};
use parry3d::math::{Mat3, Vec3};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::fmt;
use std::str::FromStr;

/// Which kinds of randomisation a simulated set draws.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Randomize {
    /// Other objects in the bin under the hand, of the held kind and others
    /// (not counted: they are not in the hand).
    pub clutter: bool,
    /// Smooth noise textures on the table, walls and bin.
    pub texture: bool,
    /// Any light colour, a wider range of direction, intensity, ambient and exposure.
    pub light: bool,
    /// Wider jitter of the cameras' pose and field of view.
    pub camera: bool,
    /// Objects, hand and bin from matte to mirror-like.
    pub material: bool,
    /// Out-of-focus optics: a blur on about half the views.
    pub blur: bool,
    /// Sensor noise from 0.5 to 8 levels.
    pub noise: bool,
    /// JPEG compression of each view at quality 40..=95.
    pub jpeg: bool,
    /// Another hand's look: links 0.7-1.5 times as thick, the palm a box of
    /// other proportions or a disc, a flange on the wrist, palm, fingers and
    /// wrist each their own colour (a look, not physics: the grasp is the
    /// one simulated).
    #[serde(default)]
    pub hand: bool,
    /// Another cell's framing: each camera further out or with a wider lens
    /// (the hand 1-2 times smaller, filling 25-100 % of the area it fills in
    /// the standard framing), the grasp anywhere in the view that keeps it
    /// in (the image centre shifted), and rolled up to 25 degrees more.
    #[serde(default)]
    pub framing: bool,
    /// A studio instead of the patterned room, on six captures in ten: table,
    /// walls and bin plain or softly shaded, pale and nearly grey (the
    /// seamless backdrops of a bench cell, which the standard room's
    /// saturated stripes and checks never are).
    #[serde(default)]
    pub backdrop: bool,
}

impl Randomize {
    /// The kinds by name, in the order `--randomize` lists them.
    pub const KINDS: [&str; 11] =
        ["clutter", "texture", "light", "camera", "material", "blur", "noise", "jpeg", "hand", "framing", "backdrop"];

    /// Every kind.
    pub const ALL: Randomize = Randomize {
        clutter: true,
        texture: true,
        light: true,
        camera: true,
        material: true,
        blur: true,
        noise: true,
        jpeg: true,
        hand: true,
        framing: true,
        backdrop: true,
    };

    fn flags(&self) -> [bool; 11] {
        [
            self.clutter,
            self.texture,
            self.light,
            self.camera,
            self.material,
            self.blur,
            self.noise,
            self.jpeg,
            self.hand,
            self.framing,
            self.backdrop,
        ]
    }

    /// Whether any kind is on.
    pub fn any(&self) -> bool {
        self.flags().iter().any(|&f| f)
    }
}

/// `none`, `all`, or kinds separated by commas (`blur,jpeg,clutter`).
impl FromStr for Randomize {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let [clutter, texture, light, camera, material, blur, noise, jpeg, hand, framing, backdrop] =
            parse_kinds(s, Randomize::KINDS)?;
        Ok(Randomize { clutter, texture, light, camera, material, blur, noise, jpeg, hand, framing, backdrop })
    }
}

impl fmt::Display for Randomize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&show_kinds(self.flags(), Randomize::KINDS))
    }
}

/// Parse `none`, `all`, or some of `kinds` separated by commas into one flag
/// per kind (the form of `--randomize` and `--shifted-parts`).
pub(crate) fn parse_kinds<const N: usize>(s: &str, kinds: [&str; N]) -> Result<[bool; N], String> {
    match s.trim() {
        "none" | "" => return Ok([false; N]),
        "all" => return Ok([true; N]),
        _ => {}
    }
    let mut flags = [false; N];
    for kind in s.split(',').map(str::trim) {
        let i = kinds
            .iter()
            .position(|k| *k == kind)
            .ok_or_else(|| format!("unknown kind `{kind}`: use none, all, or some of {}", kinds.join(",")))?;
        flags[i] = true;
    }
    Ok(flags)
}

/// The inverse of [`parse_kinds`]: `none`, `all`, or the kinds that are on.
pub(crate) fn show_kinds<const N: usize>(flags: [bool; N], kinds: [&str; N]) -> String {
    let on: Vec<&str> = kinds.iter().zip(flags).filter(|(_, on)| *on).map(|(k, _)| *k).collect();
    match on.len() {
        0 => "none".into(),
        n if n == N => "all".into(),
        _ => on.join(","),
    }
}

/// Redraw the world's materials, surfaces and light, and add clutter, as `r` asks.
pub fn world<R: Rng>(world: &mut World, shape: ObjectShape, r: Randomize, rng: &mut R) {
    if r.material {
        // One new finish for the hand (palm and fingers alike), half the time
        // a new colour too; each held object its own finish.
        let hand = (rng.random_range(0.0..1.0), rng.random_range(4.0..150.0));
        let hand_colour = rng.random_bool(0.5).then(|| random_colour(rng) * rng.random_range(0.1..0.9));
        for (i, part) in world.parts.iter_mut().enumerate() {
            let m = &mut part.material;
            if part.object.is_some() {
                (m.specular, m.shininess) = (rng.random_range(0.0..1.0), rng.random_range(4.0..150.0));
            } else if i != super::render::ARM_PART {
                (m.specular, m.shininess) = hand;
                if let Some(c) = hand_colour {
                    m.albedo = c;
                }
            }
        }
        world.room.bin.specular = rng.random_range(0.0..0.6);
    }
    if r.texture {
        let room = &mut world.room;
        for p in std::iter::once(&mut room.table).chain(room.wall.iter_mut()) {
            if rng.random_bool(0.6) {
                p.noise = true;
                p.frequency = rng.random_range(5.0..60.0);
            }
        }
    }
    if r.light {
        let el = rng.random_range(10.0f32..85.0).to_radians();
        let az = rng.random_range(0.0..2.0 * PI);
        let light = &mut world.light;
        light.direction = Vec3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin());
        let tint = Vec3::new(rng.random_range(0.6..1.2), rng.random_range(0.6..1.2), rng.random_range(0.6..1.2));
        light.colour = tint * rng.random_range(0.4..1.8);
        light.ambient = (Vec3::splat(0.5) + random_colour(rng) * 0.5) * rng.random_range(0.05..0.5);
        light.exposure = rng.random_range(0.5..1.8);
    }
    if r.noise {
        world.light.noise = rng.random_range(0.5..8.0);
    }
    if r.clutter {
        clutter(world, shape, rng);
    }
    if r.hand {
        hand(world, rng);
    }
    if r.backdrop && rng.random_bool(0.6) {
        backdrop(&mut world.room, rng);
    }
}

/// A pale, nearly grey surface colour (linear), as a painted backdrop or a
/// bench top is: grey 0.45-0.95 in sRGB, a tenth to a quarter of it a hue.
fn studio_colour<R: Rng>(rng: &mut R) -> Vec3 {
    let grey = Vec3::splat(super::linear(rng.random_range(0.45..0.95)));
    let tint = rng.random_range(0.0..0.25);
    grey * (1.0 - tint) + random_colour(rng) * tint
}

/// [`Randomize::backdrop`]: one colour for every wall (a seamless backdrop),
/// another for the table, the bin the table's and a tray's height (0.5-3 cm:
/// a bench, not a bin); each surface plain or, a third of the time, a soft
/// shading between two close tones.
fn backdrop<R: Rng>(room: &mut super::render::Room, rng: &mut R) {
    let (wall, table) = (studio_colour(rng), studio_colour(rng));
    let studio = |colour: Vec3, rng: &mut R| super::render::Pattern {
        a: colour,
        b: colour * rng.random_range(0.75..0.95),
        frequency: if rng.random_bool(1.0 / 3.0) { rng.random_range(1.0..4.0) } else { 0.0 },
        checker: false,
        rings: false,
        noise: true,
        sin: 0.0,
        cos: 1.0,
    };
    for w in room.wall.iter_mut() {
        *w = studio(wall, rng);
    }
    room.table = studio(table, rng);
    room.bin.albedo = table * rng.random_range(0.85..1.0);
    room.bin_height = rng.random_range(0.005..0.03);
}

/// A colour a gripper part may have: dark or light metal, black or white
/// plastic, or a coloured anodised or painted finish.
fn hand_colour<R: Rng>(rng: &mut R) -> Vec3 {
    match rng.random_range(0..4) {
        0 => Vec3::splat(rng.random_range(0.02..0.1)),
        1 => Vec3::splat(rng.random_range(0.3..0.85)),
        _ => random_colour(rng) * rng.random_range(0.15..0.8),
    }
}

/// Another hand's look ([`Randomize::hand`]): the palm (part 0), the wrist
/// (part [`super::render::ARM_PART`]) and every finger link redrawn.
fn hand<R: Rng>(world: &mut World, rng: &mut R) {
    let thick = rng.random_range(0.7..1.5f32);
    let (palm_colour, finger_colour, wrist_colour) = (hand_colour(rng), hand_colour(rng), hand_colour(rng));
    let arm = super::render::ARM_PART;
    let Some(Solid::Cuboid { center, axes, half }) = world.parts.first().map(|p| p.solid) else { return };
    world.parts[0].solid = if rng.random_bool(0.4) {
        // A disc, as many grippers' palms are, about as wide as the box.
        let r = half.x.max(half.y) * rng.random_range(0.85..1.1);
        let h = axes * Vec3::Z * half.z * rng.random_range(0.6..1.6);
        Solid::Cylinder { a: center - h, b: center + h, radius: r }
    } else {
        let scale = Vec3::new(rng.random_range(0.8..1.1), rng.random_range(0.8..1.1), rng.random_range(0.6..1.6));
        Solid::Cuboid { center, axes, half: half * scale }
    };
    world.parts[0].material.albedo = palm_colour;
    let wrist = world.parts.get(arm).map(|p| p.solid);
    if let Some(Solid::Cylinder { a, b, radius }) = wrist {
        world.parts[arm].solid = Solid::Cylinder { a, b, radius: radius * rng.random_range(0.7..1.3) };
        world.parts[arm].material.albedo = wrist_colour;
        if rng.random_bool(0.5) {
            // A flange between the wrist and the palm.
            let up = (b - a).normalize_or_zero() * rng.random_range(0.008..0.02);
            let material = Material { albedo: hand_colour(rng), ..world.parts[arm].material };
            let solid = Solid::Cylinder { a, b: a + up, radius: radius * rng.random_range(1.2..1.6) };
            world.parts.push(Part { solid, material, object: None });
        }
    }
    for (i, part) in world.parts.iter_mut().enumerate() {
        if let (true, Solid::Capsule { a, b, radius }) = (i > arm && part.object.is_none(), part.solid) {
            part.solid = Solid::Capsule { a, b, radius: radius * thick };
            part.material.albedo = finger_colour;
        }
    }
}

/// 3 to 8 loose objects lying in the bin: half of the held kind (what a real
/// bin holds), half spheres, bottles or boxes of other sizes and colours.
fn clutter<R: Rng>(world: &mut World, shape: ObjectShape, rng: &mut R) {
    let [bx, by] = world.room.bin_centre;
    let [hx, hy] = world.room.bin_half;
    for _ in 0..rng.random_range(3..=8) {
        let (x, y) = (bx + rng.random_range(-hx..hx) * 0.85, by + rng.random_range(-hy..hy) * 0.85);
        let kind = if rng.random_bool(0.5) { shape } else { ObjectShape::ALL[rng.random_range(0..3)] };
        let scale = if kind == shape { 1.0 } else { rng.random_range(0.6..1.6) };
        let material = Material {
            albedo: random_colour(rng),
            specular: rng.random_range(0.05..0.6),
            shininess: rng.random_range(10.0..80.0),
        };
        let spin = rng.random_range(0.0..2.0 * PI);
        let solid = match kind {
            ObjectShape::Sphere => {
                let r = 0.020 * scale;
                Solid::Sphere { center: Vec3::new(x, y, 0.005 + r), radius: r }
            }
            ObjectShape::Cylinder => {
                // Lying on its side.
                let (r, half) = (0.0115 * scale, 0.0305 * scale);
                let axis = Vec3::new(spin.cos(), spin.sin(), 0.0) * half;
                let c = Vec3::new(x, y, 0.005 + r);
                Solid::Cylinder { a: c - axis, b: c + axis, radius: r }
            }
            ObjectShape::Cube => {
                let h = 0.0254 * scale;
                Solid::Cuboid {
                    center: Vec3::new(x, y, 0.005 + h),
                    axes: Mat3::from_rotation_z(spin),
                    half: Vec3::splat(h),
                }
            }
        };
        world.parts.push(Part { solid, material, object: None });
    }
}

/// The cameras' jitter with `camera` on: azimuth +-12 degrees, 0.26-0.40 m,
/// elevation -10..30 degrees, +-2 cm aim, roll +-10 degrees, field of view
/// 24-40 degrees (standard: [`super::STANDARD_CAMERAS`]).
pub(crate) const CAMERAS: super::CameraJitter = super::CameraJitter {
    azimuth: 12.0,
    distance: 0.26..0.40,
    elevation: -10.0..30.0,
    aim: 0.02,
    roll: 10.0,
    fov: 24.0..40.0,
};

/// One rendered view through the optics and the encoder `r` asks for: a
/// blur once or twice on about half the views, a JPEG round trip.
pub fn view<R: Rng>(img: &mut Vec<u8>, size: u32, r: Randomize, rng: &mut R) {
    if r.blur && rng.random_bool(0.5) {
        for _ in 0..rng.random_range(1..=2) {
            super::blur(img, size as usize);
        }
    }
    if r.jpeg {
        let quality = rng.random_range(40..=95u8);
        let bytes = crate::codec::encode_jpeg(img, size, quality);
        if let Ok(decoded) = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg) {
            *img = decoded.to_rgb8().into_raw();
        }
    }
}

/// [`Randomize::framing`]: each camera zoomed out 1-2 times (the hand's
/// image that much smaller), its image centre moved so the grasp sits
/// anywhere the zoom leaves room for (up to 90 % of the margin), and rolled
/// up to 25 degrees more about its axis.
pub(crate) fn frame<R: Rng>(camera: &mut super::render::Camera, rng: &mut R) {
    let zoom = rng.random_range(1.0f32..2.0);
    camera.focal /= zoom;
    let half = camera.size as f32 * 0.5;
    let room = 0.9 * half * (1.0 - 1.0 / zoom);
    camera.centre[0] += rng.random_range(-room..=room);
    camera.centre[1] += rng.random_range(-room..=room);
    let (s, c) = rng.random_range(-25.0f32..25.0).to_radians().sin_cos();
    let (right, down) = (camera.right, camera.down);
    camera.right = right * c + down * s;
    camera.down = down * c - right * s;
}
