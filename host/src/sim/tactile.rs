//! Simulated tactile patches: one on the inner face of each distal link
//! (8 along the link x 3 around it) and one on the palm (4 x 6), 24 taxels each.
//!
//! A taxel reads the proximity of the nearest held object, `1 - d / RANGE`
//! clamped to `[0, 1]` (1 at contact, 0 beyond 3 mm), summed over objects, plus
//! a per-patch offset and per-taxel Gaussian noise: about what a real
//! fingertip pad gives, and noisy enough that counting from it alone is hard.

use super::scene::{Grasp, Link};
use parry3d::math::{Rot3 as Quat, Vec3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

pub const TAXELS_PER_PATCH: usize = 24;
/// Three fingertip patches (thumb, finger 1, finger 2), then the palm.
pub const PATCHES: usize = 4;
pub const TAXELS: usize = TAXELS_PER_PATCH * PATCHES;
const RANGE: f32 = 0.003;
const NOISE: f32 = 0.04;
const OFFSET: f32 = 0.03;

fn fingertip_taxels(link: &Link) -> impl Iterator<Item = Vec3> + '_ {
    let axis = (link.b - link.a).normalize();
    (0..8).flat_map(move |i| {
        let along = link.a + (link.b - link.a) * ((i as f32 + 0.5) / 8.0);
        [-0.7f32, 0.0, 0.7]
            .into_iter()
            .map(move |ang| along + Quat::from_axis_angle(axis, ang) * link.inner * link.radius)
    })
}

fn palm_taxels() -> impl Iterator<Item = Vec3> {
    (0..4).flat_map(|i| (0..6).map(move |j| Vec3::new(-0.024 + 0.016 * i as f32, -0.035 + 0.014 * j as f32, 0.0)))
}

/// The 96 taxel readings of `grasp`, patch by patch.
pub fn read<R: Rng>(grasp: &Grasp, rng: &mut R) -> Vec<f32> {
    let collider = grasp.shape.collider();
    let reach = grasp.shape.bounding_radius() + RANGE;
    let noise = Normal::new(0.0f32, NOISE).expect("finite");
    let links = grasp.hand.links();
    let mut out = Vec::with_capacity(TAXELS);
    let patches: [Vec<Vec3>; PATCHES] = [
        fingertip_taxels(&links[0][1]).collect(),
        fingertip_taxels(&links[1][1]).collect(),
        fingertip_taxels(&links[2][1]).collect(),
        palm_taxels().collect(),
    ];
    for taxels in patches {
        let offset = rng.random_range(-OFFSET..OFFSET);
        for p in taxels {
            let mut v = 0.0;
            for o in &grasp.objects {
                if (o.translation - p).length() > reach {
                    continue;
                }
                let d = collider.distance_to_point(o, p, true);
                v += (1.0 - d / RANGE).clamp(0.0, 1.0);
            }
            out.push(v + offset + noise.sample(rng));
        }
    }
    out
}
