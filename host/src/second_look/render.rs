//! The second look's renderer: sphere tracing of signed distance fields, a
//! way of drawing that shares nothing with the simulator's ray casts
//! (`sim::geom`, `sim::render`), so that its edges, shading and noise are
//! another renderer's, as a recorded cell's are.

use parry3d::math::{Mat3, Vec3};

/// A solid as a signed distance field.
#[derive(Clone, Copy, Debug)]
pub enum Sdf {
    Sphere {
        centre: Vec3,
        radius: f32,
    },
    /// The segment `a`-`b` swept by a ball of `radius`.
    Capsule {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    /// A flat-ended cylinder from `a` to `b`.
    Cylinder {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    /// A box with rounded edges: `axes` maps local to world, `half` the
    /// half-extents before the rounding `round` is added.
    RoundBox {
        centre: Vec3,
        axes: Mat3,
        half: Vec3,
        round: f32,
    },
}

impl Sdf {
    pub fn distance(&self, p: Vec3) -> f32 {
        match *self {
            Sdf::Sphere { centre, radius } => (p - centre).length() - radius,
            Sdf::Capsule { a, b, radius } => {
                let (pa, ba) = (p - a, b - a);
                let h = (pa.dot(ba) / ba.dot(ba).max(1e-12)).clamp(0.0, 1.0);
                (pa - ba * h).length() - radius
            }
            Sdf::Cylinder { a, b, radius } => {
                // Exact distance to a capped cylinder (Quilez).
                let (ba, pa) = (b - a, p - a);
                let baba = ba.dot(ba);
                let paba = pa.dot(ba);
                let x = (pa * baba - ba * paba).length() - radius * baba;
                let y = (paba - baba * 0.5).abs() - baba * 0.5;
                let (x2, y2) = (x * x, y * y * baba);
                let d = if x.max(y) < 0.0 {
                    -x2.min(y2)
                } else {
                    (if x > 0.0 { x2 } else { 0.0 }) + (if y > 0.0 { y2 } else { 0.0 })
                };
                d.signum() * d.abs().sqrt() / baba
            }
            Sdf::RoundBox { centre, axes, half, round } => {
                let q = (axes.transpose() * (p - centre)).abs() - half;
                q.max(Vec3::ZERO).length() + q.x.max(q.y.max(q.z)).min(0.0) - round
            }
        }
    }

    /// A sphere that holds the solid (for culling).
    pub fn bound(&self) -> (Vec3, f32) {
        match *self {
            Sdf::Sphere { centre, radius } => (centre, radius),
            Sdf::Capsule { a, b, radius } | Sdf::Cylinder { a, b, radius } => {
                ((a + b) * 0.5, (b - a).length() * 0.5 + radius * 1.5)
            }
            Sdf::RoundBox { centre, half, round, .. } => (centre, half.length() + round),
        }
    }
}

/// How a surface reflects: diffuse colour (linear RGB) and a Blinn-Phong lobe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Finish {
    pub albedo: Vec3,
    pub specular: f32,
    pub shininess: f32,
}

/// What colours a solid: one finish, or a pattern in the solid's own frame
/// (a bottle's cap and label, a box's ribbon).
#[derive(Clone, Copy, Debug)]
pub enum Paint {
    Plain(Finish),
    /// `base`, with `band` where the point's coordinate along `axis` from
    /// `origin` lies in `from..to` (metres).
    Band {
        base: Finish,
        band: Finish,
        origin: Vec3,
        axis: Vec3,
        from: f32,
        to: f32,
    },
    /// `base`, with `ribbon` where the point lies within `width` of either
    /// plane through `centre` normal to `u` or to `v` (a ribbon tied round a box).
    Ribbon {
        base: Finish,
        ribbon: Finish,
        centre: Vec3,
        u: Vec3,
        v: Vec3,
        width: f32,
    },
}

impl Paint {
    fn at(&self, p: Vec3) -> Finish {
        match *self {
            Paint::Plain(f) => f,
            Paint::Band { base, band, origin, axis, from, to } => {
                let s = (p - origin).dot(axis);
                if (from..to).contains(&s) { band } else { base }
            }
            Paint::Ribbon { base, ribbon, centre, u, v, width } => {
                let d = p - centre;
                if d.dot(u).abs() < width || d.dot(v).abs() < width { ribbon } else { base }
            }
        }
    }
}

/// One solid of the scene, painted. `object` names the held object it
/// belongs to (the hand's parts have none).
#[derive(Clone, Copy, Debug)]
pub struct Piece {
    pub sdf: Sdf,
    pub paint: Paint,
    pub object: Option<usize>,
}

impl Piece {
    /// The piece moved by `by`.
    pub fn moved(self, by: Vec3) -> Piece {
        self.placed(Mat3::IDENTITY, by)
    }

