//! The simulator's physical promises: what the hand holds is what the label
//! says, nothing interpenetrates, every object rests on something.

use handcount::parry3d::math::Vec3;
use handcount::sim::scene::{self, Body, CONTACT_TOLERANCE, ObjectShape, PENETRATION_TOLERANCE};
use handcount::sim::{CountSpec, SimConfig, capture_rng, simulate_capture, tactile};

/// Gravity along +z of the hand frame (palm down) with a small tilt.
fn gravity(i: usize) -> Vec3 {
    let t = 0.05 * (i as f32 % 5.0 - 2.0);
    Vec3::new(t, -t, 1.0).normalize()
}

#[test]
fn every_shape_and_count_settles_without_overlap_and_with_support() {
    for shape in ObjectShape::ALL {
        for count in 0..=5 {
            for seed in 0..6 {
                let mut rng = capture_rng(1000 + seed, count);
                let g = scene::settle(&mut rng, shape, count, gravity(seed as usize)).expect("settles");
                assert_eq!(g.objects.len(), count, "{shape:?} x{count}: the hand holds what the label says");
                let pen = g.max_penetration();
                assert!(pen <= PENETRATION_TOLERANCE, "{shape:?} x{count} seed {seed}: penetration {pen} m");
                assert!(g.all_objects_supported(), "{shape:?} x{count} seed {seed}: an object rests on nothing");
                // Every object touches something within the contact tolerance.
                for k in 0..count {
                    let nearest = g
                        .pair_distances()
                        .iter()
                        .filter(|(a, b, _)| *a == Body::Object(k) || *b == Body::Object(k))
                        .map(|p| p.2)
                        .fold(f32::INFINITY, f32::min);
                    assert!(
                        nearest <= CONTACT_TOLERANCE,
                        "{shape:?} x{count}: object {k} floats {nearest} m from anything"
                    );
                }
                // Held objects stay in the fingers' reach, on the palm side.
                for o in &g.objects {
                    assert!(o.translation.z > 0.0 && o.translation.z < 0.2, "{:?}", o.translation);
                }
            }
        }
    }
}

#[test]
fn fingers_close_onto_an_empty_hand_until_they_meet_or_stop() {
    let mut rng = capture_rng(5, 5);
    let g = scene::settle(&mut rng, ObjectShape::Sphere, 0, gravity(0)).expect("settles");
    for f in 0..3 {
        let [t1, t2] = g.hand.flex[f];
        assert!(t1 > 0.5 || t2 > 0.5, "finger {f} stayed open: {t1} {t2}");
    }
    assert!(g.max_penetration() <= PENETRATION_TOLERANCE);
}

#[test]
fn captures_carry_the_count_and_consistent_ground_truth() {
    let config = SimConfig { shape: ObjectShape::Cylinder, counts: CountSpec::Balanced, n: 12, ..SimConfig::default() };
    for i in 0..config.n {
        let c = simulate_capture(&config, i).expect("simulates");
        assert_eq!(c.grasp.objects.len(), c.count);
        assert_eq!(c.tactile.len(), tactile::TAXELS);
        for v in 0..4 {
            assert_eq!(c.views[v].len(), 64 * 64 * 3);
            assert_eq!(c.objects[v].len(), c.count);
            for o in &c.objects[v] {
                assert!(o.visible_pixels <= o.footprint_pixels);
                assert_eq!(o.bbox.is_some(), o.visible_pixels > 0);
                if let Some([x0, y0, x1, y1]) = o.bbox {
                    assert!(x0 <= x1 && y0 <= y1 && x1 < 64 && y1 < 64);
                    let area = (x1 - x0 + 1) * (y1 - y0 + 1);
                    assert!(area >= o.visible_pixels, "box holds the visible pixels");
                }
            }
        }
        // The hand and objects are in frame: some object is seen in some view.
        if c.count > 0 {
            assert!(c.objects.iter().flatten().any(|o| o.visible_pixels > 20), "capture {i}: objects out of frame");
        }
    }
}

#[test]
fn cylinders_at_three_or_more_are_sometimes_hidden_in_three_views() {
    let config = SimConfig {
        shape: ObjectShape::Cylinder,
        counts: CountSpec::Weights(vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0]),
        n: 80,
        seed: 3,
        ..SimConfig::default()
    };
    let occluded =
        (0..config.n).filter(|&i| simulate_capture(&config, i).expect("simulates").heavily_occluded()).count();
    assert!(occluded >= 1, "occlusion must make counting hard: {occluded} of {}", config.n);
}

