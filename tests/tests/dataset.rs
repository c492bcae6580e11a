//! The capture format: determinism, the round trip, and every kind of bad input.

use handcount::dataset::{self, DatasetError, LoadOptions, Zoom, simulate_to_dir};
use handcount::sim::{CountSpec, ObjectShape, SimConfig, simulate_capture};
use handcount_core::View;
use handcount_tests::tree_bytes;
use indicatif::ProgressBar;
use std::path::Path;

fn hidden() -> ProgressBar {
    ProgressBar::hidden()
}

fn config(n: usize) -> SimConfig {
    SimConfig { shape: ObjectShape::Cube, n, seed: 11, counts: CountSpec::Balanced, ..SimConfig::default() }
}

fn simulate_with_threads(cfg: &SimConfig, dir: &Path, threads: usize) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| simulate_to_dir(cfg, dir, &hidden())).expect("simulate");
}

#[test]
fn same_seed_and_options_give_identical_bytes_whatever_the_thread_count() {
    let (a, b, c) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let cfg = config(10);
    simulate_with_threads(&cfg, a.path(), 1);
    simulate_with_threads(&cfg, b.path(), 2);
    let (ta, tb) = (tree_bytes(a.path()), tree_bytes(b.path()));
    assert_eq!(ta.len(), 10 * 7 + 2, "7 files per capture, labels.csv and dataset.json");
    assert!(ta == tb, "output depends on the thread count");
    simulate_with_threads(&SimConfig { seed: 12, ..cfg }, c.path(), 2);
    assert!(tree_bytes(c.path()) != ta, "another seed gives other captures");
}

#[test]
fn a_written_dataset_loads_back_pixel_for_pixel() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(6);
    simulate_with_threads(&cfg, dir.path(), 2);
    let set = dataset::load(dir.path(), &LoadOptions::default()).expect("loads");
    assert_eq!(set.len(), 6);
    assert_eq!(set.unlisted_folders, 0);
    for (i, row) in set.rows.iter().enumerate() {
        let c = simulate_capture(&cfg, i).unwrap();
        assert_eq!(row.count, Some(c.count as u32));
        assert_eq!(row.shape.as_deref(), Some("cube"));
        for v in View::ALL {
            assert!(set.pixels[i][v.index()] == c.views[v.index()], "capture {i} view {}", v.name());
        }
    }
    // The simulator's ground truth comes back too: tactile readings and
    // object marks (objects.csv, written to 4 and 2 decimals).
    let (tactile, objects) = (set.tactile.as_ref().unwrap(), set.objects.as_ref().unwrap());
    for i in 0..set.len() {
        let c = simulate_capture(&cfg, i).unwrap();
        assert!(tactile[i].iter().zip(&c.tactile).all(|(a, b)| (a - b).abs() <= 5e-4));
        for v in View::ALL {
            let (read, truth) = (&objects[i][v.index()], &c.objects[v.index()]);
            assert_eq!(read.len(), truth.len());
            for (m, o) in read.iter().zip(truth) {
                assert!((m.visible - o.visible_fraction()).abs() <= 5e-5);
                if o.centre[0].is_finite() {
                    assert!((m.centre[0] - o.centre[0]).abs() <= 5e-3 && (m.centre[1] - o.centre[1]).abs() <= 5e-3);
                }
                assert_eq!(m.bbox, o.bbox.map(|b| b.map(|v| v as f32)));
            }
        }
    }
    // Another input size is a resize, never a crop; the marks scale with it.
    let small = dataset::load(dir.path(), &LoadOptions { size: 32, ..LoadOptions::default() }).unwrap();
    assert_eq!(small.pixels[0][0].len(), 32 * 32 * 3);
    let (big, half) = (&objects[0][0], &small.objects.as_ref().unwrap()[0][0]);
    for (a, b) in big.iter().zip(half) {
        assert_eq!(b.bbox, a.bbox.map(|q| q.map(|v| v / 2.0)));
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("dataset.json")).unwrap()).unwrap();
    assert_eq!(meta["seed"], 11);
    assert_eq!(meta["options"]["shape"], "cube");
}

