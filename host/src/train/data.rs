//! From an in-memory capture dataset to training batches: the seeded 9:1
//! split by capture, the balanced sampler that oversamples rare counts, the
//! 2x2 tiling and the augmentations that keep tiles in place.

use crate::dataset::{Dataset, ObjectMark};
use burn::prelude::*;
use handcount_core::View;
use rand::Rng;
use rand::seq::SliceRandom;

use handcount_net::OUTPUT_STRIDE;
/// Per-channel normalisation of 8-bit input: `(x / 255 - MEAN) / STD`
/// (the network's input contract, `handcount-net`).
pub use handcount_net::{MEAN, STD};

/// A seeded split of capture indices into (train, test); `test_share` of the
/// captures (at least one when there are two or more) go to test.
pub fn split(n: usize, test_share: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut crate::sim::capture_rng(seed, usize::MAX));
    let n_test = if n >= 2 { ((n as f64 * test_share).round() as usize).clamp(1, n - 1) } else { 0 };
    let test = idx[..n_test].to_vec();
    let mut train = idx[n_test..].to_vec();
    train.sort_unstable();
    let mut test = test;
    test.sort_unstable();
    (train, test)
}

/// One epoch's order of `pool` (indices into the dataset) in which every count
/// is drawn equally often: each count present gets `len / counts` draws,
/// rare ones with replacement, then the whole is shuffled.
pub fn balanced_epoch<R: Rng>(pool: &[usize], labels: &[u32], rng: &mut R) -> Vec<usize> {
    weighted_epoch(pool, labels, None, rng)
}

/// [`balanced_epoch`] with count `c` drawn in proportion to `weights[c]`
/// (hard-count mining: the confused counts drawn more often; a count past
/// the list weighs 1, `None` is the balanced epoch). The epoch holds about
/// as many draws as the pool.
pub fn weighted_epoch<R: Rng>(pool: &[usize], labels: &[u32], weights: Option<&[f64]>, rng: &mut R) -> Vec<usize> {
    let mut by_class: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for &i in pool {
        by_class.entry(labels[i]).or_default().push(i);
    }
    let weight = |c: u32| weights.map_or(1.0, |w| w.get(c as usize).copied().unwrap_or(1.0));
    let total: f64 = by_class.keys().map(|&c| weight(c)).sum();
    let per_class = |c: u32| match weights {
        None => pool.len().div_ceil(by_class.len().max(1)),
        Some(_) => (pool.len() as f64 * weight(c) / total.max(f64::MIN_POSITIVE)).ceil() as usize,
    };
    let mut out = Vec::with_capacity(pool.len() + by_class.len());
    for (&c, members) in &by_class {
        let mut shuffled = members.clone();
        shuffled.shuffle(rng);
        for k in 0..per_class(c) {
            // Every member once before any repeats, then random repeats.
            out.push(if k < shuffled.len() { shuffled[k] } else { shuffled[rng.random_range(0..shuffled.len())] });
        }
    }
    out.shuffle(rng);
    out
}

/// The batches of one epoch drawn in `order`: `batch / views` samples per
/// batch, each repeated `views` times in a row (SupCon's multi-view batches,
/// each copy augmented on its own); `views = 1` is plain chunking.
pub fn batches(order: &[usize], batch: usize, views: usize) -> impl Iterator<Item = Vec<usize>> + '_ {
    let views = views.clamp(1, batch.max(1));
    order.chunks((batch / views).max(1)).map(move |c| c.iter().flat_map(|&i| std::iter::repeat_n(i, views)).collect())
}

/// Augmentations that fit tiled views: no flips or crops that move tiles.
#[derive(Clone, Copy, Debug)]
pub struct Augment {
    /// Largest shift of a view inside its tile, in pixels (edges repeat).
    pub max_shift: i32,
    /// Brightness, contrast and per-channel gain jitter (relative).
    pub colour: f32,
    /// Standard deviation of added noise, in 8-bit levels.
    pub noise: f32,
}

impl Augment {
    pub const NONE: Augment = Augment { max_shift: 0, colour: 0.0, noise: 0.0 };
    pub const DEFAULT: Augment = Augment { max_shift: 3, colour: 0.15, noise: 3.0 };
}

/// How captures become network inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Views {
    /// The four views tiled 2x2 into one image (the paper's "cascaded" input).
    Tiled,
    /// Each view on its own, labelled with the capture's count; a capture's
    /// count is the largest of its four views' predictions (the paper's baseline).
    SingleMax,
}

