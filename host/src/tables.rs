//! The shipped models' figures as they appear in README.md and
//! models/README.md, written from the committed measurements (each model's
//! `int8.json` and `transfer.json` under `models/`),
//! so that no table can go stale: `cargo run -p handcount --example tables`
//! rewrites them, and a test fails when a file's table differs from what
//! this module writes.

use anyhow::Context;
use serde_json::Value;
use std::path::Path;

/// The shapes of the shipped models, in table order.
pub const SHAPES: [&str; 3] = ["sphere", "cylinder", "cube"];

/// Files that carry the table, relative to the repository root.
pub const FILES: [&str; 2] = ["README.md", "models/README.md"];

/// The lines that open and close a generated table.
pub const BEGIN: &str = "<!-- shipped-models table: written by `cargo run -p handcount --example tables` -->";
pub const END: &str = "<!-- end of shipped-models table -->";

fn read(path: &Path) -> anyhow::Result<Value> {
    let text = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&text).with_context(|| format!("parsing {}", path.display()))
}

fn number(v: &Value, path: &[&str]) -> anyhow::Result<f64> {
    let mut at = v;
    for key in path {
        at = at.get(key).with_context(|| format!("no {}", path.join(".")))?;
    }
    at.as_f64().with_context(|| format!("{} is not a number", path.join(".")))
}

fn pct(x: f64) -> String {
    format!("{:.2} %", 100.0 * x)
}

/// The table of the shipped models under `models` (the folder holding
/// `<shape>/int8.json` and the rest).
pub fn shipped_models(models: &Path) -> anyhow::Result<String> {
    let mut out = String::from(
        "| shape | int8 core, 2,000 paper-count captures, `--prior paper`: accuracy / RMSE / raw over-count | decision \
         helper at its defaults: looks again / over-counts acted on | core = host reference | int8 core, 2,000 \
         balanced captures, `--prior uniform`: all / threes / fours | a second look (300 captures), `--prior paper`: \
         zero-shot / fine-tuned on 300 | unfamiliar: paper-count set / second look zero-shot (its wrong counts \
         flagged) / fine-tuned |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for shape in SHAPES {
        let dir = models.join(shape);
        let int8 = read(&dir.join("int8.json"))?;
        let transfer = read(&dir.join("transfer.json"))?;
        let t = &int8["fresh_test"];
        let balanced = &int8["balanced_test"]["int8"];
        let per_count = |i: usize| balanced["per_count_accuracy"][i].as_f64().context("per_count_accuracy");
        out += &format!(
            "| {shape} | {} / {:.3} / {} | {} / {} | {:.0} / {:.0} bit-exact | {} / {} / {} | {} / {} | {} / {} ({}) / {} |\n",
            pct(number(t, &["int8", "accuracy"])?),
            number(t, &["int8", "rmse"])?,
            pct(number(t, &["int8", "over_count_rate"])?),
            pct(number(t, &["decision_helper", "look_again_rate"])?),
            pct(number(t, &["decision_helper", "acted_over_count_rate"])?),
            number(t, &["core_equals_reference"])?,
            number(t, &["captures"])?,
            pct(number(balanced, &["accuracy"])?),
            pct(per_count(3)?),
            pct(per_count(4)?),
            pct(number(&transfer, &["zero_shot", "accuracy"])?),
            pct(number(&transfer, &["fine_tuned", "accuracy"])?),
            pct(number(t, &["familiarity", "unfamiliar_rate"])?),
            pct(number(&transfer, &["zero_shot", "unfamiliar_rate"])?),
            pct(number(&transfer, &["zero_shot", "wrong_flagged"])?),
            pct(number(&transfer, &["fine_tuned", "unfamiliar_rate"])?),
        );
    }
    Ok(out)
}

/// `text` with the table between [`BEGIN`] and [`END`] replaced by
/// `table`; `None` when the markers are missing.
pub fn with_table(text: &str, table: &str) -> Option<String> {
    let begin = text.find(BEGIN)? + BEGIN.len();
    let end = begin + text[begin..].find(END)?;
    Some(format!("{}\n{}{}", &text[..begin], table, &text[end..]))
}
