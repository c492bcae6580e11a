//! The grasp scene in the hand's frame: a BarrettHand-like palm with three
//! two-link fingers, the objects it holds, and the settling step that makes the
//! hold plausible.
//!
//! Hand frame: origin at the centre of the palm face, `+z` the palm normal (the
//! side the fingers close over), fingers on a circle around the `z` axis. The
//! hand has just lifted its grasp out of the bin palm-down, so gravity points
//! roughly along `+z` here.
//!
//! # Settling (why not a rigid-body engine)
//! A dynamics engine (rapier3d) would need a few hundred steps per grasp; at
//! the 500 captures/s the simulator must reach on two cores that alone would eat
//! the budget. Instead a position-based settling step, with parry3d (rapier's
//! geometry library) for every query, modelling a power grasp that presses the
//! objects into a heap against the palm:
//! 1. the fingers stand open, splayed past upright; the objects are dropped one
//!    at a time from a half shell outside the pile so far, each swept (a shape
//!    cast) along the squeeze direction, towards the palm centre plus a little
//!    gravity, until it meets the palm, a finger or an object already down;
//! 2. shrinking steps along the same direction, each followed by pushing apart
//!    whatever overlaps along the contact normal, let the heap slide compact;
//! 3. an object whose centre is out of the fingers' reach fell out: the attempt
//!    is rejected and redrawn, so the count is what the hand really holds;
//! 4. every finger closes (proximal joint, then distal, as the BarrettHand's
//!    breakaway clutch does) until it touches an object, another finger or the
//!    palm, found by bisection; a few squeeze rounds close the joints further and
//!    push the objects out of the fingers, packing the heap; the fingers then
//!    open back until they just clear the objects;
//! 5. the attempt is kept only if nothing overlaps and every object rests on the
//!    hand, directly or through other objects.
//!
//! Orientations are sampled, not simulated: a cylinder may rest on its rim.
//! What the step guarantees, and the tests check with parry3d distances, is
//! that nothing interpenetrates (beyond [`PENETRATION_TOLERANCE`]), every object
//! touches the hand or an object that does (within [`CONTACT_TOLERANCE`]), and
//! the number of objects is the count.

use parry3d::math::{Pose, Rot3, Vec3};
use parry3d::query;
use parry3d::shape::{Ball, Capsule, Cuboid, Cylinder, Shape};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

/// Half extents of the palm box; its top face is the `z = 0` plane.
pub const PALM_HALF: Vec3 = Vec3::new(0.062, 0.062, 0.02);
/// Radius of the circle the finger joints sit on.
pub const FINGER_BASE_RADIUS: f32 = 0.05;
/// Height of the proximal joints above the palm face.
pub const JOINT_HEIGHT: f32 = 0.012;
pub const PROXIMAL_LENGTH: f32 = 0.070;
pub const DISTAL_LENGTH: f32 = 0.056;
pub const PROXIMAL_RADIUS: f32 = 0.012;
pub const DISTAL_RADIUS: f32 = 0.0105;
/// Joint limits (radians): proximal and distal flexion.
pub const FLEX_LIMIT: [f32; 2] = [2.2, 1.6];
/// Where the proximal joints start before closing: 25 degrees past upright.
/// The real BarrettHand stops at upright; the simulated one opens further so
/// that a wide pile of cubes can still be closed on from outside.
pub const OPEN_FLEX: f32 = -25.0 * PI / 180.0;

/// How deep two solids may overlap and still count as not interpenetrating (m).
pub const PENETRATION_TOLERANCE: f32 = 1.0e-4;
/// How far apart two solids may be and still count as touching (m).
pub const CONTACT_TOLERANCE: f32 = 1.0e-3;

/// The kind of object in the bin; one kind per dataset, as in the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ObjectShape {
    /// Ball, 40 mm diameter (ping-pong ball).
    Sphere,
    /// Cylinder, 23 mm diameter, 61 mm long (pill bottle).
    Cylinder,
    /// Cube, 2 in (50.8 mm) side (gift box).
    Cube,
}

const SPHERE: Ball = Ball { radius: 0.020 };
const CYLINDER: Cylinder = Cylinder { half_height: 0.0305, radius: 0.0115 };
const CUBE: Cuboid = Cuboid { half_extents: Vec3::splat(0.0254) };

