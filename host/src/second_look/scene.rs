//! The second look's hand and what it holds, made without the simulator's
//! scene code: another gripper (a round palm on a flange, three three-link
//! fingers of rounded boxes 120 degrees apart), other objects (ping-pong
//! balls, pill bottles with a cap and a label, gift boxes with a ribbon),
//! and another way of making a grasp (objects pushed up against the palm one
//! at a time, then the fingers closed until they touch).
//!
//! Hand frame: the palm face is the plane z = 0, the hand above it, the
//! objects below (the hand hangs palm down over the bin).

use super::render::{Finish, Paint, Piece, Sdf};
use crate::sim::ObjectShape;
use parry3d::math::{Mat3, Vec3};
use rand::Rng;
use std::f32::consts::PI;

/// Radius and thickness of the palm disc.
const PALM_RADIUS: f32 = 0.054;
const PALM_THICKNESS: f32 = 0.026;
/// Where the fingers are hinged: this far from the palm's axis.
const FINGER_BASE: f32 = 0.044;
/// Finger links' lengths (proximal first), and their cross-section.
const LINKS: [f32; 3] = [0.056, 0.042, 0.030];
const FINGER_HALF_WIDTH: f32 = 0.010;
const FINGER_HALF_THICKNESS: f32 = 0.006;
const FINGER_ROUND: f32 = 0.003;

/// Sizes of the held objects (metres): a ping-pong ball, a pill bottle, a gift box.
const BALL_RADIUS: f32 = 0.020;
const BOTTLE_RADIUS: f32 = 0.0135;
const BOTTLE_HALF_LENGTH: f32 = 0.029;
const BOX_HALF: f32 = 0.023;

/// One held object: its pieces (a bottle is a body and a cap), and points on
/// its surface the packing tests against what is already placed.
struct Held {
    pieces: Vec<Piece>,
    surface: Vec<Vec3>,
}

fn finish(albedo: Vec3, specular: f32, shininess: f32) -> Finish {
    Finish { albedo, specular, shininess }
}

/// An sRGB-ish colour to linear light.
fn linear(r: f32, g: f32, b: f32) -> Vec3 {
    Vec3::new(r.powf(2.2), g.powf(2.2), b.powf(2.2))
}

fn random_unit<R: Rng>(rng: &mut R) -> Vec3 {
    loop {
        let v = Vec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        let l = v.length();
        if l > 0.05 && l <= 1.0 {
            return v / l;
        }
    }
}

/// Points spread over a sphere of `radius` about `centre`.
fn sphere_points(centre: Vec3, radius: f32, n: usize) -> Vec<Vec3> {
    // A Fibonacci lattice: even spacing without random draws.
    let golden = PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - z * z).sqrt();
            let a = golden * i as f32;
            centre + Vec3::new(r * a.cos(), r * a.sin(), z) * radius
        })
        .collect()
}

/// A held object of `shape` at `centre` turned by `turn`, with its paint drawn from `rng`.
fn held<R: Rng>(shape: ObjectShape, centre: Vec3, turn: Mat3, object: usize, rng: &mut R) -> Held {
    let piece = |sdf, paint| Piece { sdf, paint, object: Some(object) };
    match shape {
        ObjectShape::Sphere => {
            // Ping-pong balls: white or orange, matte with a faint sheen.
            let albedo = if rng.random_bool(0.5) { linear(0.93, 0.93, 0.9) } else { linear(0.98, 0.5, 0.1) };
            let f = finish(albedo, rng.random_range(0.05..0.25), rng.random_range(10.0..30.0));
            Held {
                pieces: vec![piece(Sdf::Sphere { centre, radius: BALL_RADIUS }, Paint::Plain(f))],
                surface: sphere_points(centre, BALL_RADIUS, 40),
            }
        }
        ObjectShape::Cylinder => {
            // Pill bottles: amber, white or blue plastic, a white or black cap, often a paper label.
            let axis = turn * Vec3::Z;
            let (a, b) = (centre - axis * BOTTLE_HALF_LENGTH, centre + axis * BOTTLE_HALF_LENGTH);
            let body = match rng.random_range(0..3) {
                0 => finish(linear(0.62, 0.32, 0.08), 0.6, 60.0),
                1 => finish(linear(0.92, 0.92, 0.92), 0.3, 30.0),
                _ => finish(linear(0.2, 0.35, 0.7), 0.5, 50.0),
            };
            let cap = if rng.random_bool(0.7) { linear(0.95, 0.95, 0.95) } else { linear(0.08, 0.08, 0.08) };
            let cap = finish(cap, 0.2, 20.0);
            let label = finish(linear(0.95, 0.93, 0.85), 0.05, 8.0);
            let paint = if rng.random_bool(0.7) {
                Paint::Band { base: body, band: label, origin: a, axis, from: 0.012, to: 0.038 }
            } else {
                Paint::Plain(body)
            };
            let split = b - axis * 0.014;
            let surface: Vec<Vec3> = (0..5)
                .flat_map(|k| {
                    let c = a + (b - a) * (k as f32 / 4.0);
                    sphere_points(c, BOTTLE_RADIUS, 12)
                })
                .collect();
            Held {
                pieces: vec![
                    piece(Sdf::Cylinder { a, b: split, radius: BOTTLE_RADIUS }, paint),
                    piece(Sdf::Cylinder { a: split, b, radius: BOTTLE_RADIUS * 1.05 }, Paint::Plain(cap)),
                ],
                surface,
            }
        }
        ObjectShape::Cube => {
            // Gift boxes: wrapping of one colour, a ribbon of another tied both ways round.
            let wraps =
                [linear(0.8, 0.1, 0.12), linear(0.1, 0.45, 0.2), linear(0.15, 0.25, 0.7), linear(0.85, 0.7, 0.2)];
            let base = finish(wraps[rng.random_range(0..wraps.len())], rng.random_range(0.1..0.7), 40.0);
            let ribbons = [linear(0.95, 0.85, 0.3), linear(0.95, 0.95, 0.95), linear(0.7, 0.05, 0.1)];
            let ribbon = finish(ribbons[rng.random_range(0..ribbons.len())], 0.8, 80.0);
            let paint = Paint::Ribbon {
                base,
                ribbon,
                centre,
                u: turn * Vec3::X,
                v: turn * Vec3::Y,
                width: rng.random_range(0.003..0.006),
            };
            let surface = (0..27)
                .filter(|&k| k != 13)
                .map(|k| {
                    let l = Vec3::new((k % 3) as f32 - 1.0, ((k / 3) % 3) as f32 - 1.0, (k / 9) as f32 - 1.0);
                    centre + turn * (l * BOX_HALF)
                })
                .collect();
            Held {
                pieces: vec![piece(
                    Sdf::RoundBox { centre, axes: turn, half: Vec3::splat(BOX_HALF - 0.001), round: 0.001 },
                    paint,
                )],
                surface,
            }
        }
    }
}

