//! The unfamiliar-capture check on what is shipped: each shipped blob
//! carries its familiarity statistics; the core's distance equals the host
//! reference's (the contract's "Familiarity") on captures of the
//! simulator's look and of the second look (another renderer's cell); few
//! of the first are flagged and many of the second; and a blob without the
//! statistics says it cannot tell, and never calls a capture unfamiliar.

use handcount::dataset::{self, Dataset, LoadOptions};
use handcount::eval::inference;
use handcount::quantize::net::Statistics;
use handcount::quantize::{self, blob::from_blob};
use handcount::second_look::SecondLook;
use handcount::sim::{CountSpec, ObjectShape, SimConfig};
use handcount_core::blob::{HEADER_LEN, LAYER_LEN, LayerKind, Measured, field, seal};
use handcount_core::decide::{Action, CostModel, Prior, decide};
use handcount_core::forward::Kernels;
use indicatif::ProgressBar;
use std::path::Path;

mod common;

fn root() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Captures of `shape` in the simulator's look (seed 7: the README's main
/// job, no decision) and in the second look (uncropped, as a new cell's
/// cameras give them; seed 9, used by no other figure), 40 of each.
fn looks(shape: ObjectShape, dir: &Path) -> (Dataset, Dataset) {
    let (sim, other) = (dir.join("sim"), dir.join("second-look"));
    let config = SimConfig { shape, n: 40, seed: 7, counts: CountSpec::Paper, ..SimConfig::default() };
    dataset::simulate_to_dir(&config, &sim, &ProgressBar::hidden()).unwrap();
    let look = SecondLook { shape, n: 40, seed: 9, max_count: 5, counts: CountSpec::Paper };
    look.write(&other, false, &ProgressBar::hidden()).unwrap();
    let options = LoadOptions { size: 64, require_counts: true, ..LoadOptions::default() };
    (dataset::load(&sim, &options).unwrap(), dataset::load(&other, &options).unwrap())
}

/// The share of `set`'s captures the core flags unfamiliar, after checking
/// every distance against the reference's.
fn flagged(bytes: &[u8], set: &Dataset) -> f64 {
    let model = inference::parse(bytes).unwrap();
    let net = from_blob(bytes).unwrap();
    let idx: Vec<usize> = (0..set.len()).collect();
    let core = inference::core_run(&model, set, &idx, Kernels::best()).unwrap();
    let reference = quantize::reference_outputs(&net, set, &idx);
    let mut unfamiliar = 0;
    for (i, (c, r)) in core.iter().zip(&reference).enumerate() {
        let f = c.familiarity.expect("a shipped blob carries the statistics");
        assert_eq!(Some(f.distance), r.distance, "capture {i}: core and reference distances");
        let d = decide(c, &CostModel::default(), &Prior::UNIFORM);
        assert_eq!(d.action() == Action::Unfamiliar, f.unfamiliar());
        unfamiliar += usize::from(f.unfamiliar());
    }
    unfamiliar as f64 / set.len() as f64
}

/// The floor for another cell's captures flagged: on these 40 the blobs
/// (statistics of the pooled features) flag 100 / 85 / 95 % (sphere /
/// cylinder / cube; with the older z' statistics 60-65 % and 35 %).
const MOST: f64 = 0.75;

#[test]
fn the_shipped_blobs_know_their_own_look_from_another_cells() {
    let shares: Vec<(ObjectShape, f64, f64)> = ObjectShape::ALL
        .into_iter()
        .map(|shape| {
            let dir = tempfile::tempdir().unwrap();
            let (sim, other) = looks(shape, dir.path());
            let bytes = std::fs::read(root().join(format!("models/{}.hcm", shape.name()))).unwrap();
            (shape, flagged(&bytes, &sim), flagged(&bytes, &other))
        })
        .collect();
    println!("unfamiliar (shape, own look, second look): {shares:?}");
    for (shape, own, new) in shares {
        // 40 captures each: at most 2 of the own look, many of the other.
        assert!(own <= 0.05, "{shape:?}: {:.0} % of the simulator's own look flagged", 100.0 * own);
        assert!(new >= MOST, "{shape:?}: only {:.0} % of another cell's captures flagged", 100.0 * new);
    }
}