impl ObjectShape {
    /// The blob header's code for the objects a model was trained on (the
    /// core's [`handcount_core::blob::Shape`]).
    pub fn blob_code(shape: Option<ObjectShape>) -> handcount_core::blob::Shape {
        use handcount_core::blob::Shape;
        match shape {
            None => Shape::NotRecorded,
            Some(ObjectShape::Sphere) => Shape::Sphere,
            Some(ObjectShape::Cylinder) => Shape::Cylinder,
            Some(ObjectShape::Cube) => Shape::Cube,
        }
    }

    /// The objects a blob header's code names, if it names any.
    pub fn from_blob_code(code: handcount_core::blob::Shape) -> Option<ObjectShape> {
        use handcount_core::blob::Shape;
        match code {
            Shape::NotRecorded => None,
            Shape::Sphere => Some(ObjectShape::Sphere),
            Shape::Cylinder => Some(ObjectShape::Cylinder),
            Shape::Cube => Some(ObjectShape::Cube),
        }
    }

    pub const ALL: [ObjectShape; 3] = [ObjectShape::Sphere, ObjectShape::Cylinder, ObjectShape::Cube];

    pub fn name(self) -> &'static str {
        match self {
            ObjectShape::Sphere => "sphere",
            ObjectShape::Cylinder => "cylinder",
            ObjectShape::Cube => "cube",
        }
    }

    /// The collision shape, in the object's own frame (parry3d cylinders run
    /// along their local `y`).
    pub fn collider(self) -> &'static dyn Shape {
        match self {
            ObjectShape::Sphere => &SPHERE,
            ObjectShape::Cylinder => &CYLINDER,
            ObjectShape::Cube => &CUBE,
        }
    }

    /// The most objects the simulated hand holds: 15 spheres, 12 cylinders,
    /// 7 cubes. Settling one more fails for some captures (measured over 100
    /// captures at each count; the simulator test settles 20 at each
    /// maximum), so `simulate` and `train --simulate` refuse a larger `--max`
    /// before writing anything.
    pub const fn max_count(self) -> usize {
        match self {
            ObjectShape::Sphere => 15,
            ObjectShape::Cylinder => 12,
            ObjectShape::Cube => 7,
        }
    }

    /// `--max` within 1..=[`ObjectShape::max_count`], or why not.
    pub fn check_max_count(self, max: usize) -> anyhow::Result<()> {
        let most = self.max_count();
        anyhow::ensure!(
            (1..=most).contains(&max),
            "--max {max} is out of range 1..={most}: the simulated hand holds at most {most} {}s",
            self.name()
        );
        Ok(())
    }

    /// Radius of the smallest ball around the object's centre that holds it.
    pub fn bounding_radius(self) -> f32 {
        match self {
            ObjectShape::Sphere => SPHERE.radius,
            ObjectShape::Cylinder => CYLINDER.half_height.hypot(CYLINDER.radius),
            ObjectShape::Cube => CUBE.half_extents.length(),
        }
    }

    /// Half the object's smallest extent.
    pub fn inner_radius(self) -> f32 {
        match self {
            ObjectShape::Sphere => SPHERE.radius,
            ObjectShape::Cylinder => CYLINDER.radius,
            ObjectShape::Cube => CUBE.half_extents.x,
        }
    }
}

/// The hand's joint configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandPose {
    /// Spread of fingers 1 and 2 away from each other around the palm (radians).
    pub spread: f32,
    /// Per finger (thumb, finger 1, finger 2): proximal and distal flexion (radians).
    pub flex: [[f32; 2]; 3],
}

/// One finger link as a capsule in the hand frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Link {
    pub a: Vec3,
    pub b: Vec3,
    pub radius: f32,
    /// Unit vector in the finger's closing plane, perpendicular to the link,
    /// pointing to the side the finger closes towards (where its tactile pad is).
    pub inner: Vec3,
}

impl HandPose {
    /// Angle of finger `f`'s joint around the palm axis.
    pub fn base_angle(&self, f: usize) -> f32 {
        match f {
            0 => -PI / 2.0,
            1 => PI / 2.0 + self.spread,
            _ => PI / 2.0 - self.spread,
        }
    }

