//! The board image on QEMU's MPS2 boards (`mps2-an386`: Cortex-M4F,
//! `mps2-an500`: Cortex-M7), built for `thumbv7em-none-eabihf` with each
//! shipped blob and run by `firmware/boards/qemu-run` as CI runs it: every
//! golden capture gives the golden logits bit for bit, with the portable
//! and the DSP (`SMLAD`) kernels (and the golden familiarity distance), and
//! every stream the x86 image refuses is
//! refused the same way, with the same exit status; and each image fits the
//! wrist module's flash (512 KiB) and RAM (128 KiB, the stack painted on
//! the board included).
//!
//! Needs the Arm target and `qemu-system-arm` (`scripts/setup-board.sh`,
//! which `.ci/run` runs); without either the tests fail and say which.

use handcount_firmware::{COUNT, ERROR, FAMILIARITY, STACK_PEAK};
use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "common/image.rs"]
mod image;
use image::{SHAPES, STACK_BUDGET, field, golden, logits, refusals, root};

const TARGET: &str = "thumbv7em-none-eabihf";
/// The board's flash and RAM budgets (firmware/README.md, "The board").
const FLASH_BUDGET: u64 = 512 * 1024;
const RAM_BUDGET: u64 = 128 * 1024;

/// Flash (vector table, code, read-only data, `.data`'s load image) and
/// static RAM (`.data`, `.bss`, `.uninit`) of a linked image, by `size -A`
/// (what scripts/board.sh reads).
fn footprint(image: &Path) -> (u64, u64) {
    let out = Command::new("size").args(["-A", "-d"]).arg(image).output().expect("binutils' size runs");
    let text = String::from_utf8_lossy(&out.stdout);
    let section = |name: &str| -> u64 {
        text.lines()
            .find_map(|l| {
                let mut w = l.split_whitespace();
                (w.next() == Some(name)).then(|| w.next().and_then(|n| n.parse().ok())).flatten()
            })
            .unwrap_or(0)
    };
    let flash = section(".vector_table") + section(".text") + section(".rodata") + section(".data");
    assert!(flash > 0, "no sections in {}:\n{text}", image.display());
    (flash, section(".data") + section(".bss") + section(".uninit"))
}
const BOARDS: [&str; 2] = ["an386", "an500"];

/// The Arm target and QEMU are there, or the test fails saying how to get them.
fn tools() {
    let installed = Command::new("rustup").args(["target", "list", "--installed"]).output();
    let has_target = installed.is_ok_and(|o| String::from_utf8_lossy(&o.stdout).lines().any(|l| l == TARGET));
    assert!(has_target, "the board test needs the Arm target: run scripts/setup-board.sh (rustup target add {TARGET})");
    let qemu = Command::new("qemu-system-arm").arg("--version").output();
    assert!(
        qemu.is_ok_and(|o| o.status.success()),
        "the board test needs qemu-system-arm: run scripts/setup-board.sh (apt-get install qemu-system-arm)"
    );
}

/// Build the board image for `board` with the blob of `shape` (one target
/// dir for all, each image copied out) and return its path.
fn board_image(board: &str, shape: &str) -> PathBuf {
    // The tests build into one target dir: one build and copy at a time.
    static BUILD: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = BUILD.lock().unwrap_or_else(|e| e.into_inner());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let target = dir.join("board");
    let model = root().join("models").join(format!("{shape}.hcm"));
    let status = Command::new(env!("CARGO"))
        .current_dir(root())
        .args(["build", "-q", "--locked", "--profile", "firmware", "--target", TARGET])
        .args(["-p", "handcount-firmware", "--features", "image,defmt"])
        .env("CARGO_TARGET_DIR", &target)
        .env("HANDCOUNT_FIRMWARE_MODEL", &model)
        .env("HANDCOUNT_BOARD", board)
        .status()
        .expect("cargo runs");
    assert!(status.success(), "building the {board} image with {}", model.display());
    let image = dir.join(format!("board-{board}-{shape}.elf"));
    std::fs::copy(target.join(TARGET).join("firmware/handcount-firmware"), &image).unwrap();
    image
}

/// `firmware/boards/qemu-run IMAGE ARGS...` on `board`, as CI runs it.
fn qemu_run<'a>(board: &str, image: &Path, args: impl IntoIterator<Item = &'a std::ffi::OsStr>) -> Command {
    let mut c = Command::new(root().join("firmware/boards/qemu-run"));
    c.arg(image).args(args).env("HANDCOUNT_BOARD", board);
    c
}

/// Run `image` on `board` with the capture stream `input` (written to a
/// file the board reads through semihosting) and `args`; its exit status,
/// standard output and defmt log.
fn run_board(board: &str, image: &Path, input: &[u8], args: &[&str]) -> (Option<i32>, String, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let (stream, log) = (dir.path().join("stream"), dir.path().join("defmt.log"));
    std::fs::write(&stream, input).unwrap();
    let out = qemu_run(board, image, [stream.as_os_str()].into_iter().chain(args.iter().map(|a| a.as_ref())))
        .env("HANDCOUNT_DEFMT_LOG", &log)
        .output()
        .expect("qemu-run starts");
    let text = String::from_utf8(out.stdout).unwrap() + &String::from_utf8_lossy(&out.stderr);
    (out.status.code(), text, std::fs::read(&log).unwrap_or_default())
}

