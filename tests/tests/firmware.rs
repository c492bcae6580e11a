//! The freestanding firmware image, built as CI would build it and run as a
//! process on the golden captures (a capture stream on standard input:
//! header, four raw RGB8 frames, trailer), prints the golden logits bit for
//! bit, with both kernel sets; reports a stack depth inside the footprint
//! budget; and refuses streams that do not fit its model or are malformed.

use handcount::dataset::{self, LoadOptions};
use handcount_core::View;
use handcount_firmware::{COUNT, DECISION, ERROR, FAMILIARITY, HEAP_PEAK, LOGITS, STACK_PEAK};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

#[path = "common/image.rs"]
mod image;
use image::{STACK_BUDGET, field, refusals, root, stream};

/// Build the image with `model` embedded (its own target dir, so the outer
/// cargo's build lock is not in the way) and return its path.
fn build_image(model: &Path) -> PathBuf {
    build_image_with(model, "image")
}

fn build_image_with(model: &Path, features: &str) -> PathBuf {
    let args = ["-p", "handcount-firmware", "--features", features];
    let name = format!("firmware-{}", features.replace(',', "-"));
    firmware_build(&name, "firmware", &args, ("HANDCOUNT_FIRMWARE_MODEL", model)).join("firmware/handcount-firmware")
}

/// `cargo build --locked --profile PROFILE ARGS` with `var` set, into a
/// target dir of its own (`name`); returns that dir.
fn firmware_build(name: &str, profile: &str, args: &[&str], (var, value): (&str, &Path)) -> PathBuf {
    let target = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let status = Command::new(env!("CARGO"))
        .current_dir(root())
        .args(["build", "-q", "--locked", "--profile", profile])
        .args(args)
        .env("CARGO_TARGET_DIR", &target)
        .env(var, value)
        .status()
        .expect("cargo runs");
    assert!(status.success(), "cargo build {args:?} with {var}={}", value.display());
    target
}

/// Run the image on `input`; its exit status and standard output.
fn run_image_status(image: &Path, input: &[u8], args: &[&str]) -> (Option<i32>, String) {
    let mut child =
        Command::new(image).args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().expect("image starts");
    // The image may stop reading early (a refused header): a closed pipe is fine.
    let _ = child.stdin.take().unwrap().write_all(input);
    let out = child.wait_with_output().unwrap();
    (out.status.code(), String::from_utf8(out.stdout).unwrap())
}

/// Run the image on one capture stream; its standard output.
fn run_image(image: &Path, input: &[u8], args: &[&str]) -> String {
    let (status, out) = run_image_status(image, input, args);
    assert_eq!(status, Some(0), "image exit status:\n{out}");
    out
}