    /// The two links (proximal, distal) of finger `f`.
    pub fn finger(&self, f: usize) -> [Link; 2] {
        let phi = self.base_angle(f);
        let outward = Vec3::new(phi.cos(), phi.sin(), 0.0);
        let inward = -outward;
        let joint = outward * FINGER_BASE_RADIUS + Vec3::Z * JOINT_HEIGHT;
        let [t1, t2] = self.flex[f];
        let dir = |t: f32| Vec3::Z * t.cos() + inward * t.sin();
        let inner = |t: f32| inward * t.cos() - Vec3::Z * t.sin();
        let knuckle = joint + dir(t1) * PROXIMAL_LENGTH;
        let tip = knuckle + dir(t1 + t2) * DISTAL_LENGTH;
        [
            Link { a: joint, b: knuckle, radius: PROXIMAL_RADIUS, inner: inner(t1) },
            Link { a: knuckle, b: tip, radius: DISTAL_RADIUS, inner: inner(t1 + t2) },
        ]
    }

    pub fn links(&self) -> [[Link; 2]; 3] {
        [self.finger(0), self.finger(1), self.finger(2)]
    }
}

/// A solid of the grasp, for contact checks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Body {
    Palm,
    Link { finger: usize, link: usize },
    Object(usize),
}

impl Body {
    /// Joined bodies touch by construction and are exempt from the overlap rule.
    fn jointed(a: Body, b: Body) -> bool {
        match (a, b) {
            (Body::Palm, Body::Link { link: 0, .. }) | (Body::Link { link: 0, .. }, Body::Palm) => true,
            (Body::Link { finger: f, .. }, Body::Link { finger: g, .. }) => f == g,
            _ => false,
        }
    }
}

/// A settled grasp in the hand frame.
#[derive(Clone, Debug)]
pub struct Grasp {
    pub shape: ObjectShape,
    pub hand: HandPose,
    /// Pose of each held object in the hand frame.
    pub objects: Vec<Pose>,
}

pub fn palm_pose() -> Pose {
    Pose::translation(0.0, 0.0, -PALM_HALF.z)
}

const PALM: Cuboid = Cuboid { half_extents: PALM_HALF };

fn link_capsule(l: &Link) -> Capsule {
    Capsule::new(l.a, l.b, l.radius)
}

/// Bounding sphere of a body (centre, radius) for cheap rejection.
fn link_sphere(l: &Link) -> (Vec3, f32) {
    ((l.a + l.b) * 0.5, (l.b - l.a).length() * 0.5 + l.radius)
}

impl Grasp {
    /// Every body with its collider and pose in the hand frame.
    pub fn bodies(&self) -> Vec<(Body, Box<dyn Shape>, Pose)> {
        let mut out: Vec<(Body, Box<dyn Shape>, Pose)> = vec![(Body::Palm, Box::new(PALM), palm_pose())];
        for (f, links) in self.hand.links().iter().enumerate() {
            for (k, l) in links.iter().enumerate() {
                out.push((Body::Link { finger: f, link: k }, Box::new(link_capsule(l)), Pose::IDENTITY));
            }
        }
        for (i, p) in self.objects.iter().enumerate() {
            out.push((Body::Object(i), self.shape.collider().clone_dyn(), *p));
        }
        out
    }

    /// Signed distance (negative: penetration depth) of every pair of bodies
    /// that must not overlap.
    pub fn pair_distances(&self) -> Vec<(Body, Body, f32)> {
        self.close_pairs(f32::INFINITY)
    }

    /// Like [`Grasp::pair_distances`], but only the pairs whose bounding boxes
    /// come within `limit` of each other: the pairs that can touch or overlap.
    pub fn close_pairs(&self, limit: f32) -> Vec<(Body, Body, f32)> {
        let bodies = self.bodies();
        let boxes: Vec<_> = bodies.iter().map(|(_, s, p)| s.compute_aabb(p)).collect();
        let mut out = Vec::new();
        for i in 0..bodies.len() {
            for j in i + 1..bodies.len() {
                let (a, sa, pa) = &bodies[i];
                let (b, sb, pb) = &bodies[j];
                let gap = (boxes[i].mins - boxes[j].maxs).max(boxes[j].mins - boxes[i].maxs).max_element();
                if Body::jointed(*a, *b) || gap > limit {
                    continue;
                }
                let d = signed_distance(pa, sa.as_ref(), pb, sb.as_ref());
                out.push((*a, *b, d));
            }
        }
        out
    }
}

