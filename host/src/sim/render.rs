//! Ray-cast renderer for the four cameras: Lambert plus Blinn-Phong shading,
//! cast shadows from one directional light, a hemispheric ambient term, a
//! randomised room (table, bin, walls), exposure, and sensor noise.
//!
//! Antialiasing is adaptive: one ray per pixel centre, then two more on either
//! side of it for every pixel whose nearest surface differs from a neighbour's,
//! which is where aliasing shows. The centre rays also give the
//! per-object ground truth: the pixels where an object is the nearest surface
//! (visible) and the pixels whose ray passes through it at all (the pixels it
//! would cover if nothing occluded it).

use super::geom::{Ray, Solid};
use parry3d::math::Vec3;
use rand::Rng;

/// A pinhole camera: `right`, `down`, `forward` form its frame.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub position: Vec3,
    pub right: Vec3,
    pub down: Vec3,
    pub forward: Vec3,
    /// Focal length in pixels.
    pub focal: f32,
    /// Where the optical axis meets the image (pixels from the top-left
    /// corner): the image's centre unless the framing is randomised.
    pub centre: [f32; 2],
    pub size: u32,
}

impl Camera {
    /// A camera at `position` looking at `target`, with `roll` about its axis
    /// and a vertical field of view `fov` (radians), rendering `size` x `size`.
    pub fn look_at(position: Vec3, target: Vec3, roll: f32, fov: f32, size: u32) -> Camera {
        let forward = (target - position).normalize();
        let right0 = forward.cross(Vec3::Z).normalize();
        let down0 = forward.cross(right0);
        let (s, c) = roll.sin_cos();
        let right = right0 * c + down0 * s;
        let down = down0 * c - right0 * s;
        let focal = size as f32 * 0.5 / (fov * 0.5).tan();
        let h = size as f32 * 0.5;
        Camera { position, right, down, forward, focal, centre: [h, h], size }
    }

    /// The ray through image point (x, y), in pixels from the top-left corner.
    pub fn ray(&self, x: f32, y: f32) -> Ray {
        let [cx, cy] = self.centre;
        let d = self.forward * self.focal + self.right * (x - cx) + self.down * (y - cy);
        Ray { origin: self.position, dir: d.normalize() }
    }

    /// Image point of a world point, or `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<[f32; 2]> {
        let v = p - self.position;
        let z = v.dot(self.forward);
        if z <= 1e-4 {
            return None;
        }
        let [cx, cy] = self.centre;
        Some([cx + self.focal * v.dot(self.right) / z, cy + self.focal * v.dot(self.down) / z])
    }

    /// Conservative pixel rectangle `[x0, y0, x1, y1)` covered by an
    /// axis-aligned box: the bounds of its projected corners, a pixel wider.
    fn box_rect(&self, (lo, hi): (Vec3, Vec3)) -> Option<[i32; 4]> {
        let s = self.size as i32;
        let (mut x0, mut y0, mut x1, mut y1) = (f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY);
        for k in 0..8 {
            let p = Vec3::new(
                if k & 1 == 0 { lo.x } else { hi.x },
                if k & 2 == 0 { lo.y } else { hi.y },
                if k & 4 == 0 { lo.z } else { hi.z },
            );
            // A corner at or behind the camera plane: give up and cover the frame.
            let Some([x, y]) = self.project(p) else { return Some([0, 0, s, s]) };
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
        let rect = [
            ((x0 - 1.0).floor() as i32).max(0),
            ((y0 - 1.0).floor() as i32).max(0),
            ((x1 + 1.0).ceil() as i32 + 1).min(s),
            ((y1 + 1.0).ceil() as i32 + 1).min(s),
        ];
        (rect[0] < rect[2] && rect[1] < rect[3]).then_some(rect)
    }
}

/// Surface appearance, linear RGB.
#[derive(Clone, Copy, Debug)]
pub struct Material {
    pub albedo: Vec3,
    pub specular: f32,
    pub shininess: f32,
}

/// A solid the renderer draws and that casts shadows.
#[derive(Clone, Copy, Debug)]
pub struct Part {
    pub solid: Solid,
    pub material: Material,
    /// Index of the held object this part is, `None` for the hand.
    pub object: Option<usize>,
}

/// A patterned flat surface: two colours in stripes or checks.
#[derive(Clone, Copy, Debug)]
pub struct Pattern {
    pub a: Vec3,
    pub b: Vec3,
    /// Cells per metre; 0 for a plain surface.
    pub frequency: f32,
    pub checker: bool,
    /// Concentric rings around the surface's origin instead of stripes or
    /// checks (the shifted style's surfaces only).
    pub rings: bool,
    /// Smooth value noise between the two colours instead (`--randomize texture`).
    pub noise: bool,
    /// Sine and cosine of the pattern's angle on the surface.
    pub sin: f32,
    pub cos: f32,
}