#[test]
fn a_blob_without_statistics_says_it_cannot_tell() {
    let mut bytes = std::fs::read(root().join("models/sphere.hcm")).unwrap();
    let model = inference::parse(&bytes).unwrap();
    assert_eq!(model.statistics().map(|s| s.measured), Some(Measured::PooledFeatures));
    let pool = (0..model.layers).find(|&i| model.layer(i).unwrap().kind == LayerKind::GlobalAveragePool).unwrap();
    let at = HEADER_LEN + pool * LAYER_LEN + field::layer::FAMILIARITY.start;
    assert_ne!(bytes[at..at + 4], [0; 4], "the shipped blob's statistics are on its pool");
    bytes[at..at + 4].fill(0);
    seal(&mut bytes).unwrap();
    let model = inference::parse(&bytes).unwrap();
    assert_eq!(model.statistics(), None);
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let idx: Vec<usize> = (0..set.len()).collect();
    for l in inference::core_run(&model, &set, &idx, Kernels::Portable).unwrap() {
        assert_eq!(l.familiarity, None);
        assert_ne!(decide(&l, &CostModel::default(), &Prior::UNIFORM).action(), Action::Unfamiliar);
    }
    assert_eq!(from_blob(&bytes).unwrap().familiarity, None);
}

/// A blob made before the pool carried the statistics (z' centroids on the
/// projection, no weights) still loads and is measured as the contract says:
/// the core's distance equals the reference's, and it is the plain squared
/// distance to the nearest z' centroid.
#[test]
fn a_blob_with_the_older_classifier_input_statistics_still_tells() {
    let shipped = std::fs::read(root().join("models/sphere.hcm")).unwrap();
    let mut net = from_blob(&shipped).unwrap();
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let idx: Vec<usize> = (0..set.len()).collect();
    let out = quantize::reference_outputs(&net, &set, &idx);
    // Two "centroids": the first two captures' z' themselves; the threshold
    // between them, so some captures are familiar and some not.
    let centroids: Vec<Vec<i8>> = (0..net.classes).map(|c| out[c.min(1)].classifier_input.clone()).collect();
    let plain = |z: &[i8]| -> i32 {
        centroids
            .iter()
            .map(|c| z.iter().zip(c).map(|(&a, &b)| (a as i32 - b as i32).pow(2)).sum::<i32>())
            .min()
            .unwrap()
    };
    let mut far: Vec<i32> = out.iter().map(|o| plain(&o.classifier_input)).collect();
    far.sort_unstable();
    let threshold = far[far.len() / 2];
    net.familiarity = Some(Statistics {
        threshold,
        measured: Measured::ClassifierInput,
        centroids: centroids.clone(),
        weights: vec![],
    });
    let bytes = quantize::blob::to_blob(&net).unwrap();
    let model = inference::parse(&bytes).unwrap();
    let stats = model.statistics().expect("statistics");
    assert_eq!((stats.measured, stats.dim, stats.threshold), (Measured::ClassifierInput, 128, threshold));
    let back = from_blob(&bytes).unwrap();
    let reference = quantize::reference_outputs(&back, &set, &idx);
    let (mut familiar, mut unfamiliar) = (0, 0);
    for kernels in common::kernel_sets() {
        for ((c, r), o) in inference::core_run(&model, &set, &idx, kernels).unwrap().iter().zip(&reference).zip(&out) {
            let f = c.familiarity.expect("statistics");
            assert_eq!(Some(f.distance), r.distance, "{kernels:?}");
            assert_eq!(f.distance, plain(&o.classifier_input), "{kernels:?}");
            familiar += usize::from(!f.unfamiliar());
            unfamiliar += usize::from(f.unfamiliar());
        }
    }
    assert!(familiar > 0 && unfamiliar > 0, "{familiar} familiar, {unfamiliar} unfamiliar");
}