/// Signed distance between two shapes: the gap, or minus the penetration depth.
pub fn signed_distance(p1: &Pose, s1: &dyn Shape, p2: &Pose, s2: &dyn Shape) -> f32 {
    match query::contact(p1, s1, p2, s2, 0.0) {
        Ok(Some(c)) => c.dist,
        _ => query::distance(p1, s1, p2, s2).map(|d| d.distance).unwrap_or(f32::INFINITY),
    }
}

/// Penetration of `obj` at `pose` into `other`: the push (direction times depth) that separates it.
fn penetration(other_pose: &Pose, other: &dyn Shape, pose: &Pose, obj: &dyn Shape) -> Option<Vec3> {
    match query::contact(other_pose, other, pose, obj, 0.0) {
        Ok(Some(c)) if c.dist < 0.0 => Some(c.normal1 * (-c.dist)),
        _ => None,
    }
}

/// Extra separation added to each push so that settled solids end just apart.
const SLOP: f32 = 2.0e-5;
pub const MAX_ATTEMPTS: usize = 200;
const SQUEEZE_ROUNDS: usize = 5;
const SQUEEZE_STEP: f32 = 3.0 * PI / 180.0;

/// Settling gave up: no attempt held all the objects.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("settling {count} {shape:?} objects failed {attempts} times (last: {last:?})")]
pub struct SettleError {
    pub shape: ObjectShape,
    pub count: usize,
    pub attempts: usize,
    pub last: Reject,
}

/// Settle `count` objects of `shape` in a freshly drawn hand pose; `gravity` is
/// the unit gravity direction in the hand frame.
///
/// Attempts whose objects fall out of the hand, overlap or float are redrawn,
/// each with a little more gravity in the squeeze; the tests sweep every shape and
/// count and never see all [`MAX_ATTEMPTS`] fail.
pub fn settle<R: Rng>(rng: &mut R, shape: ObjectShape, count: usize, gravity: Vec3) -> Result<Grasp, SettleError> {
    let mut last = Reject::Placement;
    for attempt in 0..MAX_ATTEMPTS {
        let closing = attempt as f32 / MAX_ATTEMPTS as f32;
        match try_settle(rng, shape, count, gravity, closing) {
            Ok(g) => return Ok(g),
            Err(e) => last = e,
        }
    }
    Err(SettleError { shape, count, attempts: MAX_ATTEMPTS, last })
}

/// Why a settling attempt was thrown away.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Reject {
    /// No clear starting point to drop an object from.
    Placement,
    /// An object fell out of the hand.
    Escaped,
    /// Overlap left after settling: the deepest pair and its depth (m).
    Penetrating(Body, Body, f32),
    /// An object rests on nothing.
    Unsupported,
}

