//! A tiny training run (seconds): the losses fall, checkpoints resume, the
//! saved model loads and predicts.

use handcount::dataset;
use handcount::sim::{CountSpec, ObjectShape};
use handcount::train::data::DensityMass;
use handcount::train::source::SimulatedData;
use handcount::train::{
    Backend, Objective, Pooling, RunOptions, Schedule, TrainConfig, load_model, load_with_prior, predict, train,
    train_for,
};
use indicatif::ProgressBar;

mod common;
use common::{tiny_config as config, tiny_set};

/// Burn's random generator is per device and process-wide: tests that train
/// take turns, so that each run's dropout draws are its own.
static TRAINING: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    TRAINING.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn a_tiny_run_lowers_both_losses_and_its_model_predicts() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let run = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let report = train(Some(&set), &config(), run.path(), false, &ProgressBar::hidden()).expect("trains");
    let stage = |s: u8| report.history.iter().filter(|e| e.stage == s).map(|e| e.loss).collect::<Vec<_>>();
    let (s1, s2) = (stage(1), stage(2));
    assert_eq!((s1.len(), s2.len()), (4, 4));
    assert!(s1.last() < s1.first(), "contrastive loss falls: {s1:?}");
    assert!(s2.last() < s2.first(), "cross-entropy falls: {s2:?}");
    assert!(run.path().join("model.bpk").is_file() && run.path().join("train.json").is_file());

    let device = Backend::Flex.device();
    let model = load_model(&report.model_path, &device).expect("loads");
    let idx: Vec<usize> = (0..set.len()).collect();
    let pred = predict(&model, &set, &idx, &config(), &device);
    assert_eq!(pred.len(), set.len());
    assert!(pred.iter().all(|&p| p <= 3));
    assert!(pred.contains(&3), "half the set holds 3: {pred:?}");

    // A prior correction: `balanced` is what the run trained on (no change);
    // all the weight on 0 objects moves every count to 0.
    let corrected = |prior: CountSpec| {
        let m = load_with_prior(&report.model_path, &config(), Some(&prior), set.shape(), &device).expect("loads");
        predict(&m, &set, &idx, &config(), &device)
    };
    assert_eq!(corrected(CountSpec::Balanced), pred);
    assert!(corrected(CountSpec::Weights(vec![1.0, 0.0, 0.0, 0.0])).iter().all(|&p| p == 0));
}

#[test]
fn resuming_an_interrupted_run_ends_where_the_whole_run_ends() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let cfg = TrainConfig { contrastive_epochs: 2, classifier_epochs: 1, objective: Objective::Supcon, ..config() };
    let whole = tempfile::tempdir().unwrap();
    let a = train(Some(&set), &cfg, whole.path(), false, &ProgressBar::hidden()).unwrap();

    // The same run, stopped after its first epoch: train a 1-epoch run with the
    // same seed, then resume it under the full configuration.
    let part = tempfile::tempdir().unwrap();
    let first = TrainConfig { contrastive_epochs: 1, classifier_epochs: 0, ..cfg.clone() };
    train(Some(&set), &first, part.path(), false, &ProgressBar::hidden()).unwrap();
    // A resumed run refuses a checkpoint made with other options...
    assert!(train(Some(&set), &cfg, part.path(), true, &ProgressBar::hidden()).is_err());
    // ...so rewrite the checkpoint's options to the full run's, as if killed.
    handcount::train::retag_checkpoint(part.path(), &cfg).unwrap();
    let b = train(Some(&set), &cfg, part.path(), true, &ProgressBar::hidden()).unwrap();
    assert_eq!(a.history.len(), b.history.len());
    for (x, y) in a.history.iter().zip(&b.history) {
        assert_eq!((x.stage, x.epoch), (y.stage, y.epoch));
        assert!((x.loss - y.loss).abs() < 1e-5 * x.loss.abs().max(1.0), "{x:?} vs {y:?}");
    }
}