impl Pattern {
    fn colour(&self, u: f32, v: f32) -> Vec3 {
        if self.frequency == 0.0 {
            return self.a;
        }
        if self.noise {
            let t = value_noise(u * self.frequency, v * self.frequency);
            return self.a * (1.0 - t) + self.b * t;
        }
        if self.rings {
            let odd = floor((u * u + v * v).sqrt() * self.frequency) & 1 == 1;
            return if odd { self.b } else { self.a };
        }
        let (s, c) = (self.sin, self.cos);
        let (x, y) = ((u * c - v * s) * self.frequency, (u * s + v * c) * self.frequency);
        let odd = if self.checker { (floor(x) + floor(y)) & 1 == 1 } else { floor(x) & 1 == 1 };
        if odd { self.b } else { self.a }
    }
}

/// The room around the hand: a table at `z = 0`, an open bin on it, four walls.
#[derive(Clone, Copy, Debug)]
pub struct Room {
    pub table: Pattern,
    pub bin_half: [f32; 2],
    pub bin_height: f32,
    pub bin_centre: [f32; 2],
    pub bin: Material,
    /// Walls at x = -walls[0], x = walls[1], y = -walls[2], y = walls[3].
    pub walls: [f32; 4],
    pub wall: [Pattern; 4],
}

/// One directional light plus ambient sky.
#[derive(Clone, Copy, Debug)]
pub struct Lighting {
    /// Unit vector towards the light.
    pub direction: Vec3,
    pub colour: Vec3,
    pub ambient: Vec3,
    /// Multiplier before the sRGB curve.
    pub exposure: f32,
    /// Standard deviation of additive sensor noise, in 8-bit levels.
    pub noise: f32,
}

/// Everything a camera sees.
#[derive(Clone, Debug)]
pub struct World {
    pub parts: Vec<Part>,
    pub room: Room,
    pub light: Lighting,
    pub object_count: usize,
}

/// Ground truth for one object in one view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectInView {
    /// Pixels where the object is the nearest surface.
    pub visible_pixels: u32,
    /// Pixels whose ray passes through the object (its unoccluded footprint in the frame).
    pub footprint_pixels: u32,
    /// Bounding box of the visible pixels, `[x0, y0, x1, y1]` inclusive.
    pub bbox: Option<[u32; 4]>,
    /// Projected centre of the object, in pixels (may lie outside the image).
    pub centre: [f32; 2],
}

impl ObjectInView {
    /// Share of the object's footprint that is visible (0 when outside the frame).
    pub fn visible_fraction(&self) -> f32 {
        if self.footprint_pixels == 0 { 0.0 } else { self.visible_pixels as f32 / self.footprint_pixels as f32 }
    }
}

const BACKGROUND: u8 = 250; // surface ids >= this are the room
const T_MIN: f32 = 1e-4;

struct Hit {
    t: f32,
    normal: Vec3,
    id: u8,
    albedo: Vec3,
    specular: f32,
    shininess: f32,
}