/// One settling attempt; `closing` in `[0, 1)` grows with failed attempts.
pub fn try_settle<R: Rng>(
    rng: &mut R,
    shape: ObjectShape,
    count: usize,
    gravity: Vec3,
    closing: f32,
) -> Result<Grasp, Reject> {
    let deg = PI / 180.0;
    // At least 18 degrees, so the proximal links of fingers 1 and 2 clear each other.
    let spread = rng.random_range(18.0 * deg..60.0 * deg);
    // Fingers start open, splayed out past upright; they close onto the objects in step 4.
    let mut flex = [[0.0; 2]; 3];
    for f in &mut flex {
        f[0] = OPEN_FLEX;
        f[1] = rng.random_range(0.0..20.0 * deg);
    }
    let hand = HandPose { spread, flex };
    let mut grasp = Grasp { shape, hand, objects: Vec::with_capacity(count) };
    if count == 0 {
        close_fingers(&mut grasp);
        return Ok(grasp);
    }

    // The fingers stand open, leaning out, while the objects settle on the palm.
    let statics = hand_statics(&hand);
    let collider = shape.collider();
    let radius = shape.bounding_radius();

    // 1. Drop the objects one at a time: each starts clear above the pile,
    //    between the open fingers, and is swept (a parry3d shape cast) along
    //    the squeeze direction, towards the palm centre with a little gravity,
    //    until it meets the palm, a finger or an object already down.
    let squeeze_gravity = 0.15 + 0.1 * closing;
    let squeeze = |t: Vec3| (-t.normalize_or_zero() + gravity * squeeze_gravity).normalize_or_zero();
    //    Starting points lie on a half shell around the palm centre, outside
    //    the pile so far, so that piles grow into heaps rather than towers.
    for _ in 0..count {
        let shell = grasp.objects.iter().map(|o| o.translation.length() + radius).fold(0.0, f32::max) + radius;
        let mut placed = false;
        for _ in 0..100 {
            let polar = rng.random_range(0.0..70.0 * deg);
            let a = rng.random_range(0.0..2.0 * PI);
            let d = shell + rng.random_range(0.0..0.02);
            let start = Vec3::new(polar.sin() * a.cos(), polar.sin() * a.sin(), polar.cos()) * d;
            let pose = Pose::from_parts(start, random_rotation(rng));
            let clear = statics.iter().all(|s| !intersects(&s.pose, s.shape.as_ref(), &pose, collider))
                && grasp.objects.iter().all(|o| !intersects(o, collider, &pose, collider));
            if !clear {
                continue;
            }
            let dir = squeeze(pose.translation);
            let reach = pose.translation.length() + 0.05;
            let opts = query::ShapeCastOptions {
                target_distance: 5e-4,
                ..query::ShapeCastOptions::with_max_time_of_impact(reach)
            };
            let cast = |p2: &Pose, s2: &dyn Shape| {
                query::cast_shapes(&pose, dir, collider, p2, Vec3::ZERO, s2, opts)
                    .ok()
                    .flatten()
                    .map_or(reach, |h| h.time_of_impact)
            };
            let toi = statics
                .iter()
                .map(|s| cast(&s.pose, s.shape.as_ref()))
                .chain(grasp.objects.iter().map(|o| cast(o, collider)))
                .fold(reach, f32::min);
            grasp.objects.push(Pose::from_parts(pose.translation + dir * toi, pose.rotation));
            placed = true;
            break;
        }
        if !placed {
            return Err(Reject::Placement);
        }
    }

    // Orientations stay fixed while settling, so each object's box half extents do too.
    let halves: Vec<Vec3> = grasp
        .objects
        .iter()
        .map(|o| collider.compute_aabb(&Pose::from_parts(Vec3::ZERO, o.rotation)).half_extents())
        .collect();

    // 2. Small, shrinking steps along the squeeze direction, each followed by
    //    pushing apart whatever overlaps along the contact normal, let the pile
    //    slide into a compact heap, as in a power grasp.
    const FINE_STEPS: usize = 30;
    for step in 0..FINE_STEPS {
        let frac = step as f32 / (FINE_STEPS - 1) as f32;
        let size = 0.003 * (0.04f32).powf(frac); // 3 mm down to 0.12 mm
        for o in &mut grasp.objects {
            o.translation += squeeze(o.translation) * size;
        }
        project(&mut grasp.objects, collider, &halves, &statics, 4);
    }
    project(&mut grasp.objects, collider, &halves, &statics, 16);

    // 3. An object whose centre is out of the fingers' reach would fall out
    //    of the hand: throw the attempt away.
    let reach = JOINT_HEIGHT + PROXIMAL_LENGTH + DISTAL_LENGTH + shape.inner_radius();
    for o in &grasp.objects {
        let t = o.translation;
        if t.z > reach || t.truncate().length() > FINGER_BASE_RADIUS + DISTAL_LENGTH + shape.inner_radius() {
            return Err(Reject::Escaped);
        }
    }

    // 4. Close the fingers onto what they hold, then squeeze: a few rounds of
    //    closing every joint a little further and pushing the objects out of
    //    the fingers, which packs the heap the way a power grasp does. Last,
    //    open each finger back to where it just touches.
    close_fingers(&mut grasp);
    for _ in 0..SQUEEZE_ROUNDS {
        for f in 0..3 {
            for (joint, limit) in FLEX_LIMIT.iter().enumerate() {
                let before = grasp.hand.flex[f][joint];
                grasp.hand.flex[f][joint] = (before + SQUEEZE_STEP).min(*limit);
                if finger_blocked_by(&grasp, f, false) {
                    grasp.hand.flex[f][joint] = before;
                }
            }
        }
        project(&mut grasp.objects, collider, &halves, &hand_statics(&grasp.hand), 8);
    }
    release_fingers(&mut grasp);
    project(&mut grasp.objects, collider, &halves, &hand_statics(&grasp.hand), 16);
    release_fingers(&mut grasp);
    let pairs = grasp.close_pairs(CONTACT_TOLERANCE);
    if let Some(&(a, b, d)) = pairs.iter().min_by(|x, y| x.2.total_cmp(&y.2))
        && -d > PENETRATION_TOLERANCE
    {
        return Err(Reject::Penetrating(a, b, -d));
    }
    if !supported(&pairs, grasp.objects.len()) {
        return Err(Reject::Unsupported);
    }
    Ok(grasp)
}