#[test]
fn the_firmware_image_prints_the_golden_logits_for_every_shipped_model() {
    let mut checked = 0;
    for shape in ["sphere", "cylinder", "cube"] {
        let model = root().join("models").join(format!("{shape}.hcm"));
        let golden_dir = root().join("tests/golden").join(shape);
        let image = build_image(&model);
        // The flash budget, 512 KiB, bounds the whole file (its loaded
        // sections are less): the image carries the weights once, stored
        // packed, not the blob and a packed copy beside it.
        let bytes = std::fs::metadata(&image).unwrap().len();
        assert!(bytes < 512 * 1024, "{shape}: the image is {bytes} bytes, over the 512 KiB flash budget");
        let set = dataset::load(&golden_dir, &LoadOptions::default()).expect("golden captures load");
        let golden: serde_json::Value =
            serde_json::from_slice(&std::fs::read(golden_dir.join("logits.json")).unwrap()).unwrap();
        for (i, row) in set.rows.iter().enumerate() {
            let frames = stream(&set.pixels[i], 64, View::ALL);
            let want: Vec<i32> = serde_json::from_value(golden["logits"][&row.capture].clone()).unwrap();
            for args in [&[][..], &["portable"][..]] {
                let out = run_image(&image, &frames, args);
                let logits: Vec<i32> = field(&out, LOGITS).split(' ').map(|v| v.parse().unwrap()).collect();
                assert_eq!(logits, want, "{shape} {} {args:?}:\n{out}", row.capture);
                assert_eq!(field(&out, FAMILIARITY), image::familiarity(shape, &row.capture), "{out}");
                // The count line names the count to act on and the most probable one.
                let argmax = (0..want.len()).fold(0, |b, c| if want[c] > want[b] { c } else { b });
                let count = field(&out, COUNT);
                assert!(count.contains(&format!("(most probable {argmax}, p = ")), "{out}");
                let act = count.split(' ').next().unwrap();
                let decision = field(&out, DECISION);
                assert!(decision == format!("act on {act}") || decision.starts_with("look again (p = "), "{out}");
                assert_eq!(out.lines().filter(|l| l.starts_with("view ")).count(), 4, "one line per streamed view");
                let stack: usize = field(&out, STACK_PEAK).parse().unwrap();
                assert!(stack > 0 && stack <= STACK_BUDGET, "stack {stack} bytes, over the {STACK_BUDGET} budget");
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 18);
}

#[test]
fn the_image_refuses_streams_that_do_not_fit_its_model_or_are_malformed() {
    let image = build_image(&root().join("models/sphere.hcm"));
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let views = &set.pixels[3];
    let good = stream(views, 64, View::ALL);
    let logits = |out: &str| field(out, LOGITS).to_string();
    let want = logits(&run_image(&image, &good, &[]));

    // Views sent in another order, and said so, count the same.
    assert_eq!(logits(&run_image(&image, &image::shuffled(), &[])), want);

    // Frames of another size (5), malformed streams (6) and short ones (3),
    // none counted: the cases every image refuses (common/image.rs).
    for (what, input, code) in refusals() {
        let (status, out) = run_image_status(&image, &input, &[]);
        assert_eq!(status, Some(code), "{what}:\n{out}");
        assert!(out.contains(ERROR) && !out.contains(COUNT), "{what}:\n{out}");
        if code == 5 {
            assert!(field(&out, ERROR).contains("96 px"), "{out}");
        }
    }
}

#[test]
fn the_image_decides_under_the_prior_on_its_command_line_as_the_host_core_does() {
    let image = build_image(&root().join("models/sphere.hcm"));
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let good = stream(&set.pixels[3], 64, View::ALL);
    for (word, want) in image::prior_cases() {
        for args in [&[word.as_str()][..], &["portable", word.as_str()][..]] {
            let out = run_image(&image, &good, args);
            assert!(out.contains(&want), "{args:?}: want\n{want}\nin\n{out}");
        }
    }
    // With no word the prior is uniform.
    assert!(run_image(&image, &good, &[]).contains(&image::prior_cases()[0].1));
    for (word, says) in image::BAD_PRIORS.iter().copied().chain([("fast", "usage")]) {
        let (status, out) = run_image_status(&image, &good, &[word]);
        assert_eq!(status, Some(8), "{word}:\n{out}");
        assert!(field(&out, ERROR).contains(says) && !out.contains(COUNT), "{word}:\n{out}");
    }
}

#[test]
fn the_defmt_image_logs_frames_and_still_counts() {
    // Decoding needs defmt-print (firmware/README.md), which CI does not
    // install: here the image links with defmt's section, counts as before,
    // and writes defmt frames (not text) to standard error.
    let image = build_image_with(&root().join("models/sphere.hcm"), "image,defmt");
    let golden_dir = root().join("tests/golden/sphere");
    let set = dataset::load(&golden_dir, &LoadOptions::default()).unwrap();
    let golden: serde_json::Value =
        serde_json::from_slice(&std::fs::read(golden_dir.join("logits.json")).unwrap()).unwrap();
    let mut child =
        Command::new(&image).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(&stream(&set.pixels[0], 64, View::ALL)).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8(out.stdout).unwrap();
    let want: Vec<i32> = serde_json::from_value(golden["logits"][&set.rows[0].capture].clone()).unwrap();
    let logits: Vec<i32> = field(&stdout, LOGITS).split(' ').map(|v| v.parse().unwrap()).collect();
    assert_eq!(logits, want);
    assert!(!stdout.contains("# "), "events go to defmt, not to the text console");
    assert!(out.stderr.len() >= 3 && out.stderr.contains(&0), "rzCOBS frames end in 0: {:?}", out.stderr);
}

/// The image's lines are bounded buffers (`heapless::String`): one that does
/// not fit is a typed failure with its own exit status, and nothing of it is
/// written.
#[test]
fn a_line_longer_than_its_buffer_is_refused_whole() {
    use handcount_firmware::{Failure, LINE_CAPACITY, say_line};
    use handcount_tests::fuzz::MemoryConsole;
    let mut c = MemoryConsole { input: &[], output: Vec::new() };
    let fits = "x".repeat(LINE_CAPACITY - 1);
    assert_eq!(say_line(&mut c, format_args!("{fits}")), Ok(()));
    assert_eq!(c.output.len(), LINE_CAPACITY);
    let long = "x".repeat(LINE_CAPACITY);
    assert_eq!(say_line(&mut c, format_args!("{long}")), Err(Failure::LineTooLong));
    assert_eq!(c.output.len(), LINE_CAPACITY, "nothing of the long line is written");
    assert_eq!(Failure::LineTooLong.status(), 7);
}

/// Build the float comparison image (its own workspace, firmware/float-image)
/// with the float model `bpk` embedded, in that workspace's `float-check`
/// profile: the shipped profile's code without its fat LTO of Burn (most of
/// this test's time), the same logits.
fn build_float_image(bpk: &Path) -> PathBuf {
    let manifest = root().join("firmware/float-image/Cargo.toml");
    let args = ["--manifest-path", manifest.to_str().unwrap()];
    firmware_build("firmware-float", "float-check", &args, ("HANDCOUNT_FIRMWARE_FLOAT_MODEL", bpk))
        .join("float-check/handcount-firmware-float")
}

/// The float image (Burn's ndarray backend, no std) gives the host's float
/// model's logits on every golden capture: each within 1e-4 of the largest
/// logit's magnitude (the two run the same f32 network on different Burn
/// backends, so the sums round differently), and the same count.
#[test]
fn the_float_image_counts_as_the_host_float_model_on_every_golden_capture() {
    use burn::prelude::*;
    use handcount::train::data::{Augment, Views, batch};
    let mut checked = 0;
    for shape in ["sphere", "cylinder", "cube"] {
        let bpk = root().join("models").join(shape).join("model.bpk");
        let image = build_float_image(&bpk);
        let device = handcount::train::Backend::Flex.device();
        let model = handcount::train::load_model(&bpk, &device).unwrap().valid();
        let set = dataset::load(&root().join("tests/golden").join(shape), &LoadOptions::default()).unwrap();
        for (i, row) in set.rows.iter().enumerate() {
            let x = batch(
                &set,
                Views::Tiled,
                &[i],
                Augment::NONE,
                &mut handcount::sim::capture_rng(0, 0),
                &device.clone().inner(),
            );
            let want: Vec<f32> = model.forward(x).into_data().try_to_vec().unwrap();
            let out = run_image(&image, &stream(&set.pixels[i], 64, View::ALL), &[]);
            let got: Vec<f32> = field(&out, LOGITS).split(' ').map(|v| v.parse().unwrap()).collect();
            assert_eq!(got.len(), want.len(), "{out}");
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-4 * scale, "{shape} {}: {got:?} against {want:?}", row.capture);
            }
            let argmax = (0..want.len()).fold(0, |b, c| if want[c] > want[b] { c } else { b });
            assert_eq!(field(&out, COUNT), argmax.to_string(), "{out}");
            let heap: usize = field(&out, HEAP_PEAK).parse().unwrap();
            assert!(heap > 0, "the float image allocates: {out}");
            checked += 1;
        }
    }
    assert_eq!(checked, 18);
}

/// A model path that names no file is refused when the image is built, by
/// name (not embedded as an empty blob that the image refuses later).
#[test]
fn building_the_image_with_a_missing_blob_fails_naming_it() {
    // A target dir of its own: the failed build must not touch the images
    // the other tests run.
    let target = Path::new(env!("CARGO_TARGET_TMPDIR")).join("firmware-missing-blob");
    let out = Command::new(env!("CARGO"))
        .current_dir(root())
        .args(["build", "-q", "--locked", "--profile", "firmware", "-p", "handcount-firmware", "--features", "image"])
        .env("CARGO_TARGET_DIR", &target)
        .env("HANDCOUNT_FIRMWARE_MODEL", "/nonexistent/model.hcm")
        .output()
        .expect("cargo runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a build with no blob succeeded");
    assert!(err.contains("cannot read the blob /nonexistent/model.hcm"), "{err}");
}
