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
