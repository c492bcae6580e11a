//! The `handcount` binary as a user runs it.

use std::path::Path;
use std::process::{Command, Output};

fn handcount(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_handcount")).args(args).output().expect("runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn files(dir: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(dir).unwrap().to_owned(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn simulate_twice_is_byte_identical_and_reports_occlusion() {
    let t = tempfile::tempdir().unwrap();
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    for (dir, threads) in [(&a, "1"), (&b, "2")] {
        let o = handcount(&[
            "simulate",
            "--shape",
            "cylinder",
            "--n",
            "8",
            "--seed",
            "7",
            "--out",
            dir.to_str().unwrap(),
            "--threads",
            threads,
            "--stats",
        ]);
        assert!(o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("wrote 8 cylinder captures"), "{}", text(&o));
        assert!(text(&o).contains("occlusion:"), "{}", text(&o));
    }
    assert!(files(&a) == files(&b));
    // Writing over an existing dataset needs --force.
    let o = handcount(&["simulate", "--n", "2", "--out", a.to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("--force"), "{}", text(&o));
}

#[test]
fn preview_writes_a_contact_sheet() {
    let t = tempfile::tempdir().unwrap();
    let data = t.path().join("d");
    assert!(handcount(&["simulate", "--n", "4", "--out", data.to_str().unwrap()]).status.success());
    let sheet = t.path().join("sheet.png");
    let o = handcount(&["preview", data.to_str().unwrap(), "--out", sheet.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let img = image::open(&sheet).unwrap();
    assert!(img.width() > 100 && img.height() > 100);
    let o = handcount(&["check", data.to_str().unwrap()]);
    assert!(o.status.success() && text(&o).contains("loaded 4 captures"), "{}", text(&o));
    std::fs::remove_file(data.join("c000002/back.png")).unwrap();
    let o = handcount(&["check", data.to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("c000002") && text(&o).contains("back"), "{}", text(&o));
    let o = handcount(&["check", data.to_str().unwrap(), "--skip-bad"]);
    assert!(o.status.success() && text(&o).contains("skipped 1 bad captures"), "{}", text(&o));
}

#[test]
fn bad_arguments_and_bad_data_give_clear_errors() {
    let o = handcount(&["simulate", "--counts", "1,x", "--out", "/tmp/never"]);
    assert!(!o.status.success() && text(&o).contains("comma-separated weights"), "{}", text(&o));
    let t = tempfile::tempdir().unwrap();
    let o = handcount(&["preview", t.path().to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("labels.csv"), "{}", text(&o));
    let o = handcount(&["--help"]);
    assert!(o.status.success() && text(&o).contains("simulate") && text(&o).contains("preview"));
    // A damaged blob: the core's refusal in words, not a Debug dump.
    let mut blob = std::fs::read(workspace("models/sphere.hcm")).unwrap();
    let at = blob.len() / 2;
    blob[at] ^= 0x40;
    let damaged = t.path().join("damaged.hcm");
    std::fs::write(&damaged, &blob).unwrap();
    let capture = workspace("tests/golden/sphere/c000003");
    let o = handcount(&["count", "--model", damaged.to_str().unwrap(), &capture]);
    assert!(!o.status.success() && text(&o).contains("CRC does not match"), "{}", text(&o));
    assert!(!text(&o).contains("BadCrc") && !text(&o).contains("panicked"), "{}", text(&o));
}

/// A model file carries its network settings: `eval` and `export` take one
/// with no `train.json` beside it.
#[test]
fn a_model_file_alone_is_enough_to_evaluate_and_export() {
    let t = tempfile::tempdir().unwrap();
    let alone = t.path().join("model.bpk");
    std::fs::copy(workspace("models/sphere/model.bpk"), &alone).unwrap();
    let golden = workspace("tests/golden/sphere");
    let o = handcount(&["eval", "--model", alone.to_str().unwrap(), "--data", &golden]);
    assert!(o.status.success() && text(&o).contains("overall accuracy"), "{}", text(&o));
    let blob = t.path().join("m.hcm");
    let args = ["export", "--model", alone.to_str().unwrap(), "--calibration", &golden, "--captures", "6"];
    let o = handcount(&[&args[..], &["--out", blob.to_str().unwrap()]].concat());
    assert!(o.status.success() && blob.is_file(), "{}", text(&o));
    // An existing blob is kept unless --force; a strength outside 0..=1 is refused.
    let before = std::fs::read(&blob).unwrap();
    let o = handcount(&[&args[..], &["--out", blob.to_str().unwrap()]].concat());
    assert!(!o.status.success() && text(&o).contains("use --force"), "{}", text(&o));
    assert_eq!(std::fs::read(&blob).unwrap(), before);
    let o = handcount(&[&args[..], &["--out", blob.to_str().unwrap(), "--force"]].concat());
    assert!(o.status.success(), "{}", text(&o));
    for bad in ["NaN", "2", "1.5"] {
        let o = handcount(&[&args[..], &["--out", blob.to_str().unwrap(), "--force", "--equalize", bad]].concat());
        assert!(!o.status.success() && text(&o).contains("--equalize"), "{bad}: {}", text(&o));
    }
    for bad in ["NaN", "0.5", "-0.1"] {
        let share = format!("--unfamiliar-share={bad}");
        let o = handcount(&[&args[..], &["--out", blob.to_str().unwrap(), "--force", &share]].concat());
        assert!(!o.status.success() && text(&o).contains("--unfamiliar-share"), "{bad}: {}", text(&o));
    }
    for bad in ["0", "21", "x"] {
        let folds = format!("--familiarity-folds={bad}");
        let o = handcount(&[&args[..], &["--out", blob.to_str().unwrap(), "--force", &folds]].concat());
        assert!(!o.status.success() && text(&o).contains("--familiarity-folds"), "{bad}: {}", text(&o));
    }
    // Out of fold, the threshold is taken on distances from statistics the
    // capture did not shape: never below the in-sample one on these captures.
    let threshold = |folds: &str| {
        let o = handcount(
            &[&args[..], &["--out", blob.to_str().unwrap(), "--force", "--familiarity-folds", folds]].concat(),
        );
        assert!(o.status.success(), "{}", text(&o));
        handcount::quantize::blob::from_blob(&std::fs::read(&blob).unwrap()).unwrap().familiarity.unwrap().threshold
    };
    assert!(threshold("4") >= threshold("1"));
    // The familiarity statistics on another labelled set: the same int8
    // network (its logits), other statistics; the set must be labelled.
    let other = t.path().join("other");
    let o = handcount(&["simulate", "--shape", "sphere", "--n", "12", "--seed", "5", "--out", other.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let measured = t.path().join("measured.hcm");
    let with = ["--out", measured.to_str().unwrap(), "--familiarity-data", other.to_str().unwrap()];
    let o = handcount(&[&args[..], &with].concat());
    assert!(o.status.success() && text(&o).contains(other.to_str().unwrap()), "{}", text(&o));
    let (a, b) = (std::fs::read(&blob).unwrap(), std::fs::read(&measured).unwrap());
    let (a, b) = (
        handcount_core::blob::Model::parse(&a, 64, 8).unwrap(),
        handcount_core::blob::Model::parse(&b, 64, 8).unwrap(),
    );
    assert_ne!(a.statistics(), b.statistics());
    let golden_capture = workspace("tests/golden/sphere/c000003");
    let logits = |m: &Path| {
        let o = handcount(&["count", "--model", m.to_str().unwrap(), &golden_capture]);
        text(&o).lines().filter(|l| l.starts_with("logits")).map(str::to_owned).collect::<Vec<_>>()
    };
    assert_eq!(logits(&blob), logits(&measured));
    std::fs::remove_file(other.join("labels.csv")).unwrap();
    let o = handcount(
        &[&args[..], &["--out", measured.to_str().unwrap(), "--force", "--familiarity-data", other.to_str().unwrap()]]
            .concat(),
    );
    assert!(!o.status.success(), "{}", text(&o));
}

/// Fine-tuning a shipped model on recorded captures takes the network's shape
/// from the model (the cylinder's encoder is deeper than the default): the
/// README's command works as written; a shape given that differs is refused.
#[test]
fn a_run_from_a_shipped_model_takes_its_network_shape() {
    let t = tempfile::tempdir().unwrap();
    let (data, run) = (t.path().join("d"), t.path().join("run"));
    let o =
        handcount(&["simulate", "--shape", "cylinder", "--n", "20", "--seed", "3", "--out", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let init = workspace("models/cylinder/model.bpk");
    let args = ["train", "--data", data.to_str().unwrap(), "--init", &init, "--batch", "8"];
    let epochs = ["--contrastive-epochs", "1", "--classifier-epochs", "1"];
    let o = handcount(&[&args[..], &epochs, &["--out", run.to_str().unwrap()]].concat());
    assert!(o.status.success(), "{}", text(&o));
    let trained: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("train.json")).unwrap()).unwrap();
    let shipped: serde_json::Value =
        serde_json::from_slice(&std::fs::read(workspace("models/cylinder/train.json")).unwrap()).unwrap();
    // The shipped run stores its network as flat options (written before
    // `net` was nested); the new run stores the same network under `net`.
    assert_eq!(trained["config"]["net"]["extra_blocks"], shipped["config"]["depth"]);
    assert_eq!(trained["config"]["net"]["widths"], shipped["config"]["widths"]);
    let other = t.path().join("other");
    let o = handcount(&[&args[..], &epochs, &["--depth", "0,0,2", "--out", other.to_str().unwrap()]].concat());
    assert!(!o.status.success() && text(&o).contains("--depth"), "{}", text(&o));
}

#[test]
fn a_run_from_any_model_takes_its_whole_shape() {
    // A model of another view side, count range, head and Fourier weight:
    // a run from it with none of those options given trains that shape.
    let t = tempfile::tempdir().unwrap();
    let (data, first, second) = (t.path().join("d"), t.path().join("first"), t.path().join("second"));
    let d = data.to_str().unwrap();
    let o = handcount(&["simulate", "--n", "16", "--size", "16", "--max", "2", "--counts", "balanced", "--out", d]);
    assert!(o.status.success(), "{}", text(&o));
    let short = ["--contrastive-epochs", "1", "--classifier-epochs", "1", "--batch", "8"];
    let shape = ["--size", "16", "--max", "2", "--pooling", "spatial", "--fourier-weight", "0.25"];
    let o = handcount(&[&["train", "--data", d, "--out", first.to_str().unwrap()][..], &short, &shape].concat());
    assert!(o.status.success(), "{}", text(&o));
    let init = first.join("model.bpk");
    let from = ["train", "--data", d, "--init", init.to_str().unwrap()];
    let o = handcount(&[&from[..], &short, &["--out", second.to_str().unwrap()]].concat());
    assert!(o.status.success(), "{}", text(&o));
    let config = |run: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(run.join("train.json")).unwrap()).unwrap()["config"]
            .clone()
    };
    let (a, b) = (config(&first)["net"].clone(), config(&second)["net"].clone());
    assert_eq!(a, b, "the whole network");
    assert_eq!((&b["view_size"], &b["classes"]), (&serde_json::json!(16), &serde_json::json!(3)));
    assert_eq!((&b["spatial_channels"], &b["fourier_weight"]), (&serde_json::json!(8), &serde_json::json!(0.25)));
}

#[test]
fn train_then_eval_writes_a_model_curves_and_a_report() {
    let t = tempfile::tempdir().unwrap();
    let (data, run) = (t.path().join("d"), t.path().join("run"));
    let o = handcount(&[
        "simulate",
        "--n",
        "24",
        "--size",
        "16",
        "--max",
        "2",
        "--counts",
        "balanced",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = handcount(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--size",
        "16",
        "--max",
        "2",
        "--contrastive-epochs",
        "1",
        "--classifier-epochs",
        "1",
        "--batch",
        "8",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    for f in ["model.bpk", "train.json", "curves.png", "checkpoint.bin"] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let (report, confusion) = (t.path().join("r.json"), t.path().join("c.png"));
    let o = handcount(&[
        "eval",
        "--model",
        run.join("model.bpk").to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--confusion",
        confusion.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("overall accuracy"), "{}", text(&o));
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let acc = json["accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&acc) && json["rmse"].as_f64().is_some());
    assert_eq!(json["captures"], 24);
    assert!(image::open(&confusion).is_ok());

    // --held-out scores only the run's 1-in-10 held-out split (24 -> 2 captures).
    let o = handcount(&[
        "eval",
        "--model",
        run.join("model.bpk").to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--held-out",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(json["captures"], 2);
    assert_eq!(json["held_out_only"], true);
}

/// A file of the workspace (shipped models, golden captures).
fn workspace(path: &str) -> String {
    format!("{}/../{path}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn unsafe_or_out_of_range_options_are_refused_with_the_option_named() {
    let (model, capture) = (workspace("models/sphere.hcm"), workspace("tests/golden/sphere/c000003"));
    // Costs that would switch the look-again check or the over-count weight off.
    for (flag, value) in [
        ("--min-confidence", "nan"),
        ("--min-confidence", "0"),
        ("--min-confidence", "-1"),
        ("--min-confidence", "1.5"),
        ("--over-cost", "nan"),
        ("--over-cost", "inf"),
        ("--over-cost", "0"),
        ("--over-cost", "-1"),
    ] {
        let o = handcount(&["count", "--model", &model, &capture, &format!("{flag}={value}")]);
        assert!(!o.status.success() && text(&o).contains(flag), "{flag} {value}: {}", text(&o));
        assert!(o.stdout.is_empty(), "{flag} {value} counted: {}", text(&o));
    }
    let o = handcount(&["count", "--model", &model, &capture, "--min-confidence", "0.5", "--over-cost", "2"]);
    assert!(o.status.success() && text(&o).contains("decision:"), "{}", text(&o));

    // Numeric options that used to panic, abort or train to NaN.
    let t = tempfile::tempdir().unwrap();
    let run = t.path().join("run");
    let run = run.to_str().unwrap();
    let train = |extra: &[&str]| {
        let mut args = vec!["train", "--simulate", "sphere", "--captures-per-epoch", "64", "--out", run];
        args.extend(extra);
        handcount(&args)
    };
    for (extra, says) in [
        (&["--batch", "0"][..], "--batch 0"),
        (&["--size", "0"], "--size 0"),
        (&["--lr", "nan"], "--lr NaN"),
        (&["--temperature", "0"], "--temperature 0"),
        (&["--max", "40"], "--max 40"),
        (&["--widths", "16,24,48"], "--widths takes four numbers"),
        (&["--widths", "16,24,48,0"], "--widths [16, 24, 48, 0]"),
        (&["--widths", "16,24,48,4096"], "--widths [16, 24, 48, 4096]"),
    ] {
        let o = train(extra);
        assert!(!o.status.success() && text(&o).contains(says), "{extra:?}: {}", text(&o));
        assert!(!text(&o).contains("panicked"), "{extra:?}: {}", text(&o));
    }
    if !cfg!(feature = "ndarray") {
        let o = train(&["--backend", "ndarray"]);
        assert!(!o.status.success() && text(&o).contains("--features ndarray"), "{}", text(&o));
        assert!(!text(&o).contains("panicked"), "{}", text(&o));
    }
    assert!(!Path::new(run).join("checkpoint.bin").exists(), "nothing trained");
    for cmd in ["check", "frames"] {
        let o = handcount(&[cmd, &capture, "--size", "100000"]);
        assert!(!o.status.success() && text(&o).contains("100000"), "{cmd}: {}", text(&o));
    }

    // More count weights than counts.
    let o = handcount(&["simulate", "--max", "2", "--counts", "1,1,1,1", "--out", run]);
    assert!(!o.status.success() && text(&o).contains("--counts gives 4 weights"), "{}", text(&o));
    assert!(!Path::new(run).exists(), "nothing written");
    // More objects than the simulated hand holds: refused before anything is written.
    for (shape, max) in [("cube", "8"), ("cylinder", "13"), ("sphere", "16")] {
        let o = handcount(&["simulate", "--shape", shape, "--max", max, "--counts", "balanced", "--out", run]);
        assert!(!o.status.success() && text(&o).contains(&format!("--max {max} is out of range")), "{}", text(&o));
        assert!(!Path::new(run).exists(), "nothing written");
    }
    let o = handcount(&["train", "--simulate", "cube", "--captures-per-epoch", "64", "--max", "9", "--out", run]);
    assert!(!o.status.success() && text(&o).contains("at most 7 cubes"), "{}", text(&o));

    // A dataset of no captures is not a pass.
    let empty = t.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("labels.csv"), b"capture,count\n").unwrap();
    for cmd in ["eval", "verify"] {
        let o = handcount(&[cmd, "--model", &model, "--data", empty.to_str().unwrap()]);
        assert!(!o.status.success() && text(&o).contains("no captures"), "{cmd}: {}", text(&o));
    }
}

#[test]
fn a_closed_pipe_ends_the_command_quietly() {
    // `true` exits at once, so the count is written into a pipe with no reader.
    let script = format!(
        "'{}' count --model '{}' '{}' | true",
        env!("CARGO_BIN_EXE_handcount"),
        workspace("models/sphere.hcm"),
        workspace("tests/golden/sphere/c000003")
    );
    let o = Command::new("sh").arg("-c").arg(&script).output().expect("runs");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{err}");
}

#[test]
fn nothing_is_overwritten_unless_asked_and_force_leaves_a_consistent_folder() {
    let t = tempfile::tempdir().unwrap();
    let sim = |dir: &Path, n: &str, extra: &[&str]| {
        let mut args = vec!["simulate", "--n", n, "--size", "16", "--out", dir.to_str().unwrap()];
        args.extend(extra);
        handcount(&args)
    };
    // A folder holding someone's files is never written into, --force or not.
    let theirs = t.path().join("theirs");
    std::fs::create_dir_all(&theirs).unwrap();
    std::fs::write(theirs.join("notes.txt"), b"keep me").unwrap();
    for extra in [&[][..], &["--force"][..]] {
        let o = sim(&theirs, "4", extra);
        assert!(!o.status.success() && text(&o).contains("notes.txt"), "{extra:?}: {}", text(&o));
    }
    assert_eq!(files(&theirs).len(), 1);

    // A simulated dataset is replaced only with --force, and then wholly.
    let data = t.path().join("data");
    assert!(sim(&data, "6", &[]).status.success());
    let o = sim(&data, "3", &[]);
    assert!(!o.status.success() && text(&o).contains("--force"), "{}", text(&o));
    let o = sim(&data, "3", &["--force"]);
    assert!(o.status.success(), "{}", text(&o));
    let captures = std::fs::read_dir(&data).unwrap().filter(|e| e.as_ref().unwrap().path().is_dir()).count();
    assert_eq!(captures, 3, "no stale captures beside the new labels.csv");
    let o = handcount(&["check", data.to_str().unwrap(), "--size", "16"]);
    assert!(o.status.success() && !text(&o).contains("ignored"), "{}", text(&o));

    // A training run is not started over in place without --force.
    let run = t.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("checkpoint.bin"), b"an earlier run").unwrap();
    let o = handcount(&["train", "--data", data.to_str().unwrap(), "--out", run.to_str().unwrap(), "--size", "16"]);
    assert!(!o.status.success() && text(&o).contains("--resume") && text(&o).contains("--force"), "{}", text(&o));
    assert_eq!(std::fs::read(run.join("checkpoint.bin")).unwrap(), b"an earlier run");
}

#[test]
fn bench_times_every_kernel_set_this_cpu_runs_and_refuses_others() {
    let model = workspace("models/sphere.hcm");
    let t = tempfile::tempdir().unwrap();
    let report = t.path().join("bench.json");
    let o = handcount(&["bench", "--model", &model, "--runs", "3", "--layers", "--report", report.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let out = text(&o);
    assert!(out.contains("51.02 M multiply-accumulates"), "{out}");
    // The blob stored packed, as the x86 firmware image embeds it: the same network.
    let o = handcount(&["bench", "--model", &model, "--runs", "2", "--kernels", "portable", "--stored-packed"]);
    let bytes = std::fs::read(&model).unwrap();
    let parsed = handcount_core::blob::Model::parse(&bytes, 64, 8).unwrap();
    let packed = format!("(stored packed: {} bytes)", handcount_core::blob::packed_blob_len(&parsed));
    assert!(o.status.success() && text(&o).contains(&packed), "{}", text(&o));
    assert!(text(&o).contains("51.02 M multiply-accumulates"), "{}", text(&o));
    assert!(out.lines().any(|l| l.starts_with("portable ")), "{out}");
    assert!(out.contains("per step (median)") && out.contains("conv + shortcut"), "{out}");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let timings = json["timings"].as_array().unwrap();
    assert_eq!(timings[0]["kernels"], "portable");
    assert!(
        timings.iter().all(|t| t["median_us"].as_f64().unwrap() > 0.0 && t["steps_us"].as_array().unwrap().len() == 18)
    );
    let o = handcount(&["bench", "--model", &model, "--kernels", "sse9"]);
    assert!(!o.status.success() && text(&o).contains("unknown kernel set"), "{}", text(&o));
    let o = handcount(&["bench", "--model", &model, "--runs", "0"]);
    assert!(!o.status.success(), "{}", text(&o));
}

#[test]
fn export_onnx_writes_a_graph_and_keeps_an_existing_file() {
    let model = workspace("models/cube.hcm");
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("cube.onnx");
    let o = handcount(&["export-onnx", "--model", &model, "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let first = std::fs::read(&out).unwrap();
    assert!(first.len() > 150_000, "{} bytes", first.len());
    std::fs::write(&out, b"mine").unwrap();
    let o = handcount(&["export-onnx", "--model", &model, "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("--force"), "{}", text(&o));
    assert_eq!(std::fs::read(&out).unwrap(), b"mine");
    let o = handcount(&["export-onnx", "--model", &model, "--out", out.to_str().unwrap(), "--force"]);
    assert!(o.status.success());
    assert_eq!(std::fs::read(&out).unwrap(), first, "the same blob exports the same bytes");
}

/// The count prior is the task's, given at run time: `count --prior` weighs
/// the blob's own scores and prints the weights the images take; a prior
/// that does not fit is refused; a blob whose scores already carry a prior
/// (one made before blobs recorded it) still counts, says so, and refuses
/// another prior.
#[test]
fn count_takes_the_tasks_prior_and_an_older_blob_says_it_cannot() {
    let model = workspace("models/sphere.hcm");
    let capture = workspace("tests/golden/sphere/c000003");
    let count = |model: &str, extra: &[&str]| handcount(&[&["count", "--model", model, &capture][..], extra].concat());
    let line = |o: &Output, prefix: &str| {
        text(o).lines().find_map(|l| l.strip_prefix(prefix).map(str::to_string)).unwrap_or_default()
    };
    let uniform = count(&model, &[]);
    assert!(uniform.status.success() && line(&uniform, "prior ") == "uniform (balanced)", "{}", text(&uniform));
    let four = count(&model, &["--prior", "0,0,0,1,1,1"]);
    assert!(four.status.success() && line(&four, "prior ") == "0,0,0,1,1,1 (0,0,0,1,1,1)", "{}", text(&four));
    assert!(
        line(&four, "count ").starts_with('3'),
        "two balls, in a cell that always holds three or more: {}",
        text(&four)
    );
    assert_ne!(line(&four, "probabilities "), line(&uniform, "probabilities "));
    // Weights that are not whole numbers are scaled to whole ones, the largest 1e6 (what the images take).
    let paper = count(&model, &["--prior", "paper"]);
    assert!(paper.status.success() && line(&paper, "prior ").ends_with("(paper)"), "{}", text(&paper));
    assert!(line(&paper, "prior ").split(' ').next().unwrap().split(',').any(|w| w == "1000000"), "{}", text(&paper));
    for (bad, says) in [("1,2", "the prior has 2 weights"), ("0,0,0,0,0,0", "not all zero")] {
        let o = count(&model, &["--prior", bad]);
        assert!(!o.status.success() && text(&o).contains(says), "{bad}: {}", text(&o));
    }
    // A blob made before byte 25 said what its scores carry.
    let t = tempfile::tempdir().unwrap();
    let mut blob = std::fs::read(&model).unwrap();
    blob[handcount_core::blob::field::SCORES] = 0;
    handcount_core::blob::seal(&mut blob).unwrap();
    let old = t.path().join("old.hcm");
    std::fs::write(&old, &blob).unwrap();
    let old = old.to_str().unwrap();
    let o = count(old, &[]);
    assert!(o.status.success() && line(&o, "note: ").contains("does not record its count prior"), "{}", text(&o));
    assert_eq!(line(&o, "logits "), line(&uniform, "logits "));
    let o = count(old, &["--prior", "paper"]);
    assert!(!o.status.success() && text(&o).contains("already carry a count prior"), "{}", text(&o));
    // `eval` takes the same prior and records it.
    let report = t.path().join("eval.json");
    let golden = workspace("tests/golden/sphere");
    let o = handcount(&[
        "eval",
        "--model",
        &model,
        "--data",
        &golden,
        "--prior",
        "paper",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(json["prior"], "paper");
}

/// `verify --kernels all` checks each kernel set this CPU runs against the
/// reference (a shipped blob on its golden captures), and names a set it
/// does not know.
#[test]
fn verify_checks_every_kernel_set_it_is_given() {
    let t = tempfile::tempdir().unwrap();
    let report = t.path().join("verify.json");
    let (model, data) = (workspace("models/sphere.hcm"), workspace("tests/golden/sphere"));
    let args = ["verify", "--model", &model, "--data", &data, "--report", report.to_str().unwrap()];
    let o = handcount(&[&args[..], &["--kernels", "all"]].concat());
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("core (portable) vs reference: 6 of 6 captures bit-exact"), "{}", text(&o));
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let names = json["kernels"].as_str().unwrap().to_owned();
    assert!(names.starts_with("portable"), "{names}");
    if names.contains(',') {
        let sets = json["kernel_sets"].as_array().unwrap();
        assert_eq!(sets.len(), names.split(',').count());
        assert!(sets.iter().all(|s| s["bit_exact"] == 6 && s["familiarity_distances_equal"] == 6), "{sets:?}");
    }
    let o = handcount(&[&args[..], &["--kernels", "sse9"]].concat());
    assert!(!o.status.success() && text(&o).contains("unknown kernel set"), "{}", text(&o));
}