#[test]
fn a_run_killed_after_any_epoch_and_resumed_is_the_uninterrupted_run_bit_for_bit() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    // Two epochs of each stage but the last: the stops below fall inside
    // stage 1, at 1 -> 2, inside stage 2 and at 2 -> 3. With a SupCon memory
    // of earlier batches (emptied at each epoch, so resuming repeats it).
    let cfg = TrainConfig {
        contrastive_epochs: 2,
        classifier_epochs: 2,
        finetune_epochs: 1,
        run: RunOptions { replicas: 2, ..config().run },
        memory: 24,
        ..config()
    };
    let whole = tempfile::tempdir().unwrap();
    let a = train(Some(&set), &cfg, whole.path(), false, &ProgressBar::hidden()).unwrap();
    assert_eq!(a.history.iter().map(|e| e.stage).collect::<Vec<_>>(), vec![1, 1, 2, 2, 3]);
    // Every parameter and batch-norm statistic, in the model's visiting order
    // (the file's bytes differ: Burn stores each parameter's random id).
    struct Collect(Vec<Vec<f32>>);
    impl burn::module::ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<burn::Tensor<D>>) {
            self.0.push(param.val().into_data().iter::<f32>().collect());
        }
    }
    let weights = |dir: &std::path::Path| {
        use burn::module::Module;
        let model = load_model(&dir.join("model.bpk"), &Backend::Flex.device()).unwrap();
        let mut all = Collect(Vec::new());
        model.visit(&mut all);
        all.0
    };
    let expected = weights(whole.path());
    for stop in 1..a.history.len() {
        let part = tempfile::tempdir().unwrap();
        let stopped = train_for(Some(&set), &cfg, part.path(), false, &ProgressBar::hidden(), Some(stop)).unwrap();
        assert!(!stopped.finished && stopped.history.len() == stop);
        let b = train(Some(&set), &cfg, part.path(), true, &ProgressBar::hidden()).unwrap();
        let figures = |r: &handcount::train::TrainReport| {
            r.history.iter().map(|e| (e.stage, e.epoch, e.loss, e.test_accuracy, e.probe_accuracy)).collect::<Vec<_>>()
        };
        assert_eq!(figures(&a), figures(&b), "stopped after epoch {stop}");
        assert!(expected == weights(part.path()), "stopped after epoch {stop}: the weights differ");
    }

    // A checkpoint is tied to the captures it trained on: resuming on other
    // captures with the same options is refused, naming both.
    let part = tempfile::tempdir().unwrap();
    train_for(Some(&set), &cfg, part.path(), false, &ProgressBar::hidden(), Some(1)).unwrap();
    let mut other = set.clone();
    other.pixels[0][0][0] ^= 1;
    let err = train(Some(&other), &cfg, part.path(), true, &ProgressBar::hidden()).unwrap_err().to_string();
    assert!(err.contains("other captures") && err.contains("crc32"), "{err}");
    // --resume without a checkpoint names the file it looked for.
    let empty = tempfile::tempdir().unwrap();
    let err = format!("{:#}", train(Some(&set), &cfg, empty.path(), true, &ProgressBar::hidden()).unwrap_err());
    assert!(err.contains("checkpoint.bin"), "{err}");
}

#[test]
fn the_model_fits_the_edge_budget() {
    use burn::module::Module;
    // Counting the parameters initialises them from Burn's process-wide generator.
    let _turn = one_at_a_time();
    use handcount::train::model::{self, CountModel};
    let m = CountModel::new(6, &Backend::Flex.device());
    assert!(m.num_params() <= 300_000, "{} parameters", m.num_params());
    assert!(m.config.macs(128) <= 25_000_000, "{} MACs", m.config.macs(128));
    assert!(model::PROJECTION.is_power_of_two());
}

/// A shipped model file carries the settings its run trained it with, and
/// loads and counts with nothing beside it (no train.json).
#[test]
fn every_shipped_model_file_describes_itself() {
    use burn::prelude::*;
    let _turn = one_at_a_time();
    use handcount::train::{model, trained_run};
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let alone = tempfile::tempdir().unwrap();
    let device = Backend::Flex.device();
    for shape in ["sphere", "cylinder", "cube"] {
        let bpk = models.join(shape).join("model.bpk");
        let saved = model::saved_config(&bpk).unwrap().unwrap_or_else(|| panic!("{shape}: no settings in the file"));
        let (run, _) = trained_run(&bpk).unwrap();
        assert_eq!(saved.to_string(), run.net.to_string(), "{shape}");
        let copy = alone.path().join(format!("{shape}.bpk"));
        std::fs::copy(&bpk, &copy).unwrap();
        let (a, b) = (load_model(&bpk, &device).unwrap().valid(), load_model(&copy, &device).unwrap().valid());
        let x = Tensor::<4>::random(
            [2, 3, 128, 128],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device.clone().inner(),
        );
        assert_eq!(a.forward(x.clone()).into_data(), b.forward(x).into_data(), "{shape}");
    }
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
    let report = train(Some(&set), &cfg, run.path(), false, &ProgressBar::hidden()).expect("trains");
    // Four samples per training capture: the step count shows it.
    assert_eq!(report.history.len(), 3);
    let device = Backend::Flex.device();
    let model = load_model(&report.model_path, &device).unwrap();
    let pred = predict(&model, &set, &[0, 1, 2], &cfg, &device);
    assert_eq!(pred.len(), 3);
}