#[test]
fn the_board_image_gives_the_golden_logits_on_both_boards_with_both_kernel_sets() {
    tools();
    let mut checked = 0;
    for board in BOARDS {
        for shape in SHAPES {
            let image = board_image(board, shape);
            let mut deepest = 0;
            for (capture, input, want) in golden(shape) {
                for kernels in ["portable", "dsp"] {
                    let (status, out, log) = run_board(board, &image, &input, &[kernels]);
                    assert_eq!(status, Some(0), "{board} {shape} {capture} {kernels}:\n{out}");
                    assert_eq!(logits(&out), want, "{board} {shape} {capture} {kernels}:\n{out}");
                    assert_eq!(field(&out, FAMILIARITY), image::familiarity(shape, &capture), "{out}");
                    assert_eq!(out.lines().filter(|l| l.starts_with("view ")).count(), 4, "{out}");
                    let stack: usize = field(&out, STACK_PEAK).parse().unwrap();
                    assert!(
                        stack > 1024 && stack <= STACK_BUDGET,
                        "stack {stack} bytes, over the {STACK_BUDGET} budget:\n{out}"
                    );
                    deepest = deepest.max(stack);
                    // defmt's frames on UART0: rzCOBS, each ending in 0.
                    assert!(log.len() >= 3 && log.contains(&0), "{board}: no defmt frames on the UART: {log:?}");
                }
                checked += 1;
            }
            // The wrist module's budgets (an STM32F4 / nRF52840 class part),
            // from the linked image and the stack painted on the board.
            let (flash, ram) = footprint(&image);
            let ram = ram + deepest as u64;
            assert!(flash <= FLASH_BUDGET, "{board} {shape}: flash {flash} bytes, over {FLASH_BUDGET}");
            assert!(ram <= RAM_BUDGET, "{board} {shape}: RAM {ram} bytes (static + stack), over {RAM_BUDGET}");
        }
    }
    assert_eq!(checked, 2 * 18, "every golden capture of every shipped blob, on both boards");
}

#[test]
fn the_board_image_refuses_what_the_x86_image_refuses() {
    tools();
    let board = "an386";
    let image = board_image(board, "sphere");
    let (status, plain, _) = run_board(board, &image, &golden("sphere")[3].1, &[]);
    assert_eq!(status, Some(0), "{plain}");
    let (status, out, _) = run_board(board, &image, &image::shuffled(), &["dsp"]);
    assert_eq!((status, logits(&out)), (Some(0), logits(&plain)), "views in another order count the same:\n{out}");
    for (what, input, code) in refusals() {
        let (status, out, _) = run_board(board, &image, &input, &[]);
        assert_eq!(status, Some(code), "{what}:\n{out}");
        assert!(out.contains(ERROR) && !out.contains(COUNT), "{what}:\n{out}");
        if code == 5 {
            assert!(field(&out, ERROR).contains("96 px"), "{out}");
        }
    }
    // The task's prior on the command line: the host core's decision.
    for (word, want) in image::prior_cases() {
        let (status, out, _) = run_board(board, &image, &golden("sphere")[3].1, &["dsp", word.as_str()]);
        assert!(status == Some(0) && out.contains(&want), "{word}: want\n{want}\nin\n{out}");
    }
    for (word, says) in image::BAD_PRIORS {
        let (status, out, _) = run_board(board, &image, &golden("sphere")[3].1, &[word]);
        assert_eq!(status, Some(8), "{word}:\n{out}");
        assert!(field(&out, ERROR).contains(says) && !out.contains(COUNT), "{word}:\n{out}");
    }
    // A command line the image cannot use, and a stream that is not there: 8.
    let (status, out, _) = run_board(board, &image, &[], &["avx2"]);
    assert_eq!(status, Some(8), "{out}");
    assert!(field(&out, ERROR).starts_with("usage: "), "{out}");
    let out = qemu_run(board, &image, ["/nonexistent/stream".as_ref()]).output().unwrap();
    assert_eq!(out.status.code(), Some(8));
    assert!(String::from_utf8_lossy(&out.stdout).contains("error: cannot open the capture stream"));
}

/// The DSP kernels give the portable kernels' bytes on Arm instructions:
/// pseudo-random convolutions of every shape the network uses and awkward
/// ones, and the `blob_forward` fuzz seeds' blobs inferred with both (the
/// fuzz target's comparison; the fuzzer itself runs on the host).
#[test]
fn the_dsp_kernels_agree_with_the_portable_ones_on_the_board() {
    tools();
    let seeds = root().join("fuzz/seeds/blob_forward");
    let mut inputs: Vec<PathBuf> = std::fs::read_dir(&seeds).unwrap().map(|e| e.unwrap().path()).collect();
    inputs.sort();
    for board in BOARDS {
        let image = board_image(board, "sphere");
        let args = [std::ffi::OsStr::new("kernels-agree")].into_iter().chain(inputs.iter().map(|p| p.as_os_str()));
        let out = qemu_run(board, &image, args).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(0), "{board}:\n{text}");
        let line = field(&text, "kernels agree: ");
        assert!(line.starts_with("512 convolutions, 2 of 3 fuzz inputs inferred"), "{board}: {line}");
    }
}
