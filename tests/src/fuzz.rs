//! The bodies of the fuzz targets in `fuzz/` (cargo-fuzz, nightly; see
//! fuzz/README.md). They live here so that `tests/tests/fuzz_corpora.rs`
//! replays every checked-in input (`fuzz/seeds/TARGET/`, and what a fuzzer
//! found, `fuzz/regressions/TARGET/`) on stable Rust in `cargo test`: a crash
//! found once stays fixed. Each body panics only when the code under test
//! misbehaves (a panic inside it, or two kernel sets that disagree).

use std::path::Path;
use std::sync::{LazyLock, Mutex};

use handcount::eval::inference;
use handcount_core::View;
use handcount_core::blob::Model;
use handcount_core::decide::{CostModel, Prior, decide};
use handcount_core::forward::{Arena, Kernels, Logits, MAX_CLASSES, MAX_VIEW_SIDE, Plan};
use handcount_firmware::{COUNT, Console, Failure, run};

/// A fuzz target's body: panics only on a bug.
pub type Body = fn(&[u8]);

/// The targets, by name (the file names in `fuzz/fuzz_targets/`).
pub const TARGETS: [(&str, Body); 3] =
    [("blob_forward", blob_forward), ("capture_reader", capture_reader), ("firmware_stream", firmware_stream)];

/// The core's arena is large (views and activations): one, taken in turn.
static ARENA: Mutex<Arena> = Mutex::new(Arena::new());

pub fn arena() -> std::sync::MutexGuard<'static, Arena> {
    ARENA.lock().unwrap_or_else(|e| e.into_inner())
}

/// Set a blob's length field to its length and its CRC to its bytes, so
/// that a mutated blob reaches the checks behind the CRC.
pub fn fix_up_blob(blob: &mut [u8]) {
    use handcount_core::blob::HEADER_LEN;
    if blob.len() < HEADER_LEN + 4 {
        return;
    }
    let body = blob.len() - 4;
    let len = blob.len() as u32;
    blob[8..12].copy_from_slice(&len.to_le_bytes());
    let crc = crc32fast::hash(&blob[..body]);
    blob[body..].copy_from_slice(&crc.to_le_bytes());
}

/// One capture of four copies of `view` through `plan`: once planned,
/// nothing can fail for size reasons.
fn infer(arena: &mut Arena, plan: &Plan, view: &[u8]) -> Logits {
    arena.clear();
    for v in View::ALL {
        arena.put_view(plan, v, view).expect("a parsed model takes views of its side");
    }
    arena.infer(plan).expect("a planned model runs")
}

/// Model blob, then a forward pass with every kernel set this CPU has.
///
/// Input: one flag byte (bit 0: fix up the length and CRC), the blob's
/// length (u32 little-endian), the blob, then bytes the four views are filled
/// from (repeated; zeros when none). A blob that parses must infer without
/// error or panic, the same logits from every kernel set, and a decision;
/// stored packed, it must parse and give the same logits again.
pub fn blob_forward(data: &[u8]) {
    let Some((&flags, rest)) = data.split_first() else { return };
    let Some((len, rest)) = rest.split_first_chunk::<4>() else { return };
    let len = (u32::from_le_bytes(*len) as usize).min(rest.len());
    let (blob, pixels) = rest.split_at(len);
    let mut blob = blob.to_vec();
    if flags & 1 != 0 {
        fix_up_blob(&mut blob);
    }
    let Ok(model) = Model::parse(&blob, MAX_VIEW_SIDE, MAX_CLASSES) else { return };
    let side = model.view_side;
    let view: Vec<u8> = if pixels.is_empty() {
        vec![0; side * side * 3]
    } else {
        pixels.iter().copied().cycle().take(side * side * 3).collect()
    };
    let mut arena = arena();
    let mut results = Vec::new();
    let packed = inference::packed_weights(&model).expect("a parsed model packs");
    for kernels in Kernels::available() {
        // A model that parses may still be one the executor cannot plan
        // (too many channels in all): refused, and then for every kernel set.
        let plan = match Plan::new(&model, kernels, &packed) {
            Ok(plan) => Box::new(plan),
            Err(e) => {
                results.push((kernels, Err(e)));
                continue;
            }
        };
        let logits = Ok(infer(&mut arena, &plan, &view));
        if let Ok(l) = &logits {
            assert_eq!(l.classes(), model.classes);
            let d = decide(l, &CostModel::default(), &Prior::UNIFORM);
            assert!((d.count as usize) < model.classes && (d.most_probable as usize) < model.classes);
        }
        results.push((kernels, logits));
    }
    if let [(_, first), rest @ ..] = &results[..] {
        for (kernels, other) in rest {
            assert_eq!(first, other, "portable kernels and {kernels:?} disagree");
        }
    }
    let stored_packed = inference::stored_packed(&model).expect("a parsed model packs");
    let packed_model = Model::parse(&stored_packed, MAX_VIEW_SIDE, MAX_CLASSES).expect("a packed blob parses");
    for (kernels, want) in results {
        let got = Plan::new(&packed_model, kernels, &[]).map(|plan| infer(&mut arena, &plan, &view));
        assert_eq!(got.map_err(|_| ()), want.map_err(|_| ()), "{kernels:?}: the blob stored packed differs");
    }
}

