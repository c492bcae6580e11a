//! Ray casts against the solids the renderer draws: spheres, capsules (finger
//! links), capped cylinders and oriented boxes. Written by hand because they sit
//! in the renderer's inner loop; settling uses parry3d's contact queries instead.

use parry3d::math::{Mat3, Vec3};

/// A ray `origin + t * dir`, `dir` of unit length.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
}

/// A solid in world coordinates.
#[derive(Clone, Copy, Debug)]
pub enum Solid {
    Sphere {
        center: Vec3,
        radius: f32,
    },
    /// Segment `a`-`b` swept by a ball of `radius`.
    Capsule {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    /// Capped cylinder with end-cap centres `a`, `b`.
    Cylinder {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    /// Oriented box: `axes` columns are the box's local x, y, z in world space.
    Cuboid {
        center: Vec3,
        axes: Mat3,
        half: Vec3,
    },
}

impl Solid {
    /// Centre and radius of a sphere that contains the solid.
    pub fn bounding_sphere(&self) -> (Vec3, f32) {
        match *self {
            Solid::Sphere { center, radius } => (center, radius),
            Solid::Capsule { a, b, radius } => ((a + b) * 0.5, (b - a).length() * 0.5 + radius),
            Solid::Cylinder { a, b, radius } => {
                let h = (b - a).length() * 0.5;
                ((a + b) * 0.5, (h * h + radius * radius).sqrt())
            }
            Solid::Cuboid { center, half, .. } => (center, half.length()),
        }
    }

    /// Corners `(min, max)` of an axis-aligned box that contains the solid.
    pub fn aabb(&self) -> (Vec3, Vec3) {
        match *self {
            Solid::Sphere { center, radius } => (center - radius, center + radius),
            Solid::Capsule { a, b, radius } | Solid::Cylinder { a, b, radius } => {
                (a.min(b) - radius, a.max(b) + radius)
            }
            Solid::Cuboid { center, axes, half } => {
                let extent = axes.abs() * half;
                (center - extent, center + extent)
            }
        }
    }

    /// Nearest hit with `t > t_min`: the distance along the ray and the outward
    /// unit normal there. Rays that start inside a solid are not needed here
    /// (cameras and shadow-ray origins are outside every solid).
    pub fn intersect(&self, ray: &Ray, t_min: f32) -> Option<(f32, Vec3)> {
        let hit = match *self {
            Solid::Sphere { center, radius } => sphere(ray, center, radius),
            Solid::Capsule { a, b, radius } => capsule(ray, a, b, radius),
            Solid::Cylinder { a, b, radius } => cylinder(ray, a, b, radius),
            Solid::Cuboid { center, axes, half } => cuboid(ray, center, axes, half),
        }?;
        (hit.0 > t_min && hit.0.is_finite()).then_some(hit)
    }
}

fn sphere(ray: &Ray, c: Vec3, r: f32) -> Option<(f32, Vec3)> {
    let oc = ray.origin - c;
    let b = oc.dot(ray.dir);
    let h = b * b - (oc.length_squared() - r * r);
    if h < 0.0 {
        return None;
    }
    let t = -b - h.sqrt();
    Some((t, (oc + ray.dir * t) / r))
}

fn capsule(ray: &Ray, pa: Vec3, pb: Vec3, r: f32) -> Option<(f32, Vec3)> {
    // After Inigo Quilez, "intersectors": body first, then the end caps.
    let ba = pb - pa;
    let oa = ray.origin - pa;
    let baba = ba.dot(ba);
    let bard = ba.dot(ray.dir);
    let baoa = ba.dot(oa);
    let rdoa = ray.dir.dot(oa);
    let oaoa = oa.dot(oa);
    let a = baba - bard * bard;
    let b = baba * rdoa - baoa * bard;
    let c = baba * oaoa - baoa * baoa - r * r * baba;
    let h = b * b - a * c;
    if h < 0.0 {
        return None;
    }
    // Parallel to the axis (a = 0), only the end cap facing the ray can be hit.
    let (t, y) = if a > 1e-9 * baba {
        let t = (-b - h.sqrt()) / a;
        (t, baoa + t * bard)
    } else {
        (f32::NAN, if bard > 0.0 { -1.0 } else { baba + 1.0 })
    };
    let t = if y > 0.0 && y < baba {
        t
    } else {
        let oc = if y <= 0.0 { oa } else { ray.origin - pb };
        let b = ray.dir.dot(oc);
        let c = oc.dot(oc) - r * r;
        let h = b * b - c;
        if h <= 0.0 {
            return None;
        }
        -b - h.sqrt()
    };
    let p = ray.origin + ray.dir * t;
    let s = ((p - pa).dot(ba) / baba).clamp(0.0, 1.0);
    Some((t, (p - (pa + ba * s)) / r))
}

fn cylinder(ray: &Ray, pa: Vec3, pb: Vec3, r: f32) -> Option<(f32, Vec3)> {
    let ca = pb - pa;
    let oc = ray.origin - pa;
    let caca = ca.dot(ca);
    let card = ca.dot(ray.dir);
    let caoc = ca.dot(oc);
    let a = caca - card * card;
    if a < 1e-9 * caca {
        // Ray parallel to the axis: only a cap can be hit, the near one.
        let y = if card > 0.0 { 0.0 } else { caca };
        let t = (y - caoc) / card;
        let radial = oc + ray.dir * t - ca * (y / caca);
        let n = ca * (if card > 0.0 { -1.0 } else { 1.0 } / caca.sqrt());
        return (radial.length_squared() <= r * r).then_some((t, n));
    }
    let b = caca * oc.dot(ray.dir) - caoc * card;
    let c = caca * oc.dot(oc) - caoc * caoc - r * r * caca;
    let h = b * b - a * c;
    if h < 0.0 {
        return None;
    }
    let h = h.sqrt();
    let t = (-b - h) / a;
    let y = caoc + t * card;
    if y > 0.0 && y < caca {
        return Some((t, (oc + ray.dir * t - ca * (y / caca)) / r));
    }
    let t = (if y < 0.0 { 0.0 } else { caca } - caoc) / card;
    if (b + a * t).abs() < h {
        let n = ca * (y.signum() / caca.sqrt());
        return Some((t, n));
    }
    None
}

fn cuboid(ray: &Ray, center: Vec3, axes: Mat3, half: Vec3) -> Option<(f32, Vec3)> {
    let ro = axes.transpose() * (ray.origin - center);
    // Keep 1/rd finite: a zero component would make 0 * inf = NaN below.
    let rd = (axes.transpose() * ray.dir).map(|c| if c.abs() < 1e-12 { 1e-12 } else { c });
    let m = rd.recip();
    let n = m * ro;
    let k = m.abs() * half;
    let t1 = -n - k;
    let t2 = -n + k;
    let t_near = t1.max_element();
    let t_far = t2.min_element();
    if t_near > t_far || t_far < 0.0 {
        return None;
    }
    let local = if t_near == t1.x {
        Vec3::new(-rd.x.signum(), 0.0, 0.0)
    } else if t_near == t1.y {
        Vec3::new(0.0, -rd.y.signum(), 0.0)
    } else {
        Vec3::new(0.0, 0.0, -rd.z.signum())
    };
    Some((t_near, axes * local))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray_x(y: f32, z: f32) -> Ray {
        Ray { origin: Vec3::new(-1.0, y, z), dir: Vec3::X }
    }

    #[test]
    fn each_solid_is_hit_on_its_near_face_with_outward_normal() {
        let solids = [
            Solid::Sphere { center: Vec3::ZERO, radius: 0.5 },
            Solid::Capsule { a: Vec3::new(0.0, -1.0, 0.0), b: Vec3::new(0.0, 1.0, 0.0), radius: 0.5 },
            Solid::Cylinder { a: Vec3::new(0.0, 0.0, -1.0), b: Vec3::new(0.0, 0.0, 1.0), radius: 0.5 },
            Solid::Cuboid { center: Vec3::ZERO, axes: Mat3::IDENTITY, half: Vec3::splat(0.5) },
        ];
        for s in solids {
            let (t, n) = s.intersect(&ray_x(0.0, 0.0), 0.0).unwrap_or_else(|| panic!("{s:?} missed"));
            assert!((t - 0.5).abs() < 1e-5, "{s:?}: t={t}");
            assert!((n - Vec3::new(-1.0, 0.0, 0.0)).length() < 1e-5, "{s:?}: n={n}");
            assert!(s.intersect(&ray_x(0.9, 0.9), 0.0).is_none(), "{s:?} must be missed");
            let (c, r) = s.bounding_sphere();
            assert!(c.length() < 1e-6 && r >= 0.5);
        }
    }

    #[test]
    fn caps_and_rotated_boxes() {
        // Down the axis of a cylinder: the cap is hit, normal along the axis.
        let cyl = Solid::Cylinder { a: Vec3::new(0.0, 0.0, -1.0), b: Vec3::new(0.0, 0.0, 1.0), radius: 0.5 };
        let down = Ray { origin: Vec3::new(0.1, 0.0, 3.0), dir: Vec3::new(0.0, 0.0, -1.0) };
        let (t, n) = cyl.intersect(&down, 0.0).expect("cap hit");
        assert!((t - 2.0).abs() < 1e-5 && (n - Vec3::Z).length() < 1e-5);
        // Capsule end cap.
        let cap = Solid::Capsule { a: Vec3::new(0.0, 0.0, -1.0), b: Vec3::new(0.0, 0.0, 1.0), radius: 0.5 };
        let (t, _) = cap.intersect(&down, 0.0).expect("cap hit");
        assert!((t - (2.0 - 0.24f32.sqrt())).abs() < 1e-5, "t={t}");
        // A box turned 45 degrees about z: its edge is nearer than its face.
        let axes = Mat3::from_rotation_z(std::f32::consts::FRAC_PI_4);
        let b = Solid::Cuboid { center: Vec3::ZERO, axes, half: Vec3::splat(0.5) };
        let (t, _) = b.intersect(&ray_x(0.0, 0.0), 0.0).expect("hit");
        assert!((t - (1.0 - 0.5 * 2f32.sqrt())).abs() < 1e-5);
        // t_min rejects hits behind the origin.
        assert!(b.intersect(&ray_x(0.0, 0.0), 1.0).is_none());
    }
}