impl Views {
    /// Samples per capture.
    pub fn per_capture(self) -> usize {
        match self {
            Views::Tiled => 1,
            Views::SingleMax => 4,
        }
    }

    /// Side of the network input for views of side `s`.
    pub fn input_side(self, s: usize) -> usize {
        match self {
            Views::Tiled => 2 * s,
            Views::SingleMax => s,
        }
    }

    /// The samples of the captures `captures`: sample `c * per_capture + k`.
    pub fn samples(self, captures: &[usize]) -> Vec<usize> {
        let k = self.per_capture();
        captures.iter().flat_map(|&c| (0..k).map(move |v| c * k + v)).collect()
    }
}

/// Write view `v` of capture `i`, normalised and augmented, into the `side`
/// x `side` channel-major image `out` with its top-left corner at (`ox`, `oy`).
/// Returns the shift drawn (pixels right and down).
#[allow(clippy::too_many_arguments)]
fn view_into<R: Rng>(
    set: &Dataset,
    i: usize,
    v: View,
    aug: Augment,
    jitter: &Jitter,
    rng: &mut R,
    out: &mut [f32],
    side: usize,
    ox: usize,
    oy: usize,
) -> (i32, i32) {
    let s = set.size as usize;
    let (dx, dy) = if aug.max_shift > 0 {
        (rng.random_range(-aug.max_shift..=aug.max_shift), rng.random_range(-aug.max_shift..=aug.max_shift))
    } else {
        (0, 0)
    };
    let px = &set.pixels[i][v.index()];
    for y in 0..s {
        let sy = (y as i32 - dy).clamp(0, s as i32 - 1) as usize;
        for x in 0..s {
            let sx = (x as i32 - dx).clamp(0, s as i32 - 1) as usize;
            let src = (sy * s + sx) * 3;
            let dst = (oy + y) * side + ox + x;
            for ch in 0..3 {
                let mut val = px[src + ch] as f32;
                if aug.noise > 0.0 {
                    val += rng.random_range(-1.732f32..1.732) * aug.noise;
                }
                let val = ((val / 255.0 - 0.5) * jitter.contrast + 0.5 + jitter.brightness) * jitter.gain[ch];
                out[ch * side * side + dst] = (val - MEAN) / STD;
            }
        }
    }
    (dx, dy)
}

/// Colour jitter drawn once per sample.
struct Jitter {
    brightness: f32,
    contrast: f32,
    gain: [f32; 3],
}

impl Jitter {
    fn draw<R: Rng>(aug: Augment, rng: &mut R) -> Jitter {
        let mut j = |a: f32| if a > 0.0 { rng.random_range(-a..a) } else { 0.0 };
        let a = aug.colour;
        Jitter { brightness: j(a), contrast: 1.0 + j(a), gain: [1.0 + j(a), 1.0 + j(a), 1.0 + j(a)] }
    }
}

/// Each view's shift inside its tile, in [`View::ALL`] order.
pub type Shifts = [(i32, i32); 4];

/// Tile the four views of capture `i` into `out` (`3 * (2S)^2`, channel-major),
/// normalised, with augmentation drawn from `rng`; returns the views' shifts.
pub fn tile_into<R: Rng>(set: &Dataset, i: usize, aug: Augment, rng: &mut R, out: &mut [f32]) -> Shifts {
    let s = set.size as usize;
    let jitter = Jitter::draw(aug, rng);
    View::ALL.map(|v| {
        let (tc, tr) = v.tile();
        view_into(set, i, v, aug, &jitter, rng, out, 2 * s, tc * s, tr * s)
    })
}

/// A batch of network inputs `[B, 3, side, side]` for the `samples` (capture
/// indices when tiled, `capture * 4 + view` for single views).
pub fn batch<R: Rng>(
    set: &Dataset,
    views: Views,
    samples: &[usize],
    aug: Augment,
    rng: &mut R,
    device: &Device,
) -> Tensor<4> {
    Tensor::from_data(batch_data(set, views, samples, aug, rng), device)
}

/// [`batch`]'s values, before they become a tensor: what the training loop's
/// batch-assembly thread makes while the model trains on the batch before.
pub fn batch_data<R: Rng>(set: &Dataset, views: Views, samples: &[usize], aug: Augment, rng: &mut R) -> TensorData {
    batch_data_and_shifts(set, views, samples, aug, rng).0
}