/// A small valid dataset to break in one way per test.
fn valid_set() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    simulate_with_threads(&config(3), dir.path(), 1);
    dir
}

fn load(dir: &Path) -> Result<dataset::Dataset, DatasetError> {
    dataset::load(dir, &LoadOptions::default())
}

fn write_labels(dir: &Path, text: &str) {
    std::fs::write(dir.join("labels.csv"), text).unwrap();
}

#[test]
fn missing_view_names_the_capture_folder_and_view() {
    let d = valid_set();
    std::fs::remove_file(d.path().join("c000001/left.png")).unwrap();
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingView { view: "left", dir } if dir.ends_with("c000001")), "{e}");
    assert!(e.to_string().contains("c000001") && e.to_string().contains("left"), "{e}");
}

#[test]
fn a_jpeg_view_is_accepted_in_place_of_png() {
    let d = valid_set();
    let img = image::open(d.path().join("c000000/front.png")).unwrap();
    std::fs::remove_file(d.path().join("c000000/front.png")).unwrap();
    img.save(d.path().join("c000000/front.jpg")).unwrap();
    let set = load(d.path()).expect("jpeg view loads");
    assert_eq!(set.pixels[0][1].len(), 64 * 64 * 3);
}

#[test]
fn a_view_that_is_not_square_is_cut_to_its_centred_square_and_counted() {
    let d = valid_set();
    // 96 x 64: red and blue bands of 16 px at the sides, green between.
    let img = image::RgbImage::from_fn(96, 64, |x, _| match x {
        0..16 => image::Rgb([255, 0, 0]),
        80.. => image::Rgb([0, 0, 255]),
        _ => image::Rgb([0, 255, 0]),
    });
    img.save(d.path().join("c000000/back.png")).unwrap();
    let set = load(d.path()).unwrap();
    assert_eq!((set.cropped_views, set.resized_views), (1, 0));
    // The bands are gone, nothing is stretched: every pixel is green.
    assert!(set.pixels[0][0].chunks(3).all(|p| p == [0, 255, 0]));
    // Taller than wide, and at another side: cut, then resized.
    image::RgbImage::from_pixel(40, 50, image::Rgb([9, 9, 9])).save(d.path().join("c000001/left.png")).unwrap();
    let set = load(d.path()).unwrap();
    assert_eq!((set.cropped_views, set.resized_views), (2, 1));
    assert_eq!(set.pixels[1][2].len(), 64 * 64 * 3);
    let (_, fit) = dataset::read::fit_view(image::RgbImage::new(40, 50), 64, Zoom::NONE);
    assert_eq!(fit, dataset::read::ViewFit { from: (40, 50), window: (0, 5, 40), cropped: true, resized: true });
}

/// `dataset.json` with `extra` merged in.
fn set_metadata(dir: &Path, extra: serde_json::Value) {
    let path = dir.join("dataset.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    for (k, v) in extra.as_object().unwrap() {
        meta[k] = v.clone();
    }
    std::fs::write(path, serde_json::to_vec(&meta).unwrap()).unwrap();
}