fn simulated(config: &TrainConfig) -> TrainConfig {
    TrainConfig {
        run: RunOptions {
            simulate: Some(SimulatedData {
                shape: ObjectShape::Sphere,
                captures_per_epoch: 24,
                seed: 31,
                held_out_captures: 12,
                held_out_seed: 32,
                held_out_counts: CountSpec::Balanced,
                randomize: Default::default(),
            }),
            replicas: 2,
            schedule: Schedule::Cosine,
            warmup_steps: 1,
            ..config.run.clone()
        },
        ..config.clone()
    }
}

#[test]
fn a_simulated_run_draws_fresh_balanced_captures_every_epoch_and_resumes_exactly() {
    let _turn = one_at_a_time();
    let cfg = simulated(&TrainConfig { contrastive_epochs: 2, classifier_epochs: 1, finetune_epochs: 1, ..config() });
    let sim = cfg.run.simulate.clone().unwrap();
    // Epochs are disjoint stretches of the training stream, counts exactly balanced,
    // and none of them is the held-out set.
    let (e0, e1) = (sim.epoch(0, 16, 3, true).unwrap(), sim.epoch(1, 16, 3, false).unwrap());
    let held = sim.held_out(16, 3).unwrap();
    let names = |s: &dataset::Dataset| s.rows.iter().map(|r| r.capture.clone()).collect::<Vec<_>>();
    assert!(names(&e0).iter().all(|n| !names(&e1).contains(n)));
    assert!(e0.pixels.iter().all(|p| !e1.pixels.contains(p) && !held.pixels.contains(p)));
    for c in 0..4 {
        assert_eq!(e0.rows.iter().filter(|r| r.count == Some(c)).count(), 6);
    }
    // Made on one thread or on the pool, an epoch is the same; and so is the
    // training feed's, whether the background thread made it alone, shared it
    // with the waiting trainer, or was never asked (epoch 0, or a resume).
    assert_eq!(sim.epoch(1, 16, 3, true).unwrap().pixels, e1.pixels);
    let mut feed = handcount::train::source::EpochFeed::new(sim.clone(), 16, 3);
    let fed = feed.take(0).unwrap();
    assert_eq!((names(&fed), &fed.pixels), (names(&e0), &e0.pixels));
    assert_eq!(feed.take(1).unwrap().pixels, e1.pixels);
    // (The pause lets the thread get ahead of the trainer; nothing may depend on it.)
    std::thread::sleep(std::time::Duration::from_millis(50));
    assert_eq!(feed.take(2).unwrap().pixels, sim.epoch(2, 16, 3, false).unwrap().pixels);
    assert_eq!(feed.take(5).unwrap().pixels, sim.epoch(5, 16, 3, false).unwrap().pixels);

    let whole = tempfile::tempdir().unwrap();
    let a = train(None, &cfg, whole.path(), false, &ProgressBar::hidden()).unwrap();
    assert_eq!(a.history.iter().map(|e| e.stage).collect::<Vec<_>>(), vec![1, 1, 2, 3]);
    assert!(a.history.iter().filter(|e| e.stage >= 2).all(|e| e.test_accuracy.is_some()));
    assert!(a.history.windows(2).all(|w| w[1].minutes >= w[0].minutes));

    // The same run stopped after its first epoch (the learning-rate schedule
    // spans the whole run, so a shorter configuration would not stand in).
    let part = tempfile::tempdir().unwrap();
    let stopped = train_for(None, &cfg, part.path(), false, &ProgressBar::hidden(), Some(1)).unwrap();
    assert!(!stopped.finished && stopped.history.len() == 1 && !part.path().join("model.bpk").exists());
    let b = train(None, &cfg, part.path(), true, &ProgressBar::hidden()).unwrap();
    assert!(b.finished);
    assert_eq!(a.history.len(), b.history.len());
    for (x, y) in a.history.iter().zip(&b.history) {
        assert_eq!((x.stage, x.epoch), (y.stage, y.epoch));
        assert!((x.loss - y.loss).abs() < 1e-5 * x.loss.abs().max(1.0), "{x:?} vs {y:?}");
        assert_eq!(x.test_accuracy, y.test_accuracy);
    }
    // Training from the simulator and from a folder at once is refused.
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    assert!(train(Some(&set), &cfg, part.path(), false, &ProgressBar::hidden()).is_err());
}