/// How an object of `shape` is turned: balls any way, bottles lying about
/// level (as a grasp from a bin holds them), boxes any way.
fn turn_of<R: Rng>(shape: ObjectShape, rng: &mut R) -> Mat3 {
    match shape {
        ObjectShape::Cylinder => {
            let yaw = rng.random_range(0.0..2.0 * PI);
            let tilt = rng.random_range(-0.5..0.5) + PI / 2.0;
            Mat3::from_rotation_z(yaw) * Mat3::from_rotation_x(tilt)
        }
        _ => Mat3::from_axis_angle(random_unit(rng), rng.random_range(0.0..PI)),
    }
}

/// The palm and flange: pieces of the hand that do not move.
fn palm(metal: Finish, dark: Finish) -> Vec<Piece> {
    let hand = |sdf, f| Piece { sdf, paint: Paint::Plain(f), object: None };
    vec![
        hand(Sdf::Cylinder { a: Vec3::ZERO, b: Vec3::new(0.0, 0.0, PALM_THICKNESS), radius: PALM_RADIUS }, metal),
        hand(
            Sdf::Cylinder {
                a: Vec3::new(0.0, 0.0, PALM_THICKNESS),
                b: Vec3::new(0.0, 0.0, PALM_THICKNESS + 0.018),
                radius: 0.034,
            },
            dark,
        ),
        hand(
            Sdf::Cylinder {
                a: Vec3::new(0.0, 0.0, PALM_THICKNESS + 0.018),
                b: Vec3::new(0.0, 0.0, 0.30),
                radius: 0.04,
            },
            metal,
        ),
    ]
}

/// Least distance from any of `points` to any piece of `pieces`.
fn clearance(points: &[Vec3], pieces: &[Piece]) -> f32 {
    points.iter().flat_map(|&p| pieces.iter().map(move |q| q.sdf.distance(p))).fold(f32::MAX, f32::min)
}

/// A finger's links for its base angle `phi` and joint angles (radians
/// from straight down; positive leans out, each joint bends inward by its
/// angle): the pieces and points along each link.
fn finger_links(phi: f32, angles: [f32; 3], paint: Paint) -> Vec<Piece> {
    let out = Vec3::new(phi.cos(), phi.sin(), 0.0);
    let mut at = out * FINGER_BASE - Vec3::Z * 0.004;
    let mut lean = 0.0;
    let mut pieces = Vec::with_capacity(3);
    for (k, &len) in LINKS.iter().enumerate() {
        lean = if k == 0 { angles[0] } else { lean - angles[k] };
        let dir = -Vec3::Z * lean.cos() + out * lean.sin();
        let centre = at + dir * (len * 0.5);
        // Local x: across the finger; y: its thickness (the link's own
        // outward normal); z: along it.
        let across = Vec3::new(-phi.sin(), phi.cos(), 0.0);
        let thick = dir.cross(across).normalize();
        let axes = Mat3::from_cols(across, thick, dir);
        let half = Vec3::new(FINGER_HALF_WIDTH, FINGER_HALF_THICKNESS, len * 0.5) - Vec3::splat(FINGER_ROUND);
        pieces.push(Piece { sdf: Sdf::RoundBox { centre, axes, half, round: FINGER_ROUND }, paint, object: None });
        at += dir * len;
    }
    pieces
}