fn intersects(p1: &Pose, s1: &dyn Shape, p2: &Pose, s2: &dyn Shape) -> bool {
    query::intersection_test(p1, s1, p2, s2).map(|i| i.intersecting).unwrap_or(true)
}

/// A solid that does not move while objects settle, with its bounding box.
struct Static {
    shape: Box<dyn Shape>,
    pose: Pose,
    lo: Vec3,
    hi: Vec3,
}

impl Static {
    fn new(shape: Box<dyn Shape>, pose: Pose) -> Static {
        let aabb = shape.compute_aabb(&pose);
        Static { shape, pose, lo: aabb.mins, hi: aabb.maxs }
    }
}

/// The palm and the finger links of `hand`, as statics.
fn hand_statics(hand: &HandPose) -> Vec<Static> {
    std::iter::once(Static::new(Box::new(PALM), palm_pose()))
        .chain(hand.links().iter().flatten().map(|l| Static::new(Box::new(link_capsule(l)), Pose::IDENTITY)))
        .collect()
}

/// Whether boxes centred at `c` with half extents `h` and `[lo, hi]` overlap.
fn boxes_overlap(c: Vec3, h: Vec3, lo: Vec3, hi: Vec3) -> bool {
    (c + h).cmpge(lo).all() && (c - h).cmple(hi).all()
}

/// Push objects out of the statics and out of each other, `passes` times;
/// `halves` are the objects' bounding-box half extents, for cheap rejection.
fn project(objects: &mut [Pose], collider: &dyn Shape, halves: &[Vec3], statics: &[Static], passes: usize) {
    for _ in 0..passes {
        let mut moved = false;
        for i in 0..objects.len() {
            for s in statics {
                if !boxes_overlap(objects[i].translation, halves[i], s.lo, s.hi) {
                    continue;
                }
                if let Some(push) = penetration(&s.pose, s.shape.as_ref(), &objects[i], collider) {
                    objects[i].translation += push + push.normalize_or_zero() * SLOP;
                    moved = true;
                }
            }
            for j in i + 1..objects.len() {
                let (cj, hj) = (objects[j].translation, halves[j]);
                if !boxes_overlap(objects[i].translation, halves[i], cj - hj, cj + hj) {
                    continue;
                }
                if let Some(push) = penetration(&objects[i], collider, &objects[j], collider) {
                    let half = push * 0.5 + push.normalize_or_zero() * SLOP;
                    objects[j].translation += half;
                    objects[i].translation -= half;
                    moved = true;
                }
            }
        }
        if !moved {
            break;
        }
    }
}

/// Would finger `f` of `grasp` touch anything it may not overlap?
fn finger_blocked(grasp: &Grasp, f: usize) -> bool {
    finger_blocked_by(grasp, f, true)
}

/// Would finger `f` touch the palm, another finger, or (with `objects`) an object?
fn finger_blocked_by(grasp: &Grasp, f: usize, objects: bool) -> bool {
    let links = grasp.hand.links();
    let collider = grasp.shape.collider();
    let radius = grasp.shape.bounding_radius();
    for (k, l) in links[f].iter().enumerate() {
        let cap = link_capsule(l);
        let (c, r) = link_sphere(l);
        if k == 1 && l.a.z.min(l.b.z) < l.radius && intersects(&palm_pose(), &PALM, &Pose::IDENTITY, &cap) {
            return true;
        }
        for o in grasp.objects.iter().filter(|_| objects) {
            if (o.translation - c).length() <= r + radius && intersects(o, collider, &Pose::IDENTITY, &cap) {
                return true;
            }
        }
        for (g, other) in links.iter().enumerate() {
            if g == f {
                continue;
            }
            for m in other {
                let (mc, mr) = link_sphere(m);
                if (mc - c).length() <= mr + r && segment_distance(l.a, l.b, m.a, m.b) < l.radius + m.radius {
                    return true;
                }
            }
        }
    }
    false
}