/// [`batch_data`], and each sample's view shifts (one shift, first, for a
/// single view).
pub fn batch_data_and_shifts<R: Rng>(
    set: &Dataset,
    views: Views,
    samples: &[usize],
    aug: Augment,
    rng: &mut R,
) -> (TensorData, Vec<Shifts>) {
    let side = views.input_side(set.size as usize);
    let per = 3 * side * side;
    let mut data = vec![0.0f32; samples.len() * per];
    let mut shifts = Vec::with_capacity(samples.len());
    for (k, &i) in samples.iter().enumerate() {
        let out = &mut data[k * per..(k + 1) * per];
        shifts.push(match views {
            Views::Tiled => tile_into(set, i, aug, rng, out),
            Views::SingleMax => {
                let jitter = Jitter::draw(aug, rng);
                [view_into(set, i / 4, View::ALL[i % 4], aug, &jitter, rng, out, side, 0, 0); 4]
            }
        });
    }
    (TensorData::new(data, [samples.len(), 3, side, side]), shifts)
}

/// Mass an object adds to the density target in one view: 1 when at least
/// [`crate::sim::HIDDEN_FRACTION`] of it shows, less in proportion below.
fn object_mass(visible: f32) -> f32 {
    (visible / crate::sim::HIDDEN_FRACTION).clamp(0.0, 1.0)
}

/// [`object_mass`] of a mark: none when the object is behind the camera.
fn mark_mass(m: &ObjectMark) -> f32 {
    if m.centre.iter().all(|c| c.is_finite()) { object_mass(m.visible) } else { 0.0 }
}

/// What a density target's map sums to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DensityMass {
    /// Each object its full mass in every view it shows in: the map sums
    /// to the objects seen, view by view (an object in three views counts
    /// three times).
    #[default]
    View,
    /// Each object's mass shared among the views it shows in, in
    /// proportion to its per-view mass: the map sums to the count, so the
    /// encoder is asked to tell one object seen three times from three.
    Object,
    /// The `view` map, and beside it each object once at its place in the
    /// scene: a 4 x 4 x 4 grid of 4 cm cells around the point the cameras
    /// aim at, predicted from what the projection head reads by a head that
    /// sees every view. The scene's cells sum to the count, and no single
    /// view tells where an object is in depth: the views must be associated
    /// (`scene_targets`, `handcount_net::SceneHead`).
    Scene,
}

/// Half the side of the cube around the cameras' aim point that the scene
/// target's grid covers (metres; 4 cm cells, about an object apiece): it
/// holds nearly every held sphere and cylinder and 83 % of cubes, the rest
/// adding their mass to its border cells (`scene_targets`' test).
pub const SCENE_HALF_SIDE: f32 = 0.08;

/// The density targets of tiled `samples` (their `shifts` from
/// [`batch_data_and_shifts`]): per sample a map of the encoder's last cells
/// (`[B, 1, 2S / 16, 2S / 16]`, [`handcount_net::OUTPUT_STRIDE`]) in which
/// each held object adds its mass ([`object_mass`]) spread over its view's
/// cells by a Gaussian of half a cell around its centre (shifted as its view
/// was). A map sums to the visible objects over the four views; a network
/// that predicts it must find each object in each view, which a count alone
/// does not ask. `None` when `set` has no object marks.
/// With [`DensityMass::Object`] each object's masses are shared among its
/// views instead, so the map sums to the count.
/// With [`DensityMass::Scene`], each sample's map of cells and its
/// [`scene_targets`] side by side, `[B, 1, 1, G * G + SCENE_CELLS]`.
pub fn density_targets(set: &Dataset, samples: &[usize], shifts: &[Shifts], mass: DensityMass) -> Option<TensorData> {
    match mass {
        DensityMass::Scene => {
            // [B, 1, 1, G * G + SCENE_CELLS]: as the model's two heads' outputs
            // (`CountModel::features_and_density`).
            let view = density_targets_at(set, samples, shifts, OUTPUT_STRIDE, DensityMass::View)?;
            let scene = scene_targets(set, samples)?;
            let cells = view.shape().iter().skip(2).product();
            let (a, b) = (view.as_slice::<f32>().ok()?, scene.as_slice::<f32>().ok()?);
            let both: Vec<f32> = a
                .chunks_exact(cells)
                .zip(b.chunks_exact(handcount_net::SCENE_CELLS))
                .flat_map(|(a, b)| a.iter().chain(b).copied())
                .collect();
            Some(TensorData::new(both, [samples.len(), 1, 1, cells + handcount_net::SCENE_CELLS]))
        }
        _ => density_targets_at(set, samples, shifts, OUTPUT_STRIDE, mass),
    }
}

