//! Transfer to a look no model trained on: the second look's sets, the
//! crop to the hand that `calibrate` finds in them (and its refusals), and
//! the fine-tune recipe on a shifted set, where the earlier recipe fails.

use handcount::dataset::crop::{FindError, FindOptions, Framing, ViewCrops, Window, find_crops, write_crops};
use handcount::dataset::{self, DatasetError, LoadOptions};
use handcount::second_look::SecondLook;
use handcount::sim::{CountSpec, ObjectShape};
use handcount::train::select::FineTune;
use handcount::train::{RunOptions, TrainConfig, train};
use indicatif::ProgressBar;
use std::path::Path;

mod common;

fn hidden() -> ProgressBar {
    ProgressBar::hidden()
}

/// A second-look set of `n` spheres, counts 0 and 3 only.
fn second_look(dir: &Path, n: usize, seed: u64) {
    let look = SecondLook {
        shape: ObjectShape::Sphere,
        n,
        seed,
        max_count: 3,
        counts: CountSpec::Weights(vec![1.0, 0.0, 0.0, 1.0]),
    };
    look.write(dir, false, &hidden()).unwrap();
}

#[test]
fn calibrate_finds_the_small_high_hand_of_the_second_look_and_every_reader_crops_to_it() {
    let dir = tempfile::tempdir().unwrap();
    second_look(dir.path(), 16, 3);
    let crops = find_crops(dir.path(), &FindOptions::default()).unwrap();
    for w in crops.0 {
        // The rig puts the hand small and high, about the middle: the crop is
        // a part of the frame, at its top, about its centre.
        assert!((0.3..0.9).contains(&w.side), "{w:?}");
        assert!(w.y < 0.2, "{w:?}");
        let centre = w.x + 0.5 * w.side * 120.0 / 160.0;
        assert!((0.35..0.65).contains(&centre), "{w:?}");
    }
    let plain = dataset::load(dir.path(), &LoadOptions { size: 32, ..LoadOptions::default() }).unwrap();
    write_crops(dir.path(), &crops).unwrap();
    let cropped = dataset::load(dir.path(), &LoadOptions { size: 32, ..LoadOptions::default() }).unwrap();
    assert_eq!(cropped.crops, Some(crops));
    assert_eq!(cropped.cropped_views, 16 * 4);
    assert_ne!(plain.pixels, cropped.pixels);
    // Writing the crops keeps the set's other keys.
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("dataset.json")).unwrap()).unwrap();
    assert_eq!(meta["generator"], "handcount second-look");
    assert_eq!(ViewCrops::from_json(&meta["view_crops"]).unwrap(), crops);
    // The pixels of a crop: inside the view, whatever the view's size.
    let w = Window::new(0.9, 0.9, 0.5).unwrap();
    assert_eq!(w.pixels(160, 120), (100, 60, 60));
    assert_eq!(w.pixels(10, 10), (5, 5, 5));
}

#[test]
fn calibrate_refuses_too_few_captures_flat_views_mixed_sizes_and_bad_crops() {
    let few = tempfile::tempdir().unwrap();
    second_look(few.path(), 4, 5);
    assert!(matches!(find_crops(few.path(), &FindOptions::default()), Err(FindError::TooFew { captures: 4, .. })));

    // Flat grey views: nothing to find.
    let flat = tempfile::tempdir().unwrap();
    second_look(flat.path(), 8, 6);
    let grey = image::RgbImage::from_pixel(160, 120, image::Rgb([120, 120, 120]));
    for i in 0..8 {
        grey.save(flat.path().join(format!("c{i:06}")).join("left.jpg")).unwrap();
    }
    let e = find_crops(flat.path(), &FindOptions::default()).unwrap_err();
    assert!(matches!(e, FindError::Flat { view: "left" }), "{e}");

    // One camera, two resolutions.
    let mixed = tempfile::tempdir().unwrap();
    second_look(mixed.path(), 8, 7);
    image::RgbImage::new(64, 48).save(mixed.path().join("c000003").join("front.jpg")).unwrap();
    let e = find_crops(mixed.path(), &FindOptions::default()).unwrap_err();
    assert!(matches!(e, FindError::Sizes { view: "front", .. }), "{e}");

    // Bad crops in dataset.json, or a crop beside a zoom, are refused by every reader.
    let meta = few.path().join("dataset.json");
    let original = std::fs::read_to_string(&meta).unwrap();
    let mut value: serde_json::Value = serde_json::from_str(&original).unwrap();
    let good = ViewCrops([Window::new(0.2, 0.0, 0.6).unwrap(); 4]).to_json();
    for (crops, zoom, says) in [
        (serde_json::json!({"back": [0.1, 0.0, 0.5]}), None, "no crop for view `front`"),
        (
            serde_json::json!({"back": [0.1, 0.0, 0.01], "front": [0, 0, 1], "left": [0, 0, 1], "right": [0, 0, 1]}),
            None,
            "side >= 0.1",
        ),
        (serde_json::json!({"top": [0, 0, 1]}), None, "`top` is not a view"),
        (good.clone(), Some(1.2), "both `view_zoom` and `view_crops`"),
    ] {
        value["view_crops"] = crops;
        if let Some(z) = zoom {
            value["view_zoom"] = serde_json::json!(z);
        }
        std::fs::write(&meta, value.to_string()).unwrap();
        let e = dataset::load(few.path(), &LoadOptions::default()).unwrap_err();
        assert!(matches!(e, DatasetError::BadMetadata { .. }) && e.to_string().contains(says), "{e}");
        assert!(Framing::of_dataset(few.path()).is_err());
    }
}