    /// The piece carried by the rigid motion `rot` then `by` (hand frame to world).
    pub fn placed(self, rot: Mat3, by: Vec3) -> Piece {
        let p = |v: Vec3| rot * v + by;
        let sdf = match self.sdf {
            Sdf::Sphere { centre, radius } => Sdf::Sphere { centre: p(centre), radius },
            Sdf::Capsule { a, b, radius } => Sdf::Capsule { a: p(a), b: p(b), radius },
            Sdf::Cylinder { a, b, radius } => Sdf::Cylinder { a: p(a), b: p(b), radius },
            Sdf::RoundBox { centre, axes, half, round } => {
                Sdf::RoundBox { centre: p(centre), axes: rot * axes, half, round }
            }
        };
        let paint = match self.paint {
            Paint::Plain(f) => Paint::Plain(f),
            Paint::Band { base, band, origin, axis, from, to } => {
                Paint::Band { base, band, origin: p(origin), axis: rot * axis, from, to }
            }
            Paint::Ribbon { base, ribbon, centre, u, v, width } => {
                Paint::Ribbon { base, ribbon, centre: p(centre), u: rot * u, v: rot * v, width }
            }
        };
        Piece { sdf, paint, object: self.object }
    }
}

/// Light and surroundings: a plain studio floor and backdrop, one
/// directional light with soft shadows, an ambient term.
#[derive(Clone, Copy, Debug)]
pub struct Stage {
    /// Height of the floor plane (world z).
    pub floor_z: f32,
    pub floor: Vec3,
    /// Backdrop colour at the horizon and overhead (rays that meet nothing).
    pub horizon: Vec3,
    pub zenith: Vec3,
    /// Unit vector towards the light.
    pub light_dir: Vec3,
    pub light: Vec3,
    pub ambient: Vec3,
    /// Softness of shadow edges (larger: harder).
    pub shadow_hardness: f32,
}

/// A pinhole camera with a `width` x `height` image.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub position: Vec3,
    /// Columns: right, up, forward (unit vectors).
    pub basis: Mat3,
    /// `tan` of half the vertical field of view.
    pub tan_half_v: f32,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    /// Looking from `position` at `target`, turned by `roll` (radians) about
    /// its axis, with a vertical field of view of `fov_v` (radians).
    pub fn look_at(position: Vec3, target: Vec3, roll: f32, fov_v: f32, width: u32, height: u32) -> Camera {
        let forward = (target - position).normalize();
        let right0 = forward.cross(Vec3::Z).normalize();
        let up0 = right0.cross(forward);
        let (s, c) = roll.sin_cos();
        let right = right0 * c + up0 * s;
        let up = up0 * c - right0 * s;
        Camera { position, basis: Mat3::from_cols(right, up, forward), tan_half_v: (fov_v * 0.5).tan(), width, height }
    }

    fn ray(&self, px: f32, py: f32) -> Vec3 {
        let aspect = self.width as f32 / self.height as f32;
        let x = (px / self.width as f32 * 2.0 - 1.0) * self.tan_half_v * aspect;
        let y = (1.0 - py / self.height as f32 * 2.0) * self.tan_half_v;
        (self.basis.x_axis * x + self.basis.y_axis * y + self.basis.z_axis).normalize()
    }
}

/// The scene to draw: its pieces and a sphere that holds them all.
pub struct Scene {
    pub pieces: Vec<Piece>,
    bound: (Vec3, f32),
}

const HIT: f32 = 2e-4;
const MAX_STEPS: usize = 128;