/// The scene targets of `samples`: per sample the [`handcount_net::SCENE_GRID`]^3
/// cells of a cube of side `2 * SCENE_HALF_SIDE` around the cameras' aim
/// point (cell `(x, y, z)` at `(z * G + y) * G + x`; `[B, SCENE_CELLS]`), each held object adding its largest
/// mass over the views ([`object_mass`]: 1 when a quarter of it shows in
/// some view) spread by a Gaussian of half a cell around its centre
/// ([`crate::sim::Capture::places`]). Augmentation shifts move views by a few
/// pixels, not the scene, so the target ignores them. `None` when `set` does
/// not know the places (captures read from a folder).
pub fn scene_targets(set: &Dataset, samples: &[usize]) -> Option<TensorData> {
    use handcount_net::{SCENE_CELLS, SCENE_GRID as G};
    let (places, objects) = (set.places.as_ref()?, set.objects.as_ref()?);
    let cell = 2.0 * SCENE_HALF_SIDE / G as f32;
    let sigma = cell / 2.0;
    let centre = |i: usize| -SCENE_HALF_SIDE + (i as f32 + 0.5) * cell;
    let mut out = vec![0.0f32; samples.len() * G * G * G];
    let mut spread = vec![0.0f32; G * G * G];
    for (k, &i) in samples.iter().enumerate() {
        let map = &mut out[k * G * G * G..(k + 1) * G * G * G];
        for (j, p) in places[i].iter().enumerate() {
            let mass = objects[i].iter().filter_map(|view| view.get(j)).map(mark_mass).fold(0.0, f32::max);
            if mass == 0.0 {
                continue;
            }
            for (c, w) in spread.iter_mut().enumerate() {
                let (dx, dy, dz) = (centre(c % G) - p[0], centre(c / G % G) - p[1], centre(c / (G * G)) - p[2]);
                *w = (-(dx * dx + dy * dy + dz * dz) / (2.0 * sigma * sigma)).exp();
            }
            let total: f32 = spread.iter().sum();
            if total <= 0.0 || !total.is_finite() {
                continue;
            }
            for (m, w) in map.iter_mut().zip(&spread) {
                *m += mass * w / total;
            }
        }
    }
    Some(TensorData::new(out, [samples.len(), SCENE_CELLS]))
}