/// A tiny model of the simulator's look (16 px views, counts 0 and 3).
fn tiny_model(run: &Path) -> std::path::PathBuf {
    let data = tempfile::tempdir().unwrap();
    let set = common::tiny_set(data.path());
    train(Some(&set), &common::tiny_config(), run, false, &hidden()).unwrap();
    run.join("model.bpk")
}

#[test]
fn the_fine_tune_recipe_learns_a_shifted_look_where_the_earlier_recipe_does_not_and_never_ends_below_its_start() {
    let first = tempfile::tempdir().unwrap();
    let init = tiny_model(first.path());
    let shifted = tempfile::tempdir().unwrap();
    second_look(shifted.path(), 60, 9);
    // The own-cell path: crop to the hand first.
    write_crops(shifted.path(), &find_crops(shifted.path(), &FindOptions::default()).unwrap()).unwrap();
    let set = dataset::load(shifted.path(), &LoadOptions { size: 16, ..LoadOptions::default() }).unwrap();

    // The README's earlier recipe: five epochs a stage at 3e-4, the
    // inherited classifier, the last epoch kept.
    let recipe = FineTune { contrastive_steps: 40, classifier_steps: 60, ..FineTune::default() };
    let mut new = recipe.config(&init, set.len()).unwrap();
    new.run.replicas = 1;
    let old = TrainConfig {
        contrastive_epochs: 5,
        classifier_epochs: 5,
        run: RunOptions { lr: 3e-4, warmup_steps: 10, ..new.run.clone() },
        classifier_lr: None,
        selection: Default::default(),
        ..new.clone()
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let old_run = train(Some(&set), &old, a.path(), false, &hidden()).unwrap();
    let new_run = train(Some(&set), &new, b.path(), false, &hidden()).unwrap();
    let (o, n) = (old_run.init_comparison.unwrap(), new_run.init_comparison.unwrap());
    eprintln!("held out: start {:.3}, earlier recipe {:.3}, fine-tune {:.3}", o.before, o.after, n.after);
    assert_eq!(o.before, n.before, "both runs hold out the same captures");
    // The earlier recipe gains nothing on this look (its stages are starved of steps).
    assert!(o.after <= o.before, "{o:?}");
    // The recipe: its model is never worse than the start on the held-out
    // split (it is the start, and says so, when training made it worse).
    let ends = if new_run.kept_start { n.before } else { n.after };
    assert_eq!(new_run.kept_start, n.after < n.before);
    assert!(ends >= n.before && ends > o.after, "{n:?} against the earlier recipe's {o:?}");
    // And here it learns the new look: most of the held-out captures right.
    assert!(n.after >= 0.8 && !new_run.kept_start, "{n:?}");
    // The model is the classifier stage's best epoch, scored again at the end.
    if let Some(best) = new_run.kept_epochs.iter().find(|b| b.stage == 2) {
        assert!((best.score - n.after).abs() < 1e-9, "{best:?} against {n:?}");
    }
}
