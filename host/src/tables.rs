//! The shipped models' figures as they appear in README.md,
//! models/README.md and the model cards (`models/<shape>/README.md`),
//! written from the committed measurements under `models/` (each model's
//! `int8.json`, `transfer.json`, `shifted.json` and `card.json`), so that no
//! table can go stale: `cargo run -p handcount --example tables` rewrites
//! them ([`written`]), and a test fails when a file's table differs from
//! what this module writes.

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
         zero-shot / fine-tuned on 300 / on 3,000 | unfamiliar: paper-count set / second look zero-shot (its wrong counts \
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
            "| {shape} | {} / {:.3} / {} | {} / {} | {:.0} / {:.0} bit-exact | {} / {} / {} | {} / {} / {} | {} / {} ({}) / {} |\n",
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
            pct(number(&transfer, &["fine_tuned_3000", "accuracy"])?),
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
    with_block(text, BEGIN, table)
}

/// The blocks of a model card (`models/<shape>/README.md`) this module
/// writes, each between [`card_begin`] and [`END`] lines named by block:
/// four tables and the int8 blob's figures.
pub const CARD_TABLES: [&str; 5] = ["test sets", "learning curve", "shifted look", "second look", "int8 figures"];

/// The line that opens the card table `name`.
pub fn card_begin(name: &str) -> String {
    format!("<!-- {name} table: written by `cargo run -p handcount --example tables` -->")
}

fn rate(v: &Value, key: &str) -> anyhow::Result<String> {
    Ok(pct(number(v, &[key])?))
}

/// `scores`' `per_count_accuracy` as "a % / b % / ...", a count with no
/// capture as "-" (`what` names the field in the error).
fn per_count(scores: &Value, what: &str) -> anyhow::Result<String> {
    let counts = scores["per_count_accuracy"].as_array().with_context(|| format!("no {what}"))?;
    Ok(counts.iter().map(|v| v.as_f64().map_or("-".into(), pct)).collect::<Vec<_>>().join(" / "))
}