#[test]
fn a_dataset_zoom_cuts_every_view_to_its_centre_and_moves_the_object_marks_with_it() {
    let d = valid_set();
    let plain = load(d.path()).unwrap();
    assert_eq!((plain.zoom, plain.cropped_views), (Zoom::NONE, 0));
    set_metadata(d.path(), serde_json::json!({ "view_zoom": 2.0 }));
    let zoomed = load(d.path()).unwrap();
    assert_eq!(zoomed.zoom, Zoom::new(2.0).unwrap());
    assert_eq!((zoomed.cropped_views, zoomed.resized_views), (12, 12), "every view of the 3 captures");
    // Each view is its centred 32 x 32, resized to 64: what the reader's
    // function makes of the written PNG.
    for (i, row) in zoomed.rows.iter().enumerate() {
        for v in View::ALL {
            let img = image::open(d.path().join(&row.capture).join(format!("{}.png", v.name()))).unwrap().to_rgb8();
            let (want, fit) = dataset::read::fit_view(img, 64, Zoom::new(2.0).unwrap());
            assert_eq!(fit.window, (16, 16, 32));
            assert!(zoomed.pixels[i][v.index()] == want.into_raw());
        }
    }
    // A mark at (x, y) moves to ((x - 16) * 2, (y - 16) * 2).
    let (before, after) = (plain.objects.as_ref().unwrap(), zoomed.objects.as_ref().unwrap());
    for (a, b) in before.iter().flatten().flatten().zip(after.iter().flatten().flatten()) {
        if a.centre[0].is_finite() {
            assert!((b.centre[0] - (a.centre[0] - 16.0) * 2.0).abs() < 1e-3);
            assert!((b.centre[1] - (a.centre[1] - 16.0) * 2.0).abs() < 1e-3);
        }
        assert_eq!(b.bbox, a.bbox.map(|q| q.map(|v| (v - 16.0) * 2.0)));
    }
    // A zoom changes the pixels, so a training run's checkpoint tells them apart.
    assert_ne!(plain.fingerprint(), zoomed.fingerprint());
}

#[test]
fn a_zoom_that_is_not_a_number_from_1_to_4_names_dataset_json() {
    for bad in [serde_json::json!(0.5), serde_json::json!(4.5), serde_json::json!("1.15"), serde_json::json!(null)] {
        let d = valid_set();
        set_metadata(d.path(), serde_json::json!({ "view_zoom": bad.clone() }));
        let e = load(d.path()).unwrap_err();
        assert!(matches!(&e, DatasetError::BadMetadata { path, .. } if path.ends_with("dataset.json")), "{bad}: {e}");
        assert!(e.to_string().contains("view_zoom"), "{e}");
    }
    let d = valid_set();
    std::fs::write(d.path().join("dataset.json"), b"{ not json").unwrap();
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::BadMetadata { .. }));
    assert!("0.9".parse::<Zoom>().is_err() && "x".parse::<Zoom>().is_err());
    assert_eq!("1.15".parse::<Zoom>().unwrap().factor(), 1.15);
}

#[test]
fn corrupt_and_truncated_pngs_name_the_file() {
    let d = valid_set();
    let path = d.path().join("c000002/back.png");
    std::fs::write(&path, b"this is not a png").unwrap();
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::BadImage { path: p, .. } if p.ends_with("c000002/back.png")), "{e}");

    let d = valid_set();
    let path = d.path().join("c000000/right.png");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::BadImage { path: p, .. } if p.ends_with("c000000/right.png")), "{e}");
}

#[test]
fn a_listed_capture_that_is_absent_names_the_line() {
    let d = valid_set();
    std::fs::remove_dir_all(d.path().join("c000001")).unwrap();
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingCapture { line: 3, .. }), "{e}");
    assert!(e.to_string().contains("line 3"), "{e}");
}

#[test]
fn duplicate_capture_names_both_lines() {
    let d = valid_set();
    write_labels(d.path(), "capture,count,shape\nc000000,1,cube\nc000001,2,cube\nc000000,1,cube\n");
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::DuplicateCapture { line: 4, first: 2, .. }), "{e}");
}

#[test]
fn negative_and_non_numeric_counts_are_rejected_with_their_line() {
    for (bad, line) in [("-1", 3u64), ("two", 3), ("1.5", 3)] {
        let d = valid_set();
        write_labels(d.path(), &format!("capture,count\nc000000,1\nc000001,{bad}\n"));
        let e = load(d.path()).unwrap_err();
        assert!(matches!(&e, DatasetError::BadCount { line: l, value, .. } if *l == line && value == bad), "{e}");
    }
}

#[test]
fn labels_without_the_needed_columns_say_which() {
    let d = valid_set();
    write_labels(d.path(), "name,count\nc000000,1\n");
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingColumn { column: "capture", .. }), "{e}");
    write_labels(d.path(), "capture,shape\nc000000,cube\n");
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingColumn { column: "count", .. }), "{e}");
    std::fs::remove_file(d.path().join("labels.csv")).unwrap();
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::Io { .. }));
}