/// Train `cfg` (a density run) whole, and again stopped after its first
/// epoch and resumed (the heads are in the checkpoint): each stage-1 epoch
/// reports its density loss, the two runs are the same, and the saved model
/// is the usual network, no training-only head in the file. Returns the
/// resumed run's folder, for more checks.
fn density_run_resumes_exactly_and_saves_the_plain_network(cfg: &TrainConfig) -> tempfile::TempDir {
    let whole = tempfile::tempdir().unwrap();
    let a = train(None, cfg, whole.path(), false, &ProgressBar::hidden()).unwrap();
    let density: Vec<f64> = a.history.iter().filter_map(|e| e.density_loss).collect();
    assert_eq!(density.len(), cfg.contrastive_epochs, "each stage-1 epoch reports its density loss");
    assert!(density.iter().all(|d| d.is_finite() && *d > 0.0), "{density:?}");
    assert!(a.history.iter().filter(|e| e.stage == 2).all(|e| e.density_loss.is_none()));
    let part = tempfile::tempdir().unwrap();
    train_for(None, cfg, part.path(), false, &ProgressBar::hidden(), Some(1)).unwrap();
    let b = train(None, cfg, part.path(), true, &ProgressBar::hidden()).unwrap();
    for (x, y) in a.history.iter().zip(&b.history) {
        assert!((x.loss - y.loss).abs() < 1e-5 * x.loss.abs().max(1.0), "{x:?} vs {y:?}");
        assert_eq!(x.density_loss.map(|d| (d * 1e4).round()), y.density_loss.map(|d| (d * 1e4).round()));
    }
    let bytes = std::fs::read(&a.model_path).unwrap();
    for head in [&b"density"[..], b"scene"] {
        assert!(!bytes.windows(head.len()).any(|w| w == head), "a training-only head was saved");
    }
    let model = load_model(&a.model_path, &Backend::Flex.device()).unwrap();
    assert!(model.density.is_none() && model.scene.is_none());
    part
}

#[test]
fn a_density_run_trains_its_head_resumes_exactly_and_saves_the_plain_network() {
    let _turn = one_at_a_time();
    let cfg = simulated(&TrainConfig { contrastive_epochs: 2, classifier_epochs: 1, density_weight: 1.0, ..config() });
    let part = density_run_resumes_exactly_and_saves_the_plain_network(&cfg);
    // Without simulated captures there are no object marks to learn from.
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let folder = TrainConfig { density_weight: 1.0, ..config() };
    let err = train(Some(&set), &folder, part.path(), false, &ProgressBar::hidden()).unwrap_err();
    assert!(err.to_string().contains("--density-weight needs --simulate"), "{err}");
    // A target rule without the loss it shapes is refused, not ignored.
    for mass in [DensityMass::Object, DensityMass::Scene] {
        let no_loss = simulated(&TrainConfig { density_mass: mass, ..config() });
        let fresh = tempfile::tempdir().unwrap();
        let err = train(None, &no_loss, fresh.path(), false, &ProgressBar::hidden()).unwrap_err();
        assert!(err.to_string().contains("needs --density-weight"), "{err}");
    }
}

#[test]
fn a_scene_run_trains_both_heads_resumes_exactly_and_saves_the_plain_network() {
    let _turn = one_at_a_time();
    let cfg = simulated(&TrainConfig {
        contrastive_epochs: 2,
        classifier_epochs: 1,
        density_weight: 1.0,
        density_mass: DensityMass::Scene,
        net: Pooling::Spatial.apply(config().net),
        ..config()
    });
    let run = density_run_resumes_exactly_and_saves_the_plain_network(&cfg);
    // The checkpoint keeps both heads, for looking at what they learnt.
    let (_, model) = handcount::train::checkpoint_model(run.path(), &Backend::Flex.device()).unwrap();
    assert!(model.density.is_some() && model.scene.is_some());
}