/// The capture reader's two parsers: `labels.csv` text and a view image.
///
/// Input: one flag byte (bit 0: counts not required; bits 1-2 pick the view
/// side 16, 32, 64 or 17), the CSV text's length (u16 little-endian), the
/// text, then the image file's bytes (PNG or JPEG).
pub fn capture_reader(data: &[u8]) {
    use handcount::dataset::{Zoom, decode_view_bytes, parse_labels, valid_capture_name};
    let Some((&flags, rest)) = data.split_first() else { return };
    let Some((len, rest)) = rest.split_first_chunk::<2>() else { return };
    let len = (u16::from_le_bytes(*len) as usize).min(rest.len());
    let (csv, image) = rest.split_at(len);
    if let Ok(rows) = parse_labels(csv, Path::new("labels.csv"), flags & 1 != 0) {
        for r in &rows {
            assert!(valid_capture_name(&r.capture), "{:?} accepted", r.capture);
        }
    }
    let size = [16, 32, 64, 17][(flags as usize >> 1) & 3];
    let zoom = Zoom::new([1.0, 1.15, 2.5, 4.0][(flags as usize >> 3) & 3]).expect("in range");
    if let Ok(rgb) = decode_view_bytes(image, Path::new("back.png"), size, zoom) {
        assert_eq!(rgb.len(), (size * size * 3) as usize);
    }
}

/// A console over memory: the input bytes in, the lines out.
pub struct MemoryConsole<'a> {
    pub input: &'a [u8],
    pub output: Vec<u8>,
}

impl Console for MemoryConsole<'_> {
    fn write(&mut self, bytes: &[u8]) {
        self.output.extend_from_slice(bytes);
    }
    fn read_exact(&mut self, buf: &mut [u8]) -> bool {
        if self.input.len() < buf.len() {
            self.input = &[];
            return false;
        }
        let (head, tail) = self.input.split_at(buf.len());
        buf.copy_from_slice(head);
        self.input = tail;
        true
    }
    fn at_end(&mut self) -> bool {
        self.input.is_empty()
    }
}

/// The shipped sphere blob re-headed for 16-pixel views (the network is the
/// same at any side; small views keep a fuzz execution short).
pub static FUZZ_BLOB: LazyLock<Vec<u8>> = LazyLock::new(|| {
    let mut blob = include_bytes!("../../models/sphere.hcm").to_vec();
    blob[12..14].copy_from_slice(&(FUZZ_SIDE as u16).to_le_bytes());
    fix_up_blob(&mut blob);
    blob
});

/// [`FUZZ_BLOB`] stored packed for the SIMD kernels (as the x86 firmware
/// image's build embeds it).
pub static FUZZ_BLOB_PACKED: LazyLock<Vec<u8>> = LazyLock::new(|| {
    let model = Model::parse(&FUZZ_BLOB, MAX_VIEW_SIDE, MAX_CLASSES).expect("the fuzz blob parses");
    inference::stored_packed(&model).expect("a parsed model packs")
});

/// The view side of [`FUZZ_BLOB`].
pub const FUZZ_SIDE: usize = 16;

/// Set a capture stream's header CRC to its header bytes and, where the
/// stream is long enough for the side its header names, the trailer's CRC to
/// its frames, so that mutations reach the checks and the inference behind
/// the CRCs.
pub fn fix_up_stream(stream: &mut [u8]) {
    use handcount_core::frames::{HEADER_LEN, TRAILER_LEN, field};
    if stream.len() < HEADER_LEN {
        return;
    }
    let crc = crc32fast::hash(&stream[..field::HEADER_CRC.start]);
    stream[field::HEADER_CRC].copy_from_slice(&crc.to_le_bytes());
    let side = u16::from_le_bytes([stream[field::SIDE.start], stream[field::SIDE.start + 1]]) as usize;
    let end = HEADER_LEN + 4 * side * side * 3;
    if stream.len() >= end + TRAILER_LEN {
        let crc = crc32fast::hash(&stream[HEADER_LEN..end]);
        let at = end + field::FRAMES_CRC.start;
        stream[at..at + 4].copy_from_slice(&crc.to_le_bytes());
    }
}

/// The firmware's input protocol over arbitrary bytes, with [`FUZZ_BLOB`]
/// embedded. Input: one flag byte (bit 0: [`fix_up_stream`]), then the
/// stream. It counts (a `count` line, no error) or refuses (a status 3, 5
/// or 6 and an `error:` line, no count); nothing else.
pub fn firmware_stream(data: &[u8]) {
    let Some((&flags, stream)) = data.split_first() else { return };
    let mut stream = stream.to_vec();
    if flags & 1 != 0 {
        fix_up_stream(&mut stream);
    }
    let mut c = MemoryConsole { input: &stream, output: Vec::new() };
    let mut chunk = [0u8; handcount_firmware::RECEIVE_CHUNK];
    let mut plan: Box<Plan> = Box::new(Plan::EMPTY);
    let setting = handcount_firmware::Setting { kernels: Kernels::best(), prior: Prior::UNIFORM };
    let result = run(&mut c, &FUZZ_BLOB_PACKED, &setting, &mut plan, &mut arena(), &mut chunk);
    let text = String::from_utf8(c.output.clone()).expect("the image writes text");
    let counted = text.lines().any(|l| l.starts_with(COUNT));
    match result {
        Ok(()) => assert!(counted, "ok without a count line:\n{text}"),
        Err(e) => {
            assert!(!counted, "{e:?} after a count line:\n{text}");
            assert!(matches!(e, Failure::ShortInput | Failure::Stream(_) | Failure::TrailingInput), "{e:?}");
            handcount_firmware::say_failure(&mut c, e);
            let text = String::from_utf8(c.output).expect("text");
            assert!(text.lines().any(|l| l.starts_with(handcount_firmware::ERROR)), "{e:?} without an error line");
        }
    }
}