impl Scene {
    pub fn new(pieces: Vec<Piece>) -> Scene {
        let (mut lo, mut hi) = (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN));
        for p in &pieces {
            let (c, r) = p.sdf.bound();
            lo = lo.min(c - Vec3::splat(r));
            hi = hi.max(c + Vec3::splat(r));
        }
        let centre = (lo + hi) * 0.5;
        let radius = pieces
            .iter()
            .map(|p| {
                let (c, r) = p.sdf.bound();
                (c - centre).length() + r
            })
            .fold(0.0f32, f32::max);
        Scene { pieces, bound: (centre, radius + 0.002) }
    }

    /// Distance to the nearest piece and its index.
    pub fn nearest(&self, p: Vec3) -> (f32, usize) {
        let mut best = (f32::MAX, 0);
        for (i, piece) in self.pieces.iter().enumerate() {
            let d = piece.sdf.distance(p);
            if d < best.0 {
                best = (d, i);
            }
        }
        best
    }

    /// Where a ray from `o` along `d` enters and leaves the bounding sphere.
    fn bounds_along(&self, o: Vec3, d: Vec3) -> Option<(f32, f32)> {
        let (c, r) = self.bound;
        let oc = o - c;
        let b = oc.dot(d);
        let disc = b * b - (oc.dot(oc) - r * r);
        if disc <= 0.0 {
            return None;
        }
        let s = disc.sqrt();
        let (t0, t1) = (-b - s, -b + s);
        (t1 > 0.0).then_some((t0.max(0.0), t1))
    }

    /// The first piece a ray meets: distance along it and the piece.
    fn trace(&self, o: Vec3, d: Vec3) -> Option<(f32, usize)> {
        let (mut t, end) = self.bounds_along(o, d)?;
        for _ in 0..MAX_STEPS {
            let (dist, i) = self.nearest(o + d * t);
            if dist < HIT * (1.0 + t) {
                return Some((t, i));
            }
            t += dist;
            if t > end {
                return None;
            }
        }
        None
    }

    /// Light reaching `p` from the light (0 in full shadow), soft at edges.
    fn shadow(&self, p: Vec3, to_light: Vec3, hardness: f32) -> f32 {
        let Some((mut t, end)) = self.bounds_along(p, to_light) else { return 1.0 };
        t = t.max(0.002);
        let mut lit = 1.0f32;
        for _ in 0..64 {
            let (dist, _) = self.nearest(p + to_light * t);
            if dist < HIT {
                return 0.0;
            }
            lit = lit.min(hardness * dist / t);
            t += dist.clamp(0.001, 0.03);
            if t > end {
                break;
            }
        }
        lit.clamp(0.0, 1.0)
    }

    fn normal(&self, piece: usize, p: Vec3) -> Vec3 {
        // Tetrahedral central differences on the piece hit.
        let sdf = &self.pieces[piece].sdf;
        let e = 1e-4;
        let k = [Vec3::new(1.0, -1.0, -1.0), Vec3::new(-1.0, -1.0, 1.0), Vec3::new(-1.0, 1.0, -1.0), Vec3::ONE];
        k.iter().fold(Vec3::ZERO, |n, &k| n + k * sdf.distance(p + k * e)).normalize_or(Vec3::Z)
    }

    /// Linear RGB seen along one ray, and the held object it shows (if any).
    fn shade(&self, stage: &Stage, o: Vec3, d: Vec3) -> (Vec3, Option<usize>) {
        let hit = self.trace(o, d);
        let floor_t = if d.z < -1e-6 { (stage.floor_z - o.z) / d.z } else { f32::MAX };
        match hit {
            Some((t, i)) if t < floor_t => {
                let p = o + d * t;
                let n = self.normal(i, p);
                let f = self.pieces[i].paint.at(p);
                (self.lit(stage, p, n, -d, f), self.pieces[i].object)
            }
            _ if floor_t < f32::MAX => {
                let p = o + d * floor_t;
                let f = Finish { albedo: stage.floor, specular: 0.05, shininess: 8.0 };
                // The floor fades into the backdrop far away (a studio sweep).
                let fade = ((p.truncate().length() - 1.2) / 1.5).clamp(0.0, 1.0);
                let c = self.lit(stage, p, Vec3::Z, -d, f);
                (c * (1.0 - fade) + stage.horizon * fade, None)
            }
            _ => {
                let up = d.z.clamp(0.0, 1.0);
                (stage.horizon * (1.0 - up) + stage.zenith * up, None)
            }
        }
    }

    fn lit(&self, stage: &Stage, p: Vec3, n: Vec3, to_eye: Vec3, f: Finish) -> Vec3 {
        let l = stage.light_dir;
        let diffuse = n.dot(l).max(0.0);
        let shadow = if diffuse > 0.0 { self.shadow(p + n * 1e-3, l, stage.shadow_hardness) } else { 0.0 };
        let h = (l + to_eye).normalize_or(n);
        let spec = if diffuse > 0.0 { f.specular * n.dot(h).max(0.0).powf(f.shininess) } else { 0.0 };
        f.albedo * stage.ambient + (f.albedo * diffuse + Vec3::splat(spec)) * stage.light * shadow
    }

    /// Draw the scene through `cam`: linear RGB per pixel, row-major, and
    /// per held object the pixels it covers visibly.
    pub fn render(&self, stage: &Stage, cam: &Camera, objects: usize) -> (Vec<Vec3>, Vec<u32>) {
        let mut out = Vec::with_capacity((cam.width * cam.height) as usize);
        let mut visible = vec![0u32; objects];
        for y in 0..cam.height {
            for x in 0..cam.width {
                let (c, obj) = self.shade(stage, cam.position, cam.ray(x as f32 + 0.5, y as f32 + 0.5));
                if let Some(k) = obj.filter(|&k| k < objects) {
                    visible[k] += 1;
                }
                out.push(c);
            }
        }
        (out, visible)
    }
}