impl World {
    fn room_hit(&self, ray: &Ray) -> Hit {
        #[derive(Clone, Copy)]
        enum Surface {
            Wall(usize),
            Table,
            BinFloor,
            BinWall { axis: usize, inner: bool },
        }
        let room = &self.room;
        let o = ray.origin;
        let d = ray.dir;
        let inv = d.recip();
        let mut best_t = f32::INFINITY;
        let mut best = Surface::Table;
        // Walls: the ray leaves the room through the wall it moves towards.
        for axis in 0..2 {
            let k = if d[axis] < 0.0 { 2 * axis } else { 2 * axis + 1 };
            let plane = if d[axis] < 0.0 { -room.walls[k] } else { room.walls[k] };
            let t = (plane - o[axis]) * inv[axis];
            if t > T_MIN && t < best_t {
                (best_t, best) = (t, Surface::Wall(k));
            }
        }
        if d.z < 0.0 {
            // Table (z = 0), and the bin's floor a little above it.
            let t = -o.z * inv.z;
            if t > T_MIN && t < best_t {
                (best_t, best) = (t, Surface::Table);
            }
            let t = (0.005 - o.z) * inv.z;
            let p = o + d * t;
            if t > T_MIN && t < best_t && self.inside_bin(p) {
                (best_t, best) = (t, Surface::BinFloor);
            }
        }
        // The bin's four thin walls, open on top.
        let [bx, by] = room.bin_centre;
        let [hx, hy] = room.bin_half;
        for axis in 0..2 {
            let (c, half, other_c, other_half) = if axis == 0 { (bx, hx, by, hy) } else { (by, hy, bx, hx) };
            for side in [-1.0f32, 1.0] {
                let t = (c + side * half - o[axis]) * inv[axis];
                if t <= T_MIN || t >= best_t {
                    continue;
                }
                let p = o + d * t;
                if p.z < 0.0 || p.z > room.bin_height || (p[1 - axis] - other_c).abs() > other_half {
                    continue;
                }
                // Seen from inside the bin when the ray moves towards this wall's side.
                let inner = d[axis] * side > 0.0;
                (best_t, best) = (t, Surface::BinWall { axis, inner });
            }
        }
        let p = o + d * best_t;
        let bin = &room.bin;
        let axis_normal = |axis: usize| {
            let mut n = Vec3::ZERO;
            n[axis] = -d[axis].signum();
            n
        };
        let (normal, id, albedo, specular, shininess) = match best {
            Surface::Wall(k) => {
                let axis = k / 2;
                let shade = 0.85 + 0.15 * (p.z * 2.0).clamp(0.0, 1.0);
                (axis_normal(axis), BACKGROUND + 1 + k as u8, room.wall[k].colour(p[1 - axis], p.z) * shade, 0.02, 8.0)
            }
            Surface::Table => (Vec3::Z, BACKGROUND, room.table.colour(p.x, p.y), 0.1, 20.0),
            Surface::BinFloor => (Vec3::Z, BACKGROUND + 5, bin.albedo * 0.8, bin.specular, bin.shininess),
            Surface::BinWall { axis, inner } => (
                axis_normal(axis),
                BACKGROUND + 5,
                bin.albedo * if inner { 0.75 } else { 1.0 },
                bin.specular,
                bin.shininess,
            ),
        };
        Hit { t: best_t, normal, id, albedo, specular, shininess }
    }

    fn inside_bin(&self, p: Vec3) -> bool {
        let [hx, hy] = self.room.bin_half;
        let [bx, by] = self.room.bin_centre;
        (p.x - bx).abs() <= hx && (p.y - by).abs() <= hy
    }

    fn in_shadow(&self, p: Vec3, bounds: &ShadowBounds) -> bool {
        let ray = Ray { origin: p, dir: self.light.direction };
        let (c, r) = bounds.cluster;
        let hits_cluster = ray_meets_sphere(&ray, c, r);
        self.parts.iter().zip(&bounds.spheres).enumerate().any(|(i, (part, &(c, r)))| {
            (hits_cluster || i == ARM_PART)
                && ray_meets_sphere(&ray, c, r)
                && part.solid.intersect(&ray, T_MIN).is_some()
        })
    }

    fn shade(&self, ray: &Ray, hit: &Hit, bounds: &ShadowBounds) -> Vec3 {
        let p = ray.origin + ray.dir * hit.t;
        let n = hit.normal;
        let l = self.light.direction;
        let ndl = n.dot(l);
        let sky = self.light.ambient * (0.6 + 0.4 * n.z);
        let mut c = hit.albedo * sky;
        if ndl > 0.0 && !self.in_shadow(p + n * 2e-4, bounds) {
            let h = (l - ray.dir).normalize();
            let spec = hit.specular * schlick_pow(n.dot(h).max(0.0), hit.shininess);
            c += (hit.albedo * ndl + Vec3::splat(spec)) * self.light.colour;
        }
        c
    }