#[test]
fn sharded_contrastive_gradients_are_those_of_the_whole_batch_loss() {
    use burn::prelude::*;
    use handcount::train::{loss, model::CountModel, step};
    let _turn = one_at_a_time();
    let device = Backend::Flex.device();
    device.seed(3);
    let model = CountModel::new(4, &device);
    let x = Tensor::<4>::random([8, 3, 32, 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
    let labels = [0u32, 0, 1, 1, 2, 2, 3, 3];
    let (value, _, grads) = step::supcon(&model, x.clone(), &labels, 0.1, 2, &mut loss::Memory::new(0), None);

    // The same function in one graph on one thread: each half through the
    // encoder on its own (batch norm per shard), then the loss over both.
    let halves: Vec<Tensor<2>> = step::shard_ranges(8, 2)
        .into_iter()
        .map(|r| loss::fourier_features(model.embedder.project(x.clone().slice(r)), 0.5))
        .collect();
    let l = loss::supcon_loss(Tensor::cat(halves, 0), &labels, 0.1);
    assert!((l.clone().into_scalar::<f32>() as f64 - value).abs() < 1e-5);
    let direct = burn::optim::GradientsParams::from_grads(l.backward(), &model);
    let stem = model.embedder.encoder.stem_weight_id();
    let (a, b) = (grads.get::<4>(stem).unwrap(), direct.get::<4>(stem).unwrap());
    let scale = b.clone().abs().max().into_scalar::<f32>();
    let diff = (a - b).abs().max().into_scalar::<f32>();
    assert!(scale > 0.0 && diff <= 1e-4 * scale, "largest difference {diff} of {scale}");
    assert_eq!(grads.len(), direct.len());

    // With a memory: the step remembers the batch's z' and uses it as keys
    // in the next step, as the loss with those keys over the whole batch.
    let mut memory = loss::Memory::new(12);
    step::supcon(&model, x.clone(), &labels, 0.1, 2, &mut memory, None);
    assert_eq!(memory.len(), 8);
    let (keys, key_labels) = memory.keys(&device).unwrap();
    let (value, _, grads) = step::supcon(&model, x.clone(), &labels, 0.1, 2, &mut memory, None);
    assert_eq!(memory.len(), 12, "full: the oldest rows went");
    let halves: Vec<Tensor<2>> = step::shard_ranges(8, 2)
        .into_iter()
        .map(|r| loss::fourier_features(model.embedder.project(x.clone().slice(r)), 0.5))
        .collect();
    let l = loss::supcon_loss_with(Tensor::cat(halves, 0), &labels, Some((keys, &key_labels)), 0.1);
    assert!((l.clone().into_scalar::<f32>() as f64 - value).abs() < 1e-5);
    let direct = burn::optim::GradientsParams::from_grads(l.backward(), &model);
    let (a, b) = (grads.get::<4>(stem).unwrap(), direct.get::<4>(stem).unwrap());
    let scale = b.clone().abs().max().into_scalar::<f32>();
    let diff = (a - b).abs().max().into_scalar::<f32>();
    assert!(scale > 0.0 && diff <= 1e-4 * scale, "with memory: largest difference {diff} of {scale}");
}

#[test]
fn shards_cover_the_batch_and_the_cosine_schedule_warms_up_and_decays() {
    use handcount::train::step::shard_ranges;
    assert_eq!(shard_ranges(32, 2), vec![0..16, 16..32]);
    assert_eq!(shard_ranges(5, 2), vec![0..2, 2..5]);
    assert_eq!(shard_ranges(1, 4), vec![0..1]);
    let lr = |t| Schedule::Cosine.lr(1e-3, t, 100, 10);
    assert!((lr(0) - 1e-4).abs() < 1e-9 && lr(9) > lr(5));
    assert!(lr(10) > lr(50) && lr(50) > lr(99) && lr(99) < 1e-5);
    assert_eq!(Schedule::Constant.lr(1e-3, 50, 100, 10), 1e-3);
}

#[test]
fn a_per_view_spatial_or_attention_run_trains_and_export_takes_only_the_spatial_one() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let device = Backend::Flex.device();
    let mut cfg = TrainConfig { contrastive_epochs: 1, classifier_epochs: 1, ..config() };
    for pooling in [Pooling::Spatial, Pooling::PerView, Pooling::Attention] {
        cfg.net = pooling.apply(config().net);
        let dir = tempfile::tempdir().unwrap();
        let run = train(Some(&set), &cfg, dir.path(), false, &ProgressBar::hidden()).unwrap();
        assert!(run.history.iter().all(|e| e.loss.is_finite()));
        let model = load_model(&run.model_path, &device).unwrap();
        assert_eq!(Pooling::of(&model.config), Some(pooling));
        let loaded = handcount::quantize::Trained::load(&run.model_path);
        match pooling {
            Pooling::PerView | Pooling::Attention => {
                let err = loaded.err().expect("refused");
                let flag = if pooling == Pooling::PerView { "--pooling per-view" } else { "--pooling attention" };
                assert!(err.to_string().contains(flag), "{err}");
            }
            _ => assert!(loaded.is_ok(), "the spatial head exports"),
        }
    }
    // Single views have no tiles to read apart.
    let single = TrainConfig { views: handcount::train::data::Views::SingleMax, ..cfg };
    let err =
        train(Some(&set), &single, tempfile::tempdir().unwrap().path(), false, &ProgressBar::hidden()).unwrap_err();
    assert!(err.to_string().contains("needs --views tiled"), "{err}");
}

#[test]
fn a_run_started_from_a_trained_model_continues_it_and_compares_both() {
    let _turn = one_at_a_time();
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    let first = tempfile::tempdir().unwrap();
    let cfg = TrainConfig { contrastive_epochs: 3, classifier_epochs: 2, ..config() };
    let a = train(Some(&set), &cfg, first.path(), false, &ProgressBar::hidden()).unwrap();
    assert_eq!(a.init_comparison, None);

    let init = first.path().join("model.bpk");
    let more = TrainConfig {
        contrastive_epochs: 1,
        classifier_epochs: 1,
        init: Some(init.clone()),
        run: RunOptions { seed: 6, ..cfg.run.clone() },
        ..cfg.clone()
    };
    let second = tempfile::tempdir().unwrap();
    let b = train(Some(&set), &more, second.path(), false, &ProgressBar::hidden()).unwrap();
    // The first run's epochs are carried over, marked, and the minutes go on from them.
    let (inherited, own): (Vec<_>, Vec<_>) = b.history.iter().partition(|e| e.inherited);
    assert_eq!(inherited.len(), a.history.len());
    assert_eq!(own.iter().map(|e| e.stage).collect::<Vec<_>>(), vec![1, 2]);
    assert!(b.history.windows(2).all(|w| w[1].minutes >= w[0].minutes));
    // It starts from the trained weights: its contrastive loss starts near
    // where the first run's ended, not where a fresh model starts.
    let stage1 =
        |h: &[&handcount::train::EpochLog]| h.iter().filter(|e| e.stage == 1).map(|e| e.loss).collect::<Vec<_>>();
    let (was, now) = (stage1(&inherited), stage1(&own));
    assert!(now[0] < was[0], "continued loss {now:?} against the first run's {was:?}");
    let c = b.init_comparison.expect("an --init run compares both models");
    assert!((0.0..=1.0).contains(&c.before) && (0.0..=1.0).contains(&c.after));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(second.path().join("train.json")).unwrap()).unwrap();
    assert!(json["report"]["init_comparison"]["before"].is_number());
    assert_eq!(json["config"]["init"].as_str(), Some(init.to_str().unwrap()));

    // A model trained for another input or another Fourier weight is refused.
    for other in [
        TrainConfig { views: handcount::train::data::Views::SingleMax, ..more.clone() },
        TrainConfig { net: more.net.clone().with_fourier_weight(0.25), ..more.clone() },
        TrainConfig { net: Pooling::Spatial.apply(more.net.clone()), ..more.clone() },
        TrainConfig { net: more.net.clone().with_extra_blocks(Some([1, 0, 0])), ..more.clone() },
    ] {
        let dir = tempfile::tempdir().unwrap();
        let e = train(Some(&set), &other, dir.path(), false, &ProgressBar::hidden()).unwrap_err();
        assert!(format!("{e:#}").contains("--init"), "{e:#}");
    }
}

