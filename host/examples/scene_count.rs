//! What a `--density-mass scene` run's training-only scene head learnt: it
//! predicts each object once on a grid of the space the cameras look at, so
//! the sum of its cells is a count read across the views. This scores that
//! sum (rounded) beside the run's classifier (no prior) on a capture set,
//! from the run's checkpoint, which keeps the heads `model.bpk` drops
//! (docs/lab/scene-target.md).
//!
//! cargo run --release -p handcount --example scene_count -- RUN_DIR SET
use burn::module::Module;
use handcount::dataset::{LoadOptions, load};
use handcount::eval::metrics;
use handcount::train::data::{Augment, batch};
use handcount::train::{Backend, checkpoint_model};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() == 2, "usage: scene_count RUN_DIR SET");
    let device = Backend::Flex.device();
    let (config, model) = checkpoint_model(&PathBuf::from(&args[0]), &device)?;
    anyhow::ensure!(model.scene.is_some(), "{}: not a --density-mass scene run", args[0]);
    let set = load(&PathBuf::from(&args[1]), &LoadOptions { size: config.view_size(), ..LoadOptions::default() })?;
    let valid = model.valid();
    let inner = device.clone().inner();
    let mut rng = handcount::sim::capture_rng(0, 0);
    let max = config.max_count() as u32;
    let idx: Vec<usize> = (0..set.len()).collect();
    let (mut by_classifier, mut by_scene) = (vec![], vec![]);
    for chunk in idx.chunks(64) {
        let x = batch(&set, config.views, chunk, Augment::NONE, &mut rng, &inner);
        let (z, map, pooled) = valid.embedder.project_with_map(x);
        drop(map);
        let z = handcount_net::fourier_features(z, valid.fourier_weight());
        let logits = valid.classifier.forward(z);
        by_classifier.extend(logits.argmax(1).into_data().iter::<i64>().map(|p| p as u32));
        let scene = valid.scene.as_ref().expect("checked").forward(pooled).sum_dim(1);
        by_scene.extend(scene.into_data().iter::<f32>().map(|s| (s.round().max(0.0) as u32).min(max)));
    }
    let truth: Vec<u32> = set.rows.iter().map(|r| r.count.unwrap_or(0)).collect();
    println!("{} captures of {}", truth.len(), args[1]);
    for (name, counts) in [("classifier (no prior)", &by_classifier), ("scene head, rounded sum", &by_scene)] {
        println!("\n{name}\n{}", metrics(&truth, counts, config.max_count() + 1).table());
    }
    Ok(())
}