    /// Render one view: the 8-bit sRGB image (row-major RGB) and, per held
    /// object, what this camera sees of it.
    pub fn render<R: Rng>(&self, cam: &Camera, rng: &mut R) -> (Vec<u8>, Vec<ObjectInView>) {
        let size = cam.size as usize;
        let rects: Vec<Option<[i32; 4]>> = self.parts.iter().map(|p| cam.box_rect(p.solid.aabb())).collect();
        let bounds = ShadowBounds::new(self);
        let mut linear = vec![Vec3::ZERO; size * size];
        let mut ids = vec![0u8; size * size];
        let mut objects =
            vec![
                ObjectInView { visible_pixels: 0, footprint_pixels: 0, bbox: None, centre: [f32::NAN; 2] };
                self.object_count
            ];
        let mut candidates: Vec<usize> = Vec::with_capacity(self.parts.len());
        let mut row_candidates: Vec<usize> = Vec::with_capacity(self.parts.len());

        // Pass 1: one ray through each pixel centre.
        for y in 0..size {
            row_candidates.clear();
            row_candidates.extend(
                (0..self.parts.len()).filter(|&i| rects[i].is_some_and(|r| r[1] <= y as i32 && (y as i32) < r[3])),
            );
            for x in 0..size {
                candidates.clear();
                candidates.extend(
                    row_candidates
                        .iter()
                        .copied()
                        .filter(|&i| rects[i].is_some_and(|r| r[0] <= x as i32 && (x as i32) < r[2])),
                );
                let ray = cam.ray(x as f32 + 0.5, y as f32 + 0.5);
                let (hit, covered) = self.trace(&ray, &candidates, &bounds);
                if covered != 0 {
                    for (k, o) in objects.iter_mut().enumerate() {
                        o.footprint_pixels += (covered >> k) & 1;
                    }
                }
                if let Some(k) = self.parts.get(hit.id as usize).and_then(|p| p.object) {
                    let o = &mut objects[k];
                    o.visible_pixels += 1;
                    let (x, y) = (x as u32, y as u32);
                    o.bbox = Some(match o.bbox {
                        None => [x, y, x, y],
                        Some([x0, y0, x1, y1]) => [x0.min(x), y0.min(y), x1.max(x), y1.max(y)],
                    });
                }
                ids[y * size + x] = hit.id;
                linear[y * size + x] = self.shade(&ray, &hit, &bounds);
            }
        }

        // Pass 2: supersample pixels on an edge between surfaces.
        // Two more samples on the pixel's diagonals, on either side of the
        // centre one: three samples spread over the pixel.
        const OFFSETS: [(f32, f32); 2] = [(0.2, 0.3), (0.8, 0.7)];
        // Both pixels of an edge between a hand or object part and anything
        // else are supersampled; of an edge inside the room (table, bin,
        // walls), which matters less for counting, only the first pixel.
        let mut edge = vec![false; size * size];
        for y in 0..size {
            for x in 0..size {
                let i = y * size + x;
                for (ok, j) in [(x + 1 < size, i + 1), (y + 1 < size, i + size)] {
                    if ok && ids[i] != ids[j] {
                        edge[i] = true;
                        edge[j] |= ids[i] < BACKGROUND || ids[j] < BACKGROUND;
                    }
                }
            }
        }
        for y in 0..size {
            for x in 0..size {
                if !edge[y * size + x] {
                    continue;
                }
                candidates.clear();
                candidates.extend((0..self.parts.len()).filter(|&i| {
                    rects[i]
                        .is_some_and(|r| r[0] <= x as i32 && (x as i32) < r[2] && r[1] <= y as i32 && (y as i32) < r[3])
                }));
                let mut sum = linear[y * size + x];
                for (dx, dy) in OFFSETS {
                    let ray = cam.ray(x as f32 + dx, y as f32 + dy);
                    let (hit, _) = self.trace(&ray, &candidates, &bounds);
                    sum += self.shade(&ray, &hit, &bounds);
                }
                linear[y * size + x] = sum * (1.0 / 3.0);
            }
        }

        // Exposure, sRGB and sensor noise.
        let mut out = Vec::with_capacity(size * size * 3);
        for c in &linear {
            for ch in 0..3 {
                let v = srgb_255(c[ch] * self.light.exposure) + self.light.noise * gaussian(rng);
                // Round half up; the cast saturates into 0..=255.
                out.push((v + 0.5) as u8);
            }
        }
        for (k, o) in objects.iter_mut().enumerate() {
            let centre = self.parts.iter().find(|p| p.object == Some(k)).map(|p| p.solid.bounding_sphere().0);
            if let Some(c) = centre.and_then(|c| cam.project(c)) {
                o.centre = c;
            }
        }
        (out, objects)
    }

    /// Nearest surface along `ray` among the candidate parts and the room, and
    /// the bit set of objects the ray passes through.
    fn trace(&self, ray: &Ray, candidates: &[usize], bounds: &ShadowBounds) -> (Hit, u32) {
        let mut best: Option<(f32, Vec3, usize)> = None;
        let mut covered = 0u32;
        for &i in candidates {
            let (c, r) = bounds.spheres[i];
            if !ray_meets_sphere(ray, c, r) {
                continue;
            }
            let part = &self.parts[i];
            if let Some((t, n)) = part.solid.intersect(ray, T_MIN) {
                if let Some(k) = part.object {
                    covered |= 1 << k;
                }
                if best.is_none_or(|b| t < b.0) {
                    best = Some((t, n, i));
                }
            }
        }
        let room = self.room_hit(ray);
        match best {
            Some((t, normal, i)) if t < room.t => {
                let m = self.parts[i].material;
                (
                    Hit { t, normal, id: i as u8, albedo: m.albedo, specular: m.specular, shininess: m.shininess },
                    covered,
                )
            }
            _ => (room, covered),
        }
    }
}