/// A transformer baseline small enough for seconds: 32 px views, 64 fresh
/// simulated cubes an epoch.
fn tiny_transformer(epochs: usize) -> handcount::baselines::BaselineConfig {
    use handcount::baselines::{BaselineConfig, Method, WEIGHT_DECAY, loss::CountLoss};
    BaselineConfig {
        method: Method::Transformer,
        loss: CountLoss::ErrorSensitive,
        objective: Objective::CrossEntropy,
        temperature: 0.1,
        fourier_weight: 0.5,
        epochs,
        weight_decay: WEIGHT_DECAY,
        max_count: 3,
        view_size: 32,
        run: RunOptions {
            batch: 16,
            lr: 1e-3,
            schedule: Schedule::Cosine,
            warmup_steps: 2,
            seed: 3,
            test_share: 0.1,
            augment: true,
            simulate: Some(SimulatedData {
                shape: ObjectShape::Cube,
                captures_per_epoch: 64,
                seed: 5,
                held_out_captures: 16,
                held_out_seed: 6,
                held_out_counts: CountSpec::Balanced,
                randomize: Default::default(),
            }),
            replicas: 2,
        },
    }
}

/// A baseline's options with another learning rate.
fn at_lr(lr: f64, config: handcount::baselines::BaselineConfig) -> handcount::baselines::BaselineConfig {
    handcount::baselines::BaselineConfig { run: RunOptions { lr, ..config.run.clone() }, ..config }
}