/// Points along the middle of a link piece (for its contact test).
fn link_points(piece: &Piece) -> Vec<Vec3> {
    match piece.sdf {
        Sdf::RoundBox { centre, axes, half, round } => (0..5)
            .map(|k| {
                let s = k as f32 / 4.0 * 2.0 - 1.0;
                centre + axes.z_axis * (half.z + round) * s + axes.y_axis * -(half.y + round)
            })
            .collect(),
        _ => Vec::new(),
    }
}

/// A grasp: the hand's pieces and its `count` objects', in the hand frame.
pub struct Grasp {
    pub pieces: Vec<Piece>,
    /// Lowest point of the held pile (z, negative), or of the fingers when empty.
    pub lowest: f32,
}

/// Make a grasp of `count` objects of `shape`. Objects go in one at a time:
/// dropped from below at a random place under the palm and pushed up until
/// they meet the palm or an object already in; then each finger closes,
/// joint by joint, until it would touch. `None` when the objects would not
/// stay within the fingers' reach (the caller draws again).
pub fn grasp<R: Rng>(shape: ObjectShape, count: usize, rng: &mut R) -> Option<Grasp> {
    let metal_grey = rng.random_range(0.35..0.75);
    let metal = finish(linear(metal_grey, metal_grey, metal_grey * 1.03), 0.7, 60.0);
    let dark = finish(linear(0.12, 0.12, 0.13), 0.3, 20.0);
    let mut pieces = palm(metal, dark);
    let mut lowest = 0.0f32;
    let spread = 0.014 + 0.006 * count as f32;
    for k in 0..count {
        let turn = turn_of(shape, rng);
        let a = rng.random_range(0.0..2.0 * PI);
        let r = spread * rng.random::<f32>().sqrt();
        let start = Vec3::new(r * a.cos(), r * a.sin(), -0.30);
        let mut placed = held(shape, start, turn, k, rng);
        // Push up in 1 mm steps, then 0.1 mm, until the next step would touch.
        let mut z = 0.0f32;
        for step in [0.001f32, 0.0001] {
            loop {
                let moved: Vec<Vec3> = placed.surface.iter().map(|p| *p + Vec3::Z * (z + step)).collect();
                if clearance(&moved, &pieces) <= 0.0005 || z > 0.4 {
                    break;
                }
                z += step;
            }
        }
        if z > 0.4 {
            return None;
        }
        let lift = Vec3::Z * z;
        placed.pieces.iter_mut().for_each(|p| *p = p.moved(lift));
        placed.surface.iter_mut().for_each(|p| *p += lift);
        // Within reach: nothing further out than the fingers can close around.
        let reach = placed.surface.iter().map(|p| p.truncate().length()).fold(0.0f32, f32::max);
        lowest = lowest.min(placed.surface.iter().map(|p| p.z).fold(0.0f32, f32::min));
        if reach > 0.11 || lowest < -0.18 {
            return None;
        }
        pieces.extend(placed.pieces);
    }
    // The fingers: black rubber, grey, or the anodised blue of some grippers.
    let finger_colour = match rng.random_range(0..3) {
        0 => linear(0.08, 0.08, 0.08),
        1 => linear(0.45, 0.45, 0.47),
        _ => linear(0.12, 0.22, 0.5),
    };
    let finger_paint = Paint::Plain(finish(finger_colour, rng.random_range(0.1..0.5), 30.0));
    let objects: Vec<Piece> = pieces.iter().filter(|p| p.object.is_some()).copied().collect();
    let twist = rng.random_range(-0.3..0.3);
    for f in 0..3 {
        let phi = twist + f as f32 * 2.0 * PI / 3.0 + rng.random_range(-0.08..0.08);
        // Open wide, then close each joint in turn until the link would touch.
        let mut angles = [0.7f32, 0.0, 0.0];
        for joint in 0..3 {
            let limit = if joint == 0 { -0.35 } else { 1.3 };
            let step = if joint == 0 { -0.02 } else { 0.02 };
            loop {
                let mut next = angles;
                next[joint] += step;
                let past = if joint == 0 { next[0] < limit } else { next[joint] > limit };
                let links = finger_links(phi, next, finger_paint);
                let touches = links[joint..].iter().any(|l| clearance(&link_points(l), &objects) < 0.0015);
                if past || touches {
                    break;
                }
                angles = next;
            }
        }
        let links = finger_links(phi, angles, finger_paint);
        for l in &links {
            lowest = lowest.min(link_points(l).iter().map(|p| p.z).fold(0.0f32, f32::min));
        }
        pieces.extend(links);
    }
    Some(Grasp { pieces, lowest })
}