/// Smooth noise in `[0, 1]`: a hashed value at each integer lattice point,
/// blended with a smoothstep between them.
fn value_noise(x: f32, y: f32) -> f32 {
    let (ix, iy) = (floor(x), floor(y));
    let (fx, fy) = (x - ix as f32, y - iy as f32);
    let hash = |i: i32, j: i32| {
        let mut h = (i as u32).wrapping_mul(0x8da6_b343) ^ (j as u32).wrapping_mul(0xd816_3841);
        h ^= h >> 13;
        h = h.wrapping_mul(0x2c1b_3c6d);
        (h >> 8) as f32 / (1u32 << 24) as f32
    };
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let top = hash(ix, iy) * (1.0 - sx) + hash(ix + 1, iy) * sx;
    let bottom = hash(ix, iy + 1) * (1.0 - sx) + hash(ix + 1, iy + 1) * sx;
    top * (1.0 - sy) + bottom * sy
}

/// `floor` without a libm call (the baseline x86-64 target has no `roundss`).
fn floor(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}

/// `x^n` for `x` in `[0, 1]` by Schlick's rational approximation: the shape of
/// a specular lobe without a `powf` per sample.
fn schlick_pow(x: f32, n: f32) -> f32 {
    x / (n - n * x + x)
}

/// Approximately standard normal noise: the sum of four 16-bit uniforms
/// (Irwin-Hall), centred and scaled; one 64-bit draw per sample.
fn gaussian<R: Rng>(rng: &mut R) -> f32 {
    let u = rng.next_u64();
    let sum = (u & 0xffff) + ((u >> 16) & 0xffff) + ((u >> 32) & 0xffff) + (u >> 48);
    // Mean 2 * 65535, variance 4 / 12 in units of 65536.
    (sum as f32 / 65536.0 - 2.0) * 3.0f32.sqrt()
}

fn srgb(x: f32) -> f32 {
    if x <= 0.003_130_8 { 12.92 * x } else { 1.055 * x.powf(1.0 / 2.4) - 0.055 }
}

const SRGB_STEPS: usize = 4096;

/// Linear intensity in `[0, 1]` (clamped) to sRGB in `[0, 255]`, by table:
/// three `powf` per pixel were a fifth of the render time.
fn srgb_255(x: f32) -> f32 {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| (0..=SRGB_STEPS).map(|i| srgb(i as f32 / SRGB_STEPS as f32) * 255.0).collect());
    let f = x.clamp(0.0, 1.0) * SRGB_STEPS as f32;
    let i = (f as usize).min(SRGB_STEPS - 1);
    let w = f - i as f32;
    table[i] * (1.0 - w) + table[i + 1] * w
}

/// Index of the arm in [`World::parts`]; it reaches far from the hand, so its
/// shadow is tested on its own rather than inside the hand's bounding sphere.
pub const ARM_PART: usize = 1;

/// Bounding spheres of the parts, and one around the hand and objects: a ray
/// that misses a sphere skips the exact test, and most shadow rays miss the
/// whole hand.
struct ShadowBounds {
    spheres: Vec<(Vec3, f32)>,
    cluster: (Vec3, f32),
}

impl ShadowBounds {
    fn new(world: &World) -> ShadowBounds {
        let spheres: Vec<(Vec3, f32)> = world.parts.iter().map(|p| p.solid.bounding_sphere()).collect();
        let rest: Vec<&(Vec3, f32)> =
            spheres.iter().enumerate().filter(|(i, _)| *i != ARM_PART).map(|(_, s)| s).collect();
        let centre = rest.iter().map(|s| s.0).sum::<Vec3>() / rest.len().max(1) as f32;
        let radius = rest.iter().map(|s| (s.0 - centre).length() + s.1).fold(0.0, f32::max);
        ShadowBounds { spheres, cluster: (centre, radius) }
    }
}

/// Whether the ray (from outside or inside) can meet the sphere ahead of its origin.
fn ray_meets_sphere(ray: &Ray, c: Vec3, r: f32) -> bool {
    let oc = ray.origin - c;
    let b = oc.dot(ray.dir);
    let c2 = oc.length_squared() - r * r;
    c2 <= 0.0 || (b <= 0.0 && b * b >= c2)
}