/// Card table `name` of the model under `dir` (`models/<shape>`), from its
/// committed measurements: `card.json` (the float model's test sets and
/// curve), `shifted.json` (the shifted look), `transfer.json` (the second
/// look), `int8.json` (the int8 blob's figures).
pub fn card_table(dir: &Path, name: &str) -> anyhow::Result<String> {
    match name {
        "test sets" => {
            let card = read(&dir.join("card.json"))?;
            let mut out = String::from(
                "| test set | captures | accuracy | RMSE | over-count | under-count |\n| --- | --- | --- | --- | --- | --- |\n",
            );
            for (label, scores, data) in [
                ("fresh, `--counts paper`", "fresh", "fresh_test_data"),
                ("fresh, balanced", "balanced", "balanced_test_data"),
            ] {
                let s = &card[scores];
                out += &format!(
                    "| {label}, seed {} | {} | {} | {:.3} | {} | {} |\n",
                    number(&card[data], &["options", "seed"])?,
                    number(s, &["captures"])?,
                    rate(s, "accuracy")?,
                    number(s, &["rmse"])?,
                    rate(s, "over_count_rate")?,
                    rate(s, "under_count_rate")?,
                );
            }
            let per_count = per_count(&card["balanced"], "balanced.per_count_accuracy")?;
            out += &format!("\nBalanced set, right per count 0..5: {per_count}.\n");
            Ok(out)
        }
        "learning curve" => {
            let card = read(&dir.join("card.json"))?;
            let mut out = String::from(
                "| stage | epoch | minutes | loss | held-out accuracy |\n| --- | --- | --- | --- | --- |\n",
            );
            for e in card["curve"].as_array().context("curve")? {
                let inherited = if e["inherited"].as_bool() == Some(true) { " (inherited)" } else { "" };
                out += &format!(
                    "| {} | {}{inherited} | {:.1} | {:.3} | {} |\n",
                    number(e, &["stage"])?,
                    number(e, &["epoch"])?,
                    number(e, &["minutes"])?,
                    number(e, &["loss"])?,
                    e["held_out_accuracy"].as_f64().map_or("-".into(), pct),
                );
            }
            Ok(out)
        }
        "shifted look" => {
            let j = read(&dir.join("shifted.json"))?;
            let normal_before = number(&j, &["zero_shot", "normal", "accuracy"])?;
            let mut out = String::from(
                "| model | shifted: accuracy | RMSE | over / under | normal set (change) | shifted, decision helper: looks \
                 again / over-counts acted on | fine-tuning + export |\n| --- | --- | --- | --- | --- | --- | --- |\n",
            );
            let tuned = j["fine_tuned"].as_array().context("fine_tuned")?;
            let rows = std::iter::once(("shipped (zero-shot)".to_string(), &j["zero_shot"]))
                .chain(tuned.iter().map(|t| (format!("fine-tuned on {}", t["captures"]), t)));
            for (label, r) in rows {
                let (s, n) = (&r["shifted"], &r["normal"]);
                let minutes = match (r["train_seconds"].as_f64(), r["export_seconds"].as_f64()) {
                    (Some(t), Some(e)) => format!("{:.1} min", (t + e) / 60.0),
                    _ => String::new(),
                };
                out += &format!(
                    "| {label} | {} | {:.3} | {} / {} | {} ({:+.2}) | {} / {} | {minutes} |\n",
                    rate(s, "accuracy")?,
                    number(s, &["rmse"])?,
                    rate(s, "over_count_rate")?,
                    rate(s, "under_count_rate")?,
                    rate(n, "accuracy")?,
                    100.0 * (number(n, &["accuracy"])? - normal_before),
                    rate(s, "look_again_rate")?,
                    rate(s, "acted_over_count_rate")?,
                );
            }
            Ok(out)
        }
        "second look" => {
            let j = read(&dir.join("transfer.json"))?;
            let mut out = String::from(
                "| model | accuracy | RMSE | over / under | decision helper: looks again / over-counts acted on | \
                 unfamiliar (not acted on) / wrong counts flagged / wrong counts not acted on (unfamiliar or looked \
                 again) |\n| --- | --- | --- | --- | --- | --- |\n",
            );
            for (label, key) in [
                ("shipped, as recorded", "zero_shot"),
                ("shipped, cropped", "zero_shot_cropped"),
                ("fine-tuned on 300", "fine_tuned"),
                ("fine-tuned on 3,000", "fine_tuned_3000"),
            ] {
                let r = &j[key];
                out += &format!(
                    "| {label} | {} | {:.3} | {} / {} | {} / {} | {} / {} / {} |\n",
                    rate(r, "accuracy")?,
                    number(r, &["rmse"])?,
                    rate(r, "over_count_rate")?,
                    rate(r, "under_count_rate")?,
                    rate(r, "look_again_rate")?,
                    rate(r, "acted_over_count_rate")?,
                    rate(r, "unfamiliar_rate")?,
                    rate(r, "wrong_flagged")?,
                    rate(r, "wrong_not_acted")?,
                );
            }
            Ok(out)
        }
        "int8 figures" => {
            let j = read(&dir.join("int8.json"))?;
            let (t, b) = (&j["fresh_test"], &j["balanced_test"]);
            let per_count = per_count(&b["int8"], "balanced_test.int8.per_count_accuracy")?;
            Ok(format!(
                "On the fresh {captures}-capture paper-count set, with `--prior paper`: the core equals the host \
                 reference on {exact:.0} / {captures} captures, int8 count = float count on {agree}, int8 accuracy \
                 {acc}, over-count {over} (`confusion-int8-fresh.png`). With the decision helper at its defaults \
                 (over-count cost {cost}, minimum confidence {conf:.2}) the arm looks again on {again} of the \
                 captures and acts on the rest, over-counting {acted} of all captures, and calls {unfamiliar} of \
                 them unfamiliar (its familiarity threshold {threshold:.0}: 1 % of the captures its statistics \
                 were measured on lie beyond it, `calibration.familiarity_statistics` in `int8.json`). On \
                 {bcaptures} balanced captures (seed {bseed:.0}), with `--prior uniform`: int8 accuracy {bacc}, right per count 0..5 {per_count} \
                 (`confusion-int8-balanced.png`); the decision helper looks again on {bagain} and over-counts \
                 {bacted} of all captures.\n",
                captures = number(t, &["captures"])?,
                exact = number(t, &["core_equals_reference"])?,
                agree = pct(number(t, &["int8_float_agreement"])?),
                acc = pct(number(t, &["int8", "accuracy"])?),
                over = pct(number(t, &["int8", "over_count_rate"])?),
                cost = number(t, &["decision_helper", "over_cost"])?,
                conf = number(t, &["decision_helper", "min_confidence"])?,
                again = pct(number(t, &["decision_helper", "look_again_rate"])?),
                acted = pct(number(t, &["decision_helper", "acted_over_count_rate"])?),
                unfamiliar = pct(number(t, &["familiarity", "unfamiliar_rate"])?),
                threshold = number(t, &["familiarity", "threshold"])?,
                bcaptures = number(b, &["captures"])?,
                bseed = number(b, &["seed"])?,
                bacc = pct(number(b, &["int8", "accuracy"])?),
                bagain = pct(number(b, &["decision_helper", "look_again_rate"])?),
                bacted = pct(number(b, &["decision_helper", "acted_over_count_rate"])?),
            ))
        }
        _ => anyhow::bail!("no card table {name:?} (the tables: {CARD_TABLES:?})"),
    }
}

/// `text` with the block between `begin` and [`END`] replaced by `table`;
/// `None` when the markers are missing.
pub fn with_block(text: &str, begin: &str, table: &str) -> Option<String> {
    let start = text.find(begin)? + begin.len();
    let end = start + text[start..].find(END)?;
    Some(format!("{}\n{}{}", &text[..start], table, &text[end..]))
}

/// Every file that carries tables, relative to `root` (the repository),
/// with its text now and its text with every table as this module writes
/// it. README.md or models/README.md without the markers is an error
/// naming them; a card's table is written where its section has them.
pub fn written(root: &Path) -> anyhow::Result<Vec<(std::path::PathBuf, String, String)>> {
    let models = root.join("models");
    let shipped = shipped_models(&models)?;
    let mut out = Vec::new();
    for file in FILES {
        let path = root.join(file);
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let new = with_table(&text, &shipped).with_context(|| format!("{file}: no table markers ({BEGIN})"))?;
        out.push((path, text, new));
    }
    for shape in SHAPES {
        let dir = models.join(shape);
        let path = dir.join("README.md");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let mut new = text.clone();
        // A card is written section by section as its measurements come
        // (scripts/model-card.sh, then export, the shifted look, the second
        // look): a table whose section is not there yet is left out.
        for name in CARD_TABLES.into_iter().filter(|n| text.contains(&card_begin(n))) {
            new = with_block(&new, &card_begin(name), &card_table(&dir, name)?)
                .with_context(|| format!("{}: the {name} table has no end marker ({END})", path.display()))?;
        }
        out.push((path, text, new));
    }
    Ok(out)
}
