//! The freestanding firmware image, built as CI would build it and run as a
//! process on the golden captures (four raw RGB8 frames on standard input),
//! prints the golden logits bit for bit, with both kernel sets; and reports
//! a stack depth inside the footprint budget.

use handcount::dataset::{self, LoadOptions};
use handcount_firmware::{COUNT, LOGITS, STACK_PEAK};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Build the image with `model` embedded (its own target dir, so the outer
/// cargo's build lock is not in the way) and return its path.
fn build_image(model: &Path) -> PathBuf {
    build_image_with(model, "image")
}

fn build_image_with(model: &Path, features: &str) -> PathBuf {
    let target = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("firmware-{}", features.replace(',', "-")));
    let status = Command::new(env!("CARGO"))
        .current_dir(root())
        .args(["build", "-q", "--locked", "-p", "handcount-firmware", "--features", features, "--profile", "firmware"])
        .env("CARGO_TARGET_DIR", &target)
        .env("HANDCOUNT_FIRMWARE_MODEL", model)
        .status()
        .expect("cargo runs");
    assert!(status.success(), "the firmware image builds");
    target.join("firmware/handcount-firmware")
}

/// Run the image on one capture's frames; its standard output.
fn run_image(image: &Path, frames: &[u8], args: &[&str]) -> String {
    let mut child =
        Command::new(image).args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().expect("image starts");
    child.stdin.take().unwrap().write_all(frames).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "image exit status {:?}", out.status);
    String::from_utf8(out.stdout).unwrap()
}

fn field<'a>(out: &'a str, prefix: &str) -> &'a str {
    out.lines().find_map(|l| l.strip_prefix(prefix)).unwrap_or_else(|| panic!("no {prefix:?} line in {out}"))
}

#[test]
fn the_firmware_image_prints_the_golden_logits_for_every_shipped_model() {
    let mut checked = 0;
    for shape in ["sphere", "cylinder", "cube"] {
        let model = root().join("models").join(format!("{shape}.hcm"));
        let golden_dir = root().join("tests/golden").join(shape);
        let image = build_image(&model);
        let set = dataset::load(&golden_dir, &LoadOptions::default()).expect("golden captures load");
        let golden: serde_json::Value =
            serde_json::from_slice(&std::fs::read(golden_dir.join("logits.json")).unwrap()).unwrap();
        for (i, row) in set.rows.iter().enumerate() {
            let frames: Vec<u8> = set.pixels[i].concat();
            let want: Vec<i32> = serde_json::from_value(golden["logits"][&row.capture].clone()).unwrap();
            for args in [&[][..], &["portable"][..]] {
                let out = run_image(&image, &frames, args);
                let logits: Vec<i32> = field(&out, LOGITS).split(' ').map(|v| v.parse().unwrap()).collect();
                assert_eq!(logits, want, "{shape} {} {args:?}:\n{out}", row.capture);
                let argmax = (0..want.len()).fold(0, |b, c| if want[c] > want[b] { c } else { b });
                assert_eq!(field(&out, COUNT), argmax.to_string());
                assert_eq!(out.lines().filter(|l| l.starts_with("view ")).count(), 4, "one line per streamed view");
                let stack: usize = field(&out, STACK_PEAK).parse().unwrap();
                assert!(stack > 0 && stack < 64 * 1024, "stack {stack} bytes");
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 18);
}

#[test]
fn the_image_fails_cleanly_on_short_input() {
    let image = build_image(&root().join("models/sphere.hcm"));
    let mut child = Command::new(&image).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(&[7u8; 64 * 64 * 3 + 10]).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", String::from_utf8_lossy(&out.stdout));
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
    child.stdin.take().unwrap().write_all(&set.pixels[0].concat()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8(out.stdout).unwrap();
    let want: Vec<i32> = serde_json::from_value(golden["logits"][&set.rows[0].capture].clone()).unwrap();
    let logits: Vec<i32> = field(&stdout, LOGITS).split(' ').map(|v| v.parse().unwrap()).collect();
    assert_eq!(logits, want);
    assert!(!stdout.contains("# "), "events go to defmt, not to the text console");
    assert!(out.stderr.len() >= 3 && out.stderr.contains(&0), "rzCOBS frames end in 0: {:?}", out.stderr);
}