#[test]
fn columns_are_found_by_name_and_counts_may_be_empty_when_unlabelled() {
    let d = valid_set();
    write_labels(d.path(), "shape,extra,count,capture\ncube,x,,c000002\ncube,y,2,c000000\n");
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::MissingCount { line: 2, .. }));
    let set = dataset::load(d.path(), &LoadOptions { require_counts: false, ..LoadOptions::default() }).unwrap();
    assert_eq!(set.rows.iter().map(|r| r.count).collect::<Vec<_>>(), vec![None, Some(2)]);
    assert_eq!(set.unlisted_folders, 1, "c000001 is not listed");
}

#[test]
fn bad_capture_names_are_rejected() {
    let d = valid_set();
    write_labels(d.path(), "capture,count\n../etc,1\n");
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::BadCaptureName { line: 2, .. }));
}

#[test]
fn skip_bad_leaves_out_broken_captures_and_says_which() {
    let d = valid_set();
    std::fs::remove_file(d.path().join("c000001/front.png")).unwrap();
    let set = dataset::load(d.path(), &LoadOptions { skip_bad: true, ..LoadOptions::default() }).unwrap();
    assert_eq!(set.len(), 2);
    assert_eq!(set.skipped.len(), 1);
    assert_eq!(set.skipped[0].0, "c000001");
    assert!(set.skipped[0].1.contains("front"));
}

#[test]
fn contact_sheet_shows_every_capture_asked_for() {
    let d = valid_set();
    let opts = handcount::preview::SheetOptions { captures: 3, columns: 2, view_size: 32 };
    let sheet = handcount::preview::contact_sheet(d.path(), &opts).unwrap();
    // Two columns of 2x2 views with gaps, two rows with captions.
    assert_eq!(sheet.width(), 4 + 2 * (64 + 4));
    assert_eq!(sheet.height(), 4 + 2 * (64 + 20 + 4));
    // The first tile holds the first capture's back view, resized.
    let set = dataset::read_labels(d.path()).unwrap();
    let first = set.iter().enumerate().min_by_key(|(i, r)| (r.count, *i)).unwrap().1;
    let expect = dataset::read::decode_view(&d.path().join(&first.capture).join("back.png"), 32, Zoom::NONE).unwrap();
    let px = sheet.get_pixel(4 + 16, 4 + 16).0;
    let k = (16 * 32 + 16) * 3;
    assert_eq!(px, [expect[k], expect[k + 1], expect[k + 2]]);
}

#[test]
fn signed_counts_repeated_columns_and_ambiguous_views_are_refused() {
    let d = valid_set();
    write_labels(d.path(), "capture,count\nc000000,+2\n");
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::BadCount { line: 2, .. }));
    write_labels(d.path(), "capture,count,count\nc000000,1,2\n");
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::DuplicateColumn { column: "count", .. }));

    let d = valid_set();
    let back = d.path().join("c000001/back.png");
    std::fs::copy(&back, d.path().join("c000001/back.jpg")).unwrap();
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::AmbiguousView { view: "back", .. }), "{e}");
    std::fs::remove_file(d.path().join("c000001/back.jpg")).unwrap();
    std::fs::remove_file(&back).unwrap();
    std::fs::create_dir(&back).unwrap();
    let e = load(d.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::ViewNotAFile { view: "back", .. }), "{e}");
}

#[test]
fn unlabelled_captures_may_come_without_a_count_column() {
    let d = valid_set();
    write_labels(d.path(), "capture,shape\nc000000,cube\nc000001,cube\n");
    let set = dataset::load(d.path(), &LoadOptions { require_counts: false, ..LoadOptions::default() }).unwrap();
    assert_eq!(set.rows.iter().map(|r| r.count).collect::<Vec<_>>(), vec![None, None]);
    assert!(matches!(load(d.path()).unwrap_err(), DatasetError::MissingColumn { column: "count", .. }));
}
