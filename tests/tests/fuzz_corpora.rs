//! Every checked-in fuzz input replays through its target's body on stable
//! Rust: the seeds (`fuzz/seeds/TARGET/`, from the shipped models and golden
//! captures) and whatever a fuzzer once found (`fuzz/regressions/TARGET/`).
//! A panic here is a bug the fuzzer found, or a regression of one.

use handcount_tests::fuzz::TARGETS;
use std::path::Path;

fn inputs(target: &str) -> Vec<(String, Vec<u8>)> {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut out = Vec::new();
    for kind in ["seeds", "regressions"] {
        let dir = fuzz.join(kind).join(target);
        if dir.is_dir() {
            out.extend(
                handcount_tests::tree_bytes(&dir).into_iter().map(|(name, bytes)| (format!("{kind}/{name}"), bytes)),
            );
        }
    }
    out
}

#[test]
fn every_checked_in_fuzz_input_replays_without_a_failure() {
    for (target, body) in TARGETS {
        let inputs = inputs(target);
        assert!(inputs.len() >= 2, "{target}: seeds missing from fuzz/seeds/{target}");
        for (name, bytes) in inputs {
            let outcome = std::panic::catch_unwind(|| body(&bytes));
            assert!(outcome.is_ok(), "{target}: {name} fails (replay: cargo fuzz run {target} fuzz/{name})");
        }
    }
}

/// The seeds reach the checks behind the parsers: the blob seed parses and
/// infers, the stream seed counts, the reader seed's labels and view decode.
#[test]
fn the_seeds_go_past_the_parsers() {
    use handcount_firmware::COUNT;
    use handcount_tests::fuzz::{FUZZ_BLOB, MemoryConsole};
    let stream = inputs("firmware_stream").into_iter().find(|(n, _)| n.ends_with("c000003-16px")).expect("seed").1;
    assert_eq!(stream[0], 1, "the seed asks for the CRC fix-up");
    // The image's protocol on a stream, with the fuzz target's blob: its lines.
    let count = |stream: &[u8]| {
        let mut c = MemoryConsole { input: stream, output: Vec::new() };
        let mut chunk = [0u8; handcount_firmware::RECEIVE_CHUNK];
        let setting = handcount_firmware::Setting {
            kernels: handcount_core::forward::Kernels::Portable,
            prior: handcount_core::decide::Prior::UNIFORM,
        };
        let mut plan = Box::new(handcount_core::forward::Plan::EMPTY);
        let arena = &mut handcount_tests::fuzz::arena();
        handcount_firmware::run(&mut c, &FUZZ_BLOB, &setting, &mut plan, arena, &mut chunk)
            .map(|()| String::from_utf8(c.output).unwrap())
    };
    let lines = count(&stream[1..]).expect("the seed stream counts");
    assert!(lines.lines().any(|l| l.starts_with(COUNT)));
    // With the fix-up, a stream whose pixels the fuzzer changed still passes
    // its CRCs and reaches the inference.
    let mut mutated = stream[1..].to_vec();
    mutated[100] ^= 0xff;
    handcount_tests::fuzz::fix_up_stream(&mut mutated);
    assert!(count(&mutated).expect("a fixed-up stream counts").lines().any(|l| l.starts_with(COUNT)));

    // Both blob seeds parse: the shipped network's and one with the spatial
    // head (a tiny trained one at 16 px), so mutations reach the flatten too.
    for seed in ["sphere-16px", "spatial-16px"] {
        let blob = inputs("blob_forward").into_iter().find(|(n, _)| n.ends_with(seed)).expect("seed").1;
        let len = u32::from_le_bytes(blob[1..5].try_into().unwrap()) as usize;
        let model = handcount_core::blob::Model::parse(&blob[5..5 + len], 64, 16).expect("the seed parses");
        let kinds: Vec<_> = (0..model.layers).filter_map(|i| model.layer(i)).map(|l| l.kind).collect();
        assert_eq!(kinds.contains(&handcount_core::blob::LayerKind::Flatten), seed == "spatial-16px");
    }
}