#[test]
fn a_transformer_run_lowers_its_loss_resumes_exactly_and_saves_a_model_that_describes_itself() {
    use handcount::baselines::{self, train as train_baseline};
    let _turn = one_at_a_time();
    let bar = ProgressBar::hidden();
    let dir = tempfile::tempdir().unwrap();
    let whole = train_baseline(None, &tiny_transformer(3), &dir.path().join("whole"), false, &bar, None).unwrap();
    let loss = |r: &handcount::train::TrainReport| r.history.iter().map(|e| e.loss).collect::<Vec<_>>();
    assert_eq!(whole.history.len(), 3);
    assert!(whole.history[2].loss < whole.history[0].loss, "the loss falls: {:?}", loss(&whole));
    assert!(whole.history.iter().all(|e| e.test_accuracy.is_some()));
    // Stopped after one epoch, then resumed: the same run.
    let split = dir.path().join("split");
    let first = train_baseline(None, &tiny_transformer(3), &split, false, &bar, Some(1)).unwrap();
    assert!(!first.finished && !split.join("model.bpk").exists());
    let rest = train_baseline(None, &tiny_transformer(3), &split, true, &bar, None).unwrap();
    for (x, y) in loss(&whole).iter().zip(loss(&rest)) {
        assert!((x - y).abs() < 1e-5 * x.abs().max(1.0), "{:?} vs {:?}", loss(&whole), loss(&rest));
    }
    // Other options on the same checkpoint are refused.
    let other = at_lr(5e-4, tiny_transformer(3));
    assert!(train_baseline(None, &other, &split, true, &bar, None).is_err());
    // The file says what it is; it loads and counts; the contrastive loader refuses its run.
    let device = Backend::Flex.device();
    let model = baselines::SavedBaseline::load(&whole.model_path, &device).unwrap().expect("a baseline's file");
    let baselines::SavedBaseline::Transformer(t) = &model else { panic!("not the transformer: {model:?}") };
    assert_eq!(t.config.to_string(), tiny_transformer(3).transformer().to_string());
    let held =
        SimulatedData { held_out_captures: 8, ..tiny_transformer(3).run.simulate.unwrap() }.held_out(32, 3).unwrap();
    let counts = model.predict(&held, &(0..held.len()).collect::<Vec<_>>(), None, &device).unwrap();
    assert_eq!(counts.len(), 8);
    assert!(counts.iter().all(|&c| c <= 3));
    let err = handcount::train::trained_run(&whole.model_path).err().expect("not a contrastive run").to_string();
    assert!(err.contains("transformer baseline"), "{err}");
}

#[test]
fn a_density_map_baseline_learns_its_maps_measures_views_per_object_and_counts() {
    use handcount::baselines::{self, BaselineConfig, Method, density::Combine};
    let _turn = one_at_a_time();
    let bar = ProgressBar::hidden();
    let dir = tempfile::tempdir().unwrap();
    let cfg = at_lr(3e-3, BaselineConfig { method: Method::Density, ..tiny_transformer(4) });
    let run = baselines::train(None, &cfg, dir.path(), false, &bar, None).unwrap();
    let loss: Vec<f64> = run.history.iter().map(|e| e.loss).collect();
    assert!(loss[3] < loss[0], "the map loss falls: {loss:?}");
    let device = Backend::Flex.device();
    let model = baselines::SavedBaseline::load(&run.model_path, &device).unwrap().expect("a baseline's file");
    let baselines::SavedBaseline::Density(net) = &model else { panic!("not the density map: {model:?}") };
    // Objects show in more than one of the four views on average.
    let v = net.config.views_per_object;
    assert!(v > 1.0 && v <= 4.0, "views per object {v}");
    let held = cfg.run.simulate.clone().unwrap().held_out(32, 3).unwrap();
    let all: Vec<usize> = (0..held.len()).collect();
    for rule in [Combine::MaxOverViews, Combine::MassOverViews] {
        let counts = model.predict(&held, &all, Some(rule), &device).unwrap();
        assert!(counts.len() == held.len() && counts.iter().all(|&c| c <= 3));
    }
    // No prior to correct; no object places in a folder.
    assert!(model.adjust_prior(&[0.0; 4]).is_err());
    let folder = BaselineConfig { run: RunOptions { simulate: None, ..cfg.run.clone() }, ..cfg };
    let data = tempfile::tempdir().unwrap();
    let err = baselines::train(Some(&tiny_set(data.path())), &folder, dir.path(), false, &bar, None).unwrap_err();
    assert!(err.to_string().contains("needs --simulate"), "{err}");
}