#[test]
fn an_empty_hand_reads_only_tactile_noise() {
    let config = SimConfig { counts: CountSpec::Weights(vec![1.0]), n: 4, ..SimConfig::default() };
    for i in 0..config.n {
        let c = simulate_capture(&config, i).expect("simulates");
        assert_eq!(c.count, 0);
        assert!(c.tactile.iter().all(|x| x.abs() < 0.3), "{:?}", c.tactile);
    }
}

#[test]
fn paper_counts_follow_the_papers_imbalance() {
    let p = CountSpec::Paper.probabilities(ObjectShape::Cube, 5);
    let total = 1221.0 + 381.0 + 140.0 + 40.0 + 18.0;
    assert!((p[0] - 1221.0 / total).abs() < 1e-12);
    assert!((p[4] - 9.0 / total).abs() < 1e-12 && (p[5] - 9.0 / total).abs() < 1e-12, "4+ split evenly: {p:?}");
    assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    let b = CountSpec::Balanced.probabilities(ObjectShape::Sphere, 3);
    assert_eq!(b, vec![0.25; 4]);
    assert_eq!("1,0,3".parse::<CountSpec>().unwrap().probabilities(ObjectShape::Sphere, 2), vec![0.25, 0.0, 0.75]);
    assert!("1,-2".parse::<CountSpec>().is_err());
    assert!("0,0".parse::<CountSpec>().is_err());
    assert!("lots".parse::<CountSpec>().is_err());
    // Drawn counts follow the weights.
    let config =
        SimConfig { counts: CountSpec::Weights(vec![0.0, 1.0, 0.0, 1.0]), max_count: 3, n: 20, ..SimConfig::default() };
    for i in 0..config.n {
        let c = simulate_capture(&config, i).expect("simulates").count;
        assert!(c == 1 || c == 3, "count {c}");
    }
}

#[test]
fn each_shape_settles_its_largest_count_and_larger_ones_are_refused_up_front() {
    use handcount::sim::simulate_with_count;
    for shape in ObjectShape::ALL {
        let most = shape.max_count();
        let config =
            SimConfig { shape, size: 16, max_count: most, counts: CountSpec::Balanced, ..SimConfig::default() };
        config.check().expect("the largest count is allowed");
        for index in 0..20 {
            let mut rng = capture_rng(77, index);
            let c = simulate_with_count(&config, index, most, &mut rng)
                .unwrap_or_else(|e| panic!("{shape:?} x{most}, capture {index}: {e}"));
            assert_eq!(c.count, most);
        }
        let more = SimConfig { max_count: most + 1, ..config };
        let err = more.check().unwrap_err().to_string();
        assert!(err.contains(&format!("1..={most}")), "{err}");
    }
}

#[test]
fn the_shifted_style_keeps_the_grasp_changes_the_look_and_writes_jpeg() {
    use handcount::sim::Style;
    for shape in ObjectShape::ALL {
        let standard =
            SimConfig { shape, counts: CountSpec::Weights(vec![0.0, 0.0, 1.0]), n: 3, ..SimConfig::default() };
        let shifted = SimConfig { style: Style::Shifted, ..standard.clone() };
        for i in 0..3 {
            let (a, b) = (simulate_capture(&standard, i).unwrap(), simulate_capture(&shifted, i).unwrap());
            // The same grasp (the style is drawn after it), another picture.
            assert_eq!((a.count, a.grasp.objects.clone()), (b.count, b.grasp.objects.clone()), "{shape:?}");
            assert_ne!(a.views, b.views, "{shape:?}");
            // Caps and ribbons are parts of their object: still two objects, both seen.
            for view in &b.objects {
                assert_eq!(view.len(), 2);
            }
            assert!(b.objects.iter().flatten().any(|o| o.visible_pixels > 0));
        }
    }
    // Written as JPEG; the reader fits them like any recorded set.
    let dir = tempfile::tempdir().unwrap();
    let cfg = SimConfig { style: Style::Shifted, n: 2, size: 80, ..SimConfig::default() };
    handcount::dataset::simulate_to_dir(&cfg, dir.path(), &indicatif::ProgressBar::hidden()).unwrap();
    assert!(dir.path().join("c000000/back.jpg").is_file() && !dir.path().join("c000000/back.png").exists());
    let set = handcount::dataset::load(dir.path(), &handcount::dataset::LoadOptions::default()).unwrap();
    assert_eq!((set.len(), set.resized_views, set.cropped_views), (2, 8, 0));
}

