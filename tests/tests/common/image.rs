//! What the tests of both firmware images share (included by
//! `#[path = "common/image.rs"] mod image;`): the capture stream as
//! `handcount frames` writes it, the lines the images print, the shipped
//! models with their golden captures, and the streams every image must
//! refuse.
#![allow(dead_code)] // each file uses some of them

use handcount::dataset::{self, LoadOptions};
use handcount_core::View;
use handcount_core::frames::{FramesCrc, Header};
use std::path::PathBuf;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The inference's stack budget on every image (firmware/README.md): 16 KiB.
pub const STACK_BUDGET: usize = 16 * 1024;

/// The shipped models, each with its golden captures' directory.
pub const SHAPES: [&str; 3] = ["sphere", "cylinder", "cube"];

/// The capture stream of `views` (in `View::ALL` order), sent in `order`,
/// as `handcount frames` writes it.
pub fn stream(views: &[Vec<u8>; 4], side: u16, order: [View; 4]) -> Vec<u8> {
    let header = Header { side, order };
    let mut bytes = header.emit().to_vec();
    let mut crc = FramesCrc::default();
    for v in order {
        crc.update(&views[v.index()]);
        bytes.extend(&views[v.index()]);
    }
    bytes.extend(crc.trailer());
    bytes
}

/// The rest of the line that starts with `prefix`.
pub fn field<'a>(out: &'a str, prefix: &str) -> &'a str {
    out.lines().find_map(|l| l.strip_prefix(prefix)).unwrap_or_else(|| panic!("no {prefix:?} line in {out}"))
}

/// The logits line's values.
pub fn logits(out: &str) -> Vec<i32> {
    field(out, handcount_firmware::LOGITS).split(' ').map(|v| v.parse().unwrap()).collect()
}

/// A shipped model's golden captures: (capture name, its stream, the host's
/// logits for it).
pub fn golden(shape: &str) -> Vec<(String, Vec<u8>, Vec<i32>)> {
    let dir = root().join("tests/golden").join(shape);
    let set = dataset::load(&dir, &LoadOptions::default()).expect("golden captures load");
    let logits: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("logits.json")).unwrap()).unwrap();
    set.rows
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let want = serde_json::from_value(logits["logits"][&row.capture].clone()).unwrap();
            (row.capture.clone(), stream(&set.pixels[i], 64, View::ALL), want)
        })
        .collect()
}

/// Streams every image refuses, with the exit status it must give, for the
/// sphere model's golden capture c000003: frames of another size (5),
/// malformed streams (6) and short ones (3).
pub fn refusals() -> Vec<(&'static str, Vec<u8>, i32)> {
    let dir = root().join("tests/golden/sphere");
    let set = dataset::load(&dir, &LoadOptions::default()).unwrap();
    let views = &set.pixels[3];
    let good = stream(views, 64, View::ALL);
    let big = dataset::load(&dir, &LoadOptions { size: 96, ..LoadOptions::default() }).unwrap();
    let mut flipped = good.clone();
    flipped[16 + 1000] ^= 1;
    let mut trailing = good.clone();
    trailing.push(0);
    vec![
        ("frames of 96 px for a 64 px model", stream(&big.pixels[3], 96, View::ALL), 5),
        ("a corrupted frame", flipped, 6),
        ("a byte after the trailer", trailing, 6),
        ("bare frames, no header", views.concat(), 6),
        ("no trailer", good[..good.len() - 8].to_vec(), 3),
        ("half a frame", good[..16 + 64 * 64 * 3 / 2].to_vec(), 3),
        ("nothing", vec![], 3),
    ]
}

/// The sphere model's golden capture c000003 with its views sent in another
/// order (and the header saying so): counted as the plain stream is.
pub fn shuffled() -> Vec<u8> {
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    stream(&set.pixels[3], 64, [View::Right, View::Left, View::Back, View::Front])
}

/// The `prior=` words every image takes, each with the two result lines
/// (`decide::Report`) the host's core gives under it for the sphere model's
/// golden capture c000003 (two balls): uniform, the paper's bin for spheres
/// (the weights `handcount count --prior paper` prints: p = 0.984 -> 0.994),
/// and a cell that always holds three or more (the count becomes 3).
pub fn prior_cases() -> Vec<(String, String)> {
    use handcount::eval::{inference, prior};
    use handcount_core::decide::{CostModel, Report, decide};
    let bytes = std::fs::read(root().join("models/sphere.hcm")).unwrap();
    let model = inference::parse(&bytes).unwrap();
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let logits = inference::core_run(&model, &set, &[3], handcount_core::forward::Kernels::Portable).unwrap();
    let paper = prior::for_blob(&handcount::sim::CountSpec::Paper, &model, None).unwrap();
    let words =
        ["prior=uniform".to_string(), format!("prior={}", prior::weights_text(&paper)), "prior=0,0,0,1,1,1".into()];
    let costs = CostModel::default();
    let cases: Vec<(String, String)> = words
        .into_iter()
        .map(|w| {
            let p = handcount_core::decide::Prior::parse(&w["prior=".len()..]).unwrap();
            let d = decide(&logits[0], &costs, &p);
            (w, Report { decision: &d, costs: &costs }.to_string())
        })
        .collect();
    // The priors change the decision, or the test would not tell them apart.
    assert!(cases[0].1 != cases[1].1 && cases[0].1 != cases[2].1 && cases[2].1.starts_with("count 3"), "{cases:?}");
    cases
}

/// `prior=` words every image refuses before it counts (exit status 8),
/// each with a word its `error:` line holds.
pub const BAD_PRIORS: [(&str, &str); 4] = [
    ("prior=1,2", "the prior has 2 weights"),
    ("prior=0.5,x", "whole-number weight per count"),
    ("prior=0,0,0,0,0,0", "at least one weight"),
    ("prior=2000000,1,1,1,1,1", "from 0 to 1e6"),
];

/// The familiarity line (after its prefix) the images print for a shipped
/// model's golden capture: the reference's distance and the blob's
/// threshold, from `logits.json` (`handcount verify --write-logits`).
pub fn familiarity(shape: &str, capture: &str) -> String {
    let path = root().join("tests/golden").join(shape).join("logits.json");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let f = &json["familiarity"];
    format!("{} {}", f["distance"][capture], f["threshold"])
}
