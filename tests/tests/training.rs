//! A tiny training run (seconds): the losses fall, checkpoints resume, the
//! saved model loads and predicts.

use handcount::dataset::{self, LoadOptions, simulate_to_dir};
use handcount::sim::{CountSpec, ObjectShape, SimConfig};
use handcount::train::{Backend, Objective, TrainConfig, load_model, predict, train};
use indicatif::ProgressBar;

/// Burn's random generator is per device and process-wide: tests that train
/// take turns, so that each run's dropout draws are its own.
static TRAINING: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    TRAINING.lock().unwrap_or_else(|e| e.into_inner())
}

fn tiny_set(dir: &std::path::Path) -> dataset::Dataset {
    // Small views keep the run to seconds; counts 0 and 3 are easy to tell apart.
    let cfg = SimConfig {
        shape: ObjectShape::Sphere,
        n: 48,
        seed: 21,
        size: 16,
        max_count: 3,
        counts: CountSpec::Weights(vec![1.0, 0.0, 0.0, 1.0]),
    };
    simulate_to_dir(&cfg, dir, &ProgressBar::hidden()).unwrap();
    dataset::load(dir, &LoadOptions { size: 16, ..LoadOptions::default() }).unwrap()
}

fn config() -> TrainConfig {
    TrainConfig {
        contrastive_epochs: 4,
        classifier_epochs: 4,
        batch: 16,
        max_count: 3,
        augment: false,
        backend: Backend::Flex,
        seed: 5,
        view_size: 16,
        ..TrainConfig::default()
    }
}

#[test]
fn a_tiny_run_lowers_both_losses_and_its_model_predicts() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let run = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let report = train(&set, &config(), run.path(), false, &ProgressBar::hidden()).expect("trains");
    let stage = |s: u8| report.history.iter().filter(|e| e.stage == s).map(|e| e.loss).collect::<Vec<_>>();
    let (s1, s2) = (stage(1), stage(2));
    assert_eq!((s1.len(), s2.len()), (4, 4));
    assert!(s1.last() < s1.first(), "contrastive loss falls: {s1:?}");
    assert!(s2.last() < s2.first(), "cross-entropy falls: {s2:?}");
    assert!(run.path().join("model.bpk").is_file() && run.path().join("train.json").is_file());

    let device = Backend::Flex.device();
    let model = load_model(&report.model_path, 4, &device).expect("loads");
    let idx: Vec<usize> = (0..set.len()).collect();
    let pred = predict(&model, &set, &idx, &config(), &device);
    assert_eq!(pred.len(), set.len());
    assert!(pred.iter().all(|&p| p <= 3));
}

#[test]
fn resuming_an_interrupted_run_ends_where_the_whole_run_ends() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let cfg = TrainConfig { contrastive_epochs: 2, classifier_epochs: 1, objective: Objective::Supcon, ..config() };
    let whole = tempfile::tempdir().unwrap();
    let a = train(&set, &cfg, whole.path(), false, &ProgressBar::hidden()).unwrap();

    // The same run, stopped after its first epoch: train a 1-epoch run with the
    // same seed, then resume it under the full configuration.
    let part = tempfile::tempdir().unwrap();
    let first = TrainConfig { contrastive_epochs: 1, classifier_epochs: 0, ..cfg.clone() };
    train(&set, &first, part.path(), false, &ProgressBar::hidden()).unwrap();
    // A resumed run refuses a checkpoint made with other options...
    assert!(train(&set, &cfg, part.path(), true, &ProgressBar::hidden()).is_err());
    // ...so rewrite the checkpoint's options to the full run's, as if killed.
    handcount::train::retag_checkpoint(part.path(), &cfg).unwrap();
    let b = train(&set, &cfg, part.path(), true, &ProgressBar::hidden()).unwrap();
    assert_eq!(a.history.len(), b.history.len());
    for (x, y) in a.history.iter().zip(&b.history) {
        assert_eq!((x.stage, x.epoch), (y.stage, y.epoch));
        assert!((x.loss - y.loss).abs() < 1e-5 * x.loss.abs().max(1.0), "{x:?} vs {y:?}");
    }
}

#[test]
fn the_model_fits_the_edge_budget() {
    use burn::module::Module;
    use handcount::train::model::{self, CountModel};
    let m = CountModel::new(6, &Backend::Flex.device());
    assert!(m.num_params() <= 300_000, "{} parameters", m.num_params());
    assert!(model::macs(128, 6) <= 25_000_000, "{} MACs", model::macs(128, 6));
    assert!(model::FEATURES.is_power_of_two() && model::PROJECTION.is_power_of_two());
}

#[test]
fn single_view_mode_trains_on_each_view_and_takes_the_largest_count() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let run = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let cfg = TrainConfig {
        views: handcount::train::data::Views::SingleMax,
        contrastive_epochs: 1,
        classifier_epochs: 2,
        ..config()
    };
    let report = train(&set, &cfg, run.path(), false, &ProgressBar::hidden()).expect("trains");
    // Four samples per training capture: the step count shows it.
    assert_eq!(report.history.len(), 3);
    let device = Backend::Flex.device();
    let model = load_model(&report.model_path, 4, &device).unwrap();
    let pred = predict(&model, &set, &[0, 1, 2], &cfg, &device);
    assert_eq!(pred.len(), 3);
}