/// Distance between segments `p1-q1` and `p2-q2` (Ericson, Real-Time
/// Collision Detection, 5.1.9): two capsules overlap when it is below the sum
/// of their radii.
fn segment_distance(p1: Vec3, q1: Vec3, p2: Vec3, q2: Vec3) -> f32 {
    let (d1, d2, r) = (q1 - p1, q2 - p2, p1 - p2);
    let (a, e, f) = (d1.dot(d1), d2.dot(d2), d2.dot(r));
    let c = d1.dot(r);
    let b = d1.dot(d2);
    let denom = a * e - b * b;
    let mut s = if denom > 1e-12 { ((b * f - c * e) / denom).clamp(0.0, 1.0) } else { 0.0 };
    let mut t = (b * s + f) / e;
    if t < 0.0 {
        t = 0.0;
        s = (-c / a).clamp(0.0, 1.0);
    } else if t > 1.0 {
        t = 1.0;
        s = ((b - c) / a).clamp(0.0, 1.0);
    }
    ((p1 + d1 * s) - (p2 + d2 * t)).length()
}

/// Open each finger that overlaps an object, distal joint first, in small
/// steps until it is clear.
fn release_fingers(grasp: &mut Grasp) {
    const STEP: f32 = 0.25 * PI / 180.0;
    for f in 0..3 {
        for joint in [1, 0] {
            let mut n = 0;
            while finger_blocked(grasp, f) && n < 200 && grasp.hand.flex[f][joint] > OPEN_FLEX {
                grasp.hand.flex[f][joint] -= STEP;
                n += 1;
            }
        }
    }
}

/// Close each finger, proximal joint first, until it is blocked or at its limit.
fn close_fingers(grasp: &mut Grasp) {
    const STEP: f32 = 5.0 * PI / 180.0;
    for f in 0..3 {
        for (joint, &limit) in FLEX_LIMIT.iter().enumerate() {
            if finger_blocked(grasp, f) {
                // Already touching (e.g. an object rests on it): leave it be.
                break;
            }
            let mut good = grasp.hand.flex[f][joint];
            let mut bad = None;
            while good < limit {
                let next = (good + STEP).min(limit);
                grasp.hand.flex[f][joint] = next;
                if finger_blocked(grasp, f) {
                    bad = Some(next);
                    break;
                }
                good = next;
            }
            if let Some(mut bad) = bad {
                for _ in 0..7 {
                    let mid = 0.5 * (good + bad);
                    grasp.hand.flex[f][joint] = mid;
                    if finger_blocked(grasp, f) {
                        bad = mid;
                    } else {
                        good = mid;
                    }
                }
            }
            grasp.hand.flex[f][joint] = good;
        }
    }
}

/// A rotation drawn uniformly (Shoemake's method).
pub fn random_rotation<R: Rng>(rng: &mut R) -> Rot3 {
    let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (t2, t3) = (2.0 * PI * u2, 2.0 * PI * u3);
    Rot3::from_xyzw(a * t2.sin(), a * t2.cos(), b * t3.sin(), b * t3.cos()).normalize()
}

impl Grasp {
    /// The deepest overlap between any two bodies that must not overlap (m, >= 0).
    pub fn max_penetration(&self) -> f32 {
        self.close_pairs(0.0).iter().map(|&(_, _, d)| (-d).max(0.0)).fold(0.0, f32::max)
    }

    /// Whether every object touches the hand, directly or through other objects.
    pub fn all_objects_supported(&self) -> bool {
        supported(&self.close_pairs(CONTACT_TOLERANCE), self.objects.len())
    }
}

/// Whether each of `n` objects is linked to the hand by a chain of contacts
/// among `pairs` (within [`CONTACT_TOLERANCE`]).
fn supported(pairs: &[(Body, Body, f32)], n: usize) -> bool {
    {
        let mut held = vec![false; n];
        let mut changed = true;
        while changed {
            changed = false;
            for &(a, b, d) in pairs {
                if d > CONTACT_TOLERANCE {
                    continue;
                }
                let mark = |x: Body, y: Body, held: &mut Vec<bool>| match (x, y) {
                    (Body::Object(i), Body::Object(j)) if held[j] && !held[i] => {
                        held[i] = true;
                        true
                    }
                    (Body::Object(i), Body::Palm | Body::Link { .. }) if !held[i] => {
                        held[i] = true;
                        true
                    }
                    _ => false,
                };
                changed |= mark(a, b, &mut held);
                changed |= mark(b, a, &mut held);
            }
        }
        held.iter().all(|&h| h)
    }
}