#[test]
fn a_tactile_baseline_trains_on_the_readings_alone_with_either_recipe() {
    use handcount::baselines::{self, BaselineConfig, Method};
    let _turn = one_at_a_time();
    let bar = ProgressBar::hidden();
    for objective in [Objective::CrossEntropy, Objective::Supcon] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = at_lr(3e-3, BaselineConfig { method: Method::Tactile, objective, ..tiny_transformer(4) });
        let run = baselines::train(None, &cfg, dir.path(), false, &bar, None).unwrap();
        let loss: Vec<f64> = run.history.iter().map(|e| e.loss).collect();
        assert!(loss[3] < loss[0], "{objective:?}: the loss falls: {loss:?}");
        let device = Backend::Flex.device();
        let model = baselines::SavedBaseline::load(&run.model_path, &device).unwrap().expect("a baseline's file");
        let baselines::SavedBaseline::Tactile(net) = &model else { panic!("not the tactile MLP: {model:?}") };
        assert_eq!(net.config.contrastive, objective == Objective::Supcon);
        let held = cfg.run.simulate.clone().unwrap().held_out(32, 3).unwrap();
        let counts = model.predict(&held, &[0, 1, 2], None, &device).unwrap();
        assert!(counts.iter().all(|&c| c <= 3));
    }
    // A folder's captures read their tactile.csv; without it the run is refused.
    let data = tempfile::tempdir().unwrap();
    let set = tiny_set(data.path());
    assert!(set.tactile.as_ref().is_some_and(|t| t.len() == set.len() && t[0].len() == 96));
    let base = tiny_transformer(1);
    let folder = BaselineConfig {
        method: Method::Tactile,
        view_size: 16,
        epochs: 1,
        run: RunOptions { simulate: None, batch: 8, ..base.run.clone() },
        ..base
    };
    let dir = tempfile::tempdir().unwrap();
    baselines::train(Some(&set), &folder, dir.path(), false, &bar, None).unwrap();
    let bare = handcount::dataset::Dataset { tactile: None, ..set };
    let dir = tempfile::tempdir().unwrap();
    let err = baselines::train(Some(&bare), &folder, dir.path(), false, &bar, None).unwrap_err();
    assert!(format!("{err:#}").contains("tactile"), "{err:#}");
}

#[test]
fn a_detector_baseline_learns_its_boxes_and_scores_their_average_precision() {
    use handcount::baselines::{self, BaselineConfig, Method, density::Combine};
    let _turn = one_at_a_time();
    let bar = ProgressBar::hidden();
    let dir = tempfile::tempdir().unwrap();
    let cfg = at_lr(3e-3, BaselineConfig { method: Method::Detector, ..tiny_transformer(4) });
    let run = baselines::train(None, &cfg, dir.path(), false, &bar, None).unwrap();
    let loss: Vec<f64> = run.history.iter().map(|e| e.loss).collect();
    assert!(loss[3] < loss[0], "the detection loss falls: {loss:?}");
    let device = Backend::Flex.device();
    let model = baselines::SavedBaseline::load(&run.model_path, &device).unwrap().expect("a baseline's file");
    let baselines::SavedBaseline::Detector(net) = &model else { panic!("not the detector: {model:?}") };
    let v = net.config.views_per_object;
    assert!(v > 1.0 && v <= 4.0, "views per object {v}");
    let held = cfg.run.simulate.clone().unwrap().held_out(32, 3).unwrap();
    let all: Vec<usize> = (0..held.len()).collect();
    for rule in [Combine::MaxOverViews, Combine::MassOverViews] {
        let counts = model.predict(&held, &all, Some(rule), &device).unwrap();
        assert!(counts.len() == held.len() && counts.iter().all(|&c| c <= 3));
    }
    let ap = model.box_ap(&held, &all, &device).unwrap().expect("simulated captures have boxes");
    assert!((0.0..=1.0).contains(&ap), "{ap}");
    assert!(model.adjust_prior(&[0.0; 4]).is_err());
}

#[test]
fn tactile_beside_the_images_trains_resumes_exactly_and_counts() {
    use handcount::baselines::{self, BaselineConfig, Method, loss::CountLoss};
    let _turn = one_at_a_time();
    let bar = ProgressBar::hidden();
    let cfg = BaselineConfig { method: Method::TactileImages, loss: CountLoss::CrossEntropy, ..tiny_transformer(3) };
    let dir = tempfile::tempdir().unwrap();
    let whole = baselines::train(None, &cfg, &dir.path().join("whole"), false, &bar, None).unwrap();
    let split = dir.path().join("split");
    baselines::train(None, &cfg, &split, false, &bar, Some(1)).unwrap();
    let rest = baselines::train(None, &cfg, &split, true, &bar, None).unwrap();
    for (x, y) in whole.history.iter().zip(&rest.history) {
        assert!((x.loss - y.loss).abs() < 1e-5 * x.loss.abs().max(1.0), "{x:?} vs {y:?}");
        assert_eq!(x.test_accuracy, y.test_accuracy);
    }
    let loss: Vec<f64> = whole.history.iter().map(|e| e.loss).collect();
    assert!(loss[2] < loss[0], "the loss falls: {loss:?}");
    let device = Backend::Flex.device();
    let model = baselines::SavedBaseline::load(&whole.model_path, &device).unwrap().expect("a baseline's file");
    assert!(matches!(model, baselines::SavedBaseline::TactileImages(_)), "{model:?}");
    let held = cfg.run.simulate.clone().unwrap().held_out(32, 3).unwrap();
    let counts = model.predict(&held, &[0, 1, 2, 3], None, &device).unwrap();
    assert!(counts.iter().all(|&c| c <= 3));
}