/// [`density_targets`] on a map of one cell per `stride` x `stride` input
/// pixels (`[B, 1, 2S / stride, 2S / stride]`), a Gaussian of half a cell.
pub fn density_targets_at(
    set: &Dataset,
    samples: &[usize],
    shifts: &[Shifts],
    stride: usize,
    mass_rule: DensityMass,
) -> Option<TensorData> {
    let objects = set.objects.as_ref()?;
    let s = set.size as usize;
    let (cells, grid) = (s.div_ceil(stride), (2 * s).div_ceil(stride));
    let stride = stride as f32;
    let sigma = stride / 2.0;
    let mut out = vec![0.0f32; samples.len() * grid * grid];
    let mut spread = vec![0.0f32; cells * cells];
    for (k, (&i, shift)) in samples.iter().zip(shifts).enumerate() {
        let map = &mut out[k * grid * grid..(k + 1) * grid * grid];
        let marks = &objects[i];
        // An object's mass over the four views (the same index in every
        // view's list), for DensityMass::Object.
        let total = |j: usize| -> f32 { marks.iter().filter_map(|view| view.get(j)).map(mark_mass).sum() };
        for v in View::ALL {
            let (tc, tr) = v.tile();
            let (dx, dy) = shift[v.index()];
            for (j, mark) in marks[v.index()].iter().enumerate() {
                let mass = mark_mass(mark);
                if mass == 0.0 {
                    continue;
                }
                let mass = match mass_rule {
                    DensityMass::View | DensityMass::Scene => mass,
                    DensityMass::Object => mass / total(j), // >= mass > 0
                };
                let [cx, cy] = mark.centre;
                let (cx, cy) = (cx + dx as f32, cy + dy as f32);
                for (c, w) in spread.iter_mut().enumerate() {
                    let ex = ((c % cells) as f32 + 0.5) * stride - cx;
                    let ey = ((c / cells) as f32 + 0.5) * stride - cy;
                    *w = (-(ex * ex + ey * ey) / (2.0 * sigma * sigma)).exp();
                }
                let total: f32 = spread.iter().sum();
                if total <= 0.0 || !total.is_finite() {
                    continue;
                }
                for (c, w) in spread.iter().enumerate() {
                    let (gx, gy) = (tc * cells + c % cells, tr * cells + c / cells);
                    if gx < grid && gy < grid {
                        map[gy * grid + gx] += mass * w / total;
                    }
                }
            }
        }
    }
    Some(TensorData::new(out, [samples.len(), 1, grid, grid]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_epochs_oversample_rare_counts_and_see_everything() {
        let labels: Vec<u32> = (0..100).map(|i| if i < 90 { 0 } else { 1 }).collect();
        let pool: Vec<usize> = (0..100).collect();
        let epoch = balanced_epoch(&pool, &labels, &mut crate::sim::capture_rng(1, 2));
        assert_eq!(epoch.len(), 100);
        assert_eq!(epoch.iter().filter(|&&i| labels[i] == 1).count(), 50);
        // Every rare capture appears; 50 of the 90 common ones do, once each.
        for i in 90..100 {
            assert!(epoch.contains(&i));
        }
        let common: std::collections::HashSet<_> = epoch.iter().filter(|&&i| i < 90).collect();
        assert_eq!(common.len(), 50);
    }

    #[test]
    fn weighted_epochs_draw_each_count_in_proportion_and_equal_weights_are_the_balanced_epoch() {
        let labels: Vec<u32> = (0..120).map(|i| i % 3).collect();
        let pool: Vec<usize> = (0..120).collect();
        let rng = || crate::sim::capture_rng(1, 2);
        let epoch = weighted_epoch(&pool, &labels, Some(&[1.0, 1.0, 2.0]), &mut rng());
        let of = |c: u32| epoch.iter().filter(|&&i| labels[i] == c).count();
        assert_eq!((of(0), of(1), of(2)), (30, 30, 60));
        // Every capture of the doubled count appears before any repeats.
        assert_eq!(epoch.iter().filter(|&&i| labels[i] == 2).collect::<std::collections::HashSet<_>>().len(), 40);
        assert_eq!(weighted_epoch(&pool, &labels, None, &mut rng()), balanced_epoch(&pool, &labels, &mut rng()));
        // A zero weight leaves a count out.
        let none_of_two = weighted_epoch(&pool, &labels, Some(&[1.0, 1.0, 0.0]), &mut rng());
        assert!(none_of_two.iter().all(|&i| labels[i] != 2) && none_of_two.len() == 120);
    }

    #[test]
    fn multi_view_batches_repeat_each_sample_and_keep_the_batch_size() {
        let order: Vec<usize> = (10..20).collect();
        let b: Vec<Vec<usize>> = batches(&order, 4, 2).collect();
        assert_eq!(
            b,
            vec![
                vec![10, 10, 11, 11],
                vec![12, 12, 13, 13],
                vec![14, 14, 15, 15],
                vec![16, 16, 17, 17],
                vec![18, 18, 19, 19]
            ]
        );
        let plain: Vec<Vec<usize>> = batches(&order, 4, 1).collect();
        assert_eq!(plain.len(), 3);
        assert_eq!(plain.concat(), order);
    }

    #[test]
    fn density_targets_put_each_visible_object_in_its_cell_and_follow_the_shift() {
        use crate::dataset::{LabelRow, ObjectMark};
        let mark = |x: f32, y: f32, visible: f32| ObjectMark { centre: [x, y], visible, bbox: None };
        // A 64 px capture: one object fully visible in the back view (tile
        // 0, 0) at cell (1, 2), one barely visible (mass 0.4) in the right
        // view (tile 1, 1), one behind the camera in the front view.
        let set = Dataset {
            root: "mem".into(),
            size: 64,
            rows: vec![LabelRow { line: 2, capture: "c0".into(), count: Some(2), shape: None }],
            pixels: vec![Default::default()],
            objects: Some(vec![[
                vec![mark(24.0, 40.0, 1.0)],
                vec![mark(f32::NAN, f32::NAN, 1.0)],
                vec![],
                vec![mark(56.0, 8.0, 0.1)],
            ]]),
            ..Dataset::default()
        };
        let still = density_targets(&set, &[0], &[[(0, 0); 4]], DensityMass::View).expect("marks known");
        assert_eq!(still.shape().to_vec(), vec![1, 1, 8, 8]);
        let map: Vec<f32> = still.iter::<f32>().collect();
        assert!((map.iter().sum::<f32>() - 1.4).abs() < 1e-5);
        let argmax =
            |m: &[f32], range: std::ops::Range<usize>| range.max_by(|&a, &b| m[a].total_cmp(&m[b])).expect("cells");
        // Back view: cells 0..4 of rows 0..4; its mass peaks at (1, 2).
        let back: Vec<usize> = (0..4).flat_map(|y| (0..4).map(move |x| y * 8 + x)).collect();
        assert!((back.iter().map(|&c| map[c]).sum::<f32>() - 1.0).abs() < 1e-5);
        assert_eq!(argmax(&map, 0..32), 2 * 8 + 1);
        // The right view's object at (3, 0) of its tile: (7, 4) of the map.
        assert!((map[4 * 8 + 7] - map[32..].iter().copied().fold(0.0, f32::max)).abs() < 1e-6);
        // Shifting the back view 16 px right moves its peak one cell right.
        let moved =
            density_targets(&set, &[0], &[[(16, 0), (0, 0), (0, 0), (0, 0)]], DensityMass::View).expect("marks known");
        let moved: Vec<f32> = moved.iter::<f32>().collect();
        assert_eq!(argmax(&moved, 0..32), 2 * 8 + 2);
        // A loaded folder has no marks.
        assert!(density_targets(&Dataset { objects: None, ..set }, &[0], &[[(0, 0); 4]], DensityMass::View).is_none());
    }

    #[test]
    fn the_split_is_seeded_disjoint_and_nine_to_one() {
        let (train, test) = split(100, 0.1, 4);
        assert_eq!((train.len(), test.len()), (90, 10));
        assert!(test.iter().all(|i| !train.contains(i)));
        assert_eq!(split(100, 0.1, 4), (train, test.clone()));
        assert_ne!(split(100, 0.1, 5).1, test);
    }

    #[test]
    fn on_simulated_captures_each_views_density_sums_to_the_objects_it_shows() {
        use crate::sim::ObjectShape;
        let sim = crate::train::source::SimulatedData {
            captures_per_epoch: 12,
            ..crate::train::source::SimulatedData::new(ObjectShape::Cylinder)
        };
        let set = sim.epoch(0, 32, 5, false).unwrap();
        let samples: Vec<usize> = (0..set.len()).collect();
        let objects = set.objects.as_ref().unwrap();
        for stride in [8, OUTPUT_STRIDE] {
            let t =
                density_targets_at(&set, &samples, &vec![[(0, 0); 4]; set.len()], stride, DensityMass::View).unwrap();
            let cells: Vec<f32> = t.iter::<f32>().collect();
            let g = 64 / stride;
            for (k, marks) in objects.iter().enumerate() {
                let map = &cells[k * g * g..(k + 1) * g * g];
                for v in View::ALL {
                    let (tc, tr) = v.tile();
                    let half = g / 2;
                    let sum: f32 =
                        (0..half * half).map(|c| map[(tr * half + c / half) * g + tc * half + c % half]).sum();
                    let marks = &marks[v.index()];
                    let mass: f32 =
                        marks.iter().filter(|m| m.centre[0].is_finite()).map(|m| object_mass(m.visible)).sum();
                    assert!((sum - mass).abs() < 1e-4, "capture {k} {}: {sum} against {mass}", v.name());
                    // Every object seen (at least a quarter visible) adds exactly one.
                    let seen = marks.iter().filter(|m| m.visible >= crate::sim::HIDDEN_FRACTION).count() as f32;
                    assert!(sum + 1e-4 >= seen && sum <= marks.len() as f32 + 1e-4);
                }
                let count = set.rows[k].count.unwrap() as usize;
                assert_eq!(marks.iter().map(Vec::len).max(), Some(count), "every view marks every held object");
            }
        }
        // Shared among its views, each object seen anywhere adds one to the
        // whole map: it sums to the count (less any object seen nowhere).
        let t = density_targets(&set, &samples, &vec![[(0, 0); 4]; set.len()], DensityMass::Object).unwrap();
        let cells: Vec<f32> = t.iter::<f32>().collect();
        let g = 2 * 32 / OUTPUT_STRIDE;
        for (k, marks) in objects.iter().enumerate() {
            let sum: f32 = cells[k * g * g..(k + 1) * g * g].iter().sum();
            let count = set.rows[k].count.unwrap() as usize;
            let seen = (0..count)
                .filter(|&j| marks.iter().any(|view| view[j].centre[0].is_finite() && view[j].visible > 0.0))
                .count() as f32;
            assert!((sum - seen).abs() < 1e-3, "capture {k}: {sum} against {seen} of {count}");
        }
        assert!(objects.iter().any(|m| m[0].len() >= 2), "some capture holds several objects");
    }

    #[test]
    fn scene_targets_put_each_held_object_once_at_its_place_and_sum_to_the_count() {
        use crate::sim::ObjectShape;
        use handcount_net::{SCENE_CELLS, SCENE_GRID as G};
        let cell = 2.0 * SCENE_HALF_SIDE / G as f32;
        for shape in [ObjectShape::Sphere, ObjectShape::Cylinder, ObjectShape::Cube] {
            let sim = crate::train::source::SimulatedData {
                captures_per_epoch: 60,
                ..crate::train::source::SimulatedData::new(shape)
            };
            let set = sim.epoch(0, 32, 5, false).unwrap();
            let samples: Vec<usize> = (0..set.len()).collect();
            let t = scene_targets(&set, &samples).unwrap();
            assert_eq!(t.shape().to_vec(), vec![set.len(), SCENE_CELLS]);
            let cells: Vec<f32> = t.iter::<f32>().collect();
            // Beside the view map in the training's targets.
            let both = density_targets(&set, &samples, &vec![[(0, 0); 4]; set.len()], DensityMass::Scene).unwrap();
            let view = density_targets(&set, &samples, &vec![[(0, 0); 4]; set.len()], DensityMass::View).unwrap();
            let (both, view): (Vec<f32>, Vec<f32>) = (both.iter().collect(), view.iter().collect());
            let n = 2 * 32 / OUTPUT_STRIDE;
            for k in 0..set.len() {
                let row = &both[k * (n * n + SCENE_CELLS)..(k + 1) * (n * n + SCENE_CELLS)];
                assert_eq!(row[..n * n], view[k * n * n..(k + 1) * n * n]);
                assert_eq!(row[n * n..], cells[k * SCENE_CELLS..(k + 1) * SCENE_CELLS]);
            }
            let (places, objects) = (set.places.as_ref().unwrap(), set.objects.as_ref().unwrap());
            let (mut held, mut within) = (0, 0);
            for (k, (places, marks)) in places.iter().zip(objects).enumerate() {
                let count = set.rows[k].count.unwrap() as usize;
                assert_eq!(places.len(), count);
                let inside = |p: &[f32; 3]| p.iter().all(|c| c.abs() < SCENE_HALF_SIDE);
                held += places.len();
                within += places.iter().filter(|p| inside(p)).count();
                // The map sums to the objects a quarter visible in some view
                // (less in proportion for the rest).
                let seen = (0..count)
                    .filter(|&j| marks.iter().any(|v| v[j].centre[0].is_finite() && v[j].visible >= 0.25))
                    .count() as f32;
                let map = &cells[k * G * G * G..(k + 1) * G * G * G];
                let sum: f32 = map.iter().sum();
                assert!(sum + 1e-4 >= seen && sum <= count as f32 + 1e-4, "{shape:?} capture {k}: {sum}, {seen}");
                // One object: its largest cell is the one it lies in.
                if count == 1 && seen == 1.0 {
                    let at = |c: f32| (((c + SCENE_HALF_SIDE) / cell) as usize).min(G - 1);
                    let [x, y, z] = places[0].map(at);
                    let top = (0..map.len()).max_by(|&a, &b| map[a].total_cmp(&map[b])).unwrap();
                    assert_eq!(top, (z * G + y) * G + x, "{shape:?} capture {k}");
                }
            }
            // The cube holds nearly every sphere and cylinder (99.9 and 99.5 %
            // of 1,500 held objects each) and most cubes (83 %: they lie
            // wider; the rest add their mass to its border cells).
            let share = within as f32 / held as f32;
            let least = if shape == ObjectShape::Cube { 0.75 } else { 0.97 };
            assert!(share >= least, "{shape:?}: {within} of {held} inside");
        }
    }
}