#[test]
fn the_shifted_style_shows_its_parts_one_at_a_time_on_the_same_grasps() {
    use handcount::sim::{ShiftedParts, Style};
    assert_eq!("all".parse::<ShiftedParts>().unwrap(), ShiftedParts::default());
    let some: ShiftedParts = "light,objects".parse().unwrap();
    assert!(some.objects && some.light && !some.camera && !some.jpeg);
    assert_eq!(some.to_string(), "objects,light");
    assert!("objects,fog".parse::<ShiftedParts>().unwrap_err().contains("surfaces"));
    // Only a shifted set has parts to pick.
    let standard = SimConfig { shifted_parts: some, ..SimConfig::default() };
    assert!(standard.check().unwrap_err().to_string().contains("--style shifted"));

    let full = SimConfig {
        shape: ObjectShape::Sphere,
        style: Style::Shifted,
        counts: CountSpec::Weights(vec![0.0, 0.0, 1.0]),
        n: 2,
        ..SimConfig::default()
    };
    assert!(full.jpeg_views());
    let whole = simulate_capture(&full, 1).unwrap();
    let mut looks = vec![];
    for parts in ["none", "objects", "surfaces", "light", "camera", "blur", "all"] {
        let cfg = SimConfig { shifted_parts: parts.parse().unwrap(), ..full.clone() };
        cfg.check().unwrap();
        let c = simulate_capture(&cfg, 1).unwrap();
        assert_eq!((c.count, &c.grasp.objects), (2, &whole.grasp.objects), "{parts}");
        looks.push(c.views);
    }
    // Each part changes the picture on its own; all of them is the full look.
    for (i, a) in looks.iter().enumerate() {
        assert!(looks[i + 1..].iter().all(|b| a != b), "part {i} changes nothing");
    }
    assert_eq!(looks.last(), Some(&whole.views));
    // Without `jpeg` the views are written as PNG.
    assert!(!SimConfig { shifted_parts: "objects,light".parse().unwrap(), ..full }.jpeg_views());
}

#[test]
fn randomisation_is_opt_in_per_kind_keeps_the_grasp_and_counts_no_clutter() {
    use handcount::sim::Randomize;
    assert_eq!("none".parse::<Randomize>().unwrap(), Randomize::default());
    assert_eq!("all".parse::<Randomize>().unwrap(), Randomize::ALL);
    let some: Randomize = "blur,jpeg,clutter".parse().unwrap();
    assert!(some.blur && some.jpeg && some.clutter && !some.light);
    assert_eq!(some.to_string(), "clutter,blur,jpeg");
    assert_eq!(some.to_string().parse::<Randomize>().unwrap(), some);
    let err = "blur,fog".parse::<Randomize>().unwrap_err();
    assert!(err.contains("fog") && err.contains("clutter"), "{err}");

    let standard = SimConfig {
        shape: ObjectShape::Cube,
        counts: CountSpec::Weights(vec![0.0, 1.0, 1.0]),
        n: 4,
        ..SimConfig::default()
    };
    for kinds in [
        "clutter", "texture", "light", "camera", "material", "blur", "noise", "jpeg", "hand", "framing", "backdrop",
        "all",
    ] {
        let randomized = SimConfig { randomize: kinds.parse().unwrap(), ..standard.clone() };
        for i in 0..2 {
            let (a, b) = (simulate_capture(&standard, i).unwrap(), simulate_capture(&randomized, i).unwrap());
            assert_eq!((a.count, a.grasp.objects.clone()), (b.count, b.grasp.objects.clone()), "{kinds}");
            assert_ne!(a.views, b.views, "{kinds} changes nothing");
            // The bin's clutter is not held: the ground truth still lists the held objects only.
            assert!(b.objects.iter().all(|v| v.len() == b.count), "{kinds}");
            assert!(b.views.iter().all(|v| v.len() == 64 * 64 * 3));
        }
    }
    // Another cell's framing: the held objects come out smaller (the lens
    // zooms out 1-2 times) and off the image's centre.
    let framed = SimConfig { randomize: "framing".parse().unwrap(), ..standard.clone() };
    let (mut area, mut framed_area, mut off_centre) = (0u64, 0u64, 0.0f32);
    for i in 0..8 {
        let (a, b) = (simulate_capture(&standard, i).unwrap(), simulate_capture(&framed, i).unwrap());
        area += a.objects.iter().flatten().map(|o| o.footprint_pixels as u64).sum::<u64>();
        framed_area += b.objects.iter().flatten().map(|o| o.footprint_pixels as u64).sum::<u64>();
        let offset = |c: &[f32; 2]| (c[0] - 32.0).abs().max((c[1] - 32.0).abs());
        off_centre += b.objects.iter().flatten().map(|o| offset(&o.centre)).sum::<f32>()
            - a.objects.iter().flatten().map(|o| offset(&o.centre)).sum::<f32>();
    }
    assert!(framed_area * 10 < area * 7, "framing: objects' footprint {framed_area} px against {area} px");
    assert!(off_centre > 0.0, "framing: the objects are no further off the centre");
}
