use anyhow::Context;
use handcount::dataset::{LoadOptions, load};
use handcount::eval::inference;
use handcount::eval::metrics;
use handcount::sim::CountSpec;
use handcount::train::{Backend, HeldOut, load_with_prior, predict, trained_run};
use handcount_core::decide::CostModel;
use std::path::PathBuf;

/// Evaluate a model on any capture dataset: per-count accuracy, overall
/// accuracy, RMSE, over- and under-count rates, the confusion matrix.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A float model (`model.bpk` from `handcount train`, the contrastive
    /// model or a baseline such as `--method transformer`) or an int8 blob
    /// (`.hcm` from `handcount export`, run by the no_std core).
    #[arg(long)]
    model: PathBuf,
    /// Dataset folder (capture format).
    #[arg(long)]
    data: PathBuf,
    /// Write the full report as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the confusion matrix as PNG.
    #[arg(long)]
    confusion: Option<PathBuf>,
    /// Write each scored capture's labelled and predicted count as CSV
    /// (`capture,count,predicted`), to find the captures it gets wrong.
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Score only the captures the model's training run held out (listed in
    /// the `train.json` beside the model); DATA must be that run's dataset.
    #[arg(long)]
    held_out: bool,
    /// The task's count prior: how often each count is met where the robot
    /// works (`paper`: the source paper's frequencies for the objects the
    /// blob records, or the data's `shape` column; `uniform`, the default:
    /// every count alike; or weights `W0,W1,...`, one per count). An int8
    /// blob weighs its scores with it at decision time, as `count` and the
    /// images do; a float model's classifier biases are shifted by it
    /// (`train::adjust_prior`), the same correction. Score a set with the
    /// prior of its counts: `paper` for a `--counts paper` set.
    #[arg(long)]
    prior: Option<CountSpec>,
    /// Density-map and detector baselines (`train --method density`,
    /// `detector`): how the four views' counts make one (default: the
    /// largest view's).
    #[arg(long, value_enum)]
    combine: Option<handcount::baselines::density::Combine>,
}

/// Minimum confidences of the trade-off table `eval` prints for a blob (the
/// helper's default among them).
const TRADE_OFF_CONFIDENCES: [f32; 10] = [0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.9, 0.95];

/// Score an int8 blob with the core: its counts, and what the decision
/// helper does at its defaults and, over-count cost unchanged, at each of
/// [`TRADE_OFF_CONFIDENCES`].
fn run_blob(a: &Args) -> anyhow::Result<(inference::Scores, handcount::dataset::Dataset)> {
    anyhow::ensure!(!a.held_out, "--held-out needs a float model (its train.json lists the split)");
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    let set =
        load(&a.data, &LoadOptions { size: model.view_side as u32, require_counts: true, ..LoadOptions::default() })?;
    anyhow::ensure!(!set.is_empty(), "{} holds no captures to score", a.data.display());
    counts_within(&set, model.classes, a)?;
    let prior =
        handcount::eval::prior::for_blob(a.prior.as_ref().unwrap_or(&CountSpec::Balanced), &model, set.shape())?;
    if !model.scores.takes_a_prior() {
        println!("note: {}", handcount::eval::prior::scores_note(&model));
    }
    let default = CostModel::default();
    let mut costs = vec![default];
    for c in TRADE_OFF_CONFIDENCES {
        costs.push(CostModel::new(default.over_cost(), c).expect("valid by construction"));
    }
    Ok((inference::core_scores(&model, &set, &costs, &prior)?, set))
}

/// Every labelled count is one the model can say (a count above its largest
/// class would be scored as wrong without a word about why).
fn counts_within(set: &handcount::dataset::Dataset, classes: usize, a: &Args) -> anyhow::Result<()> {
    match set.rows.iter().find(|r| r.count.is_some_and(|c| c as usize >= classes)) {
        Some(r) => anyhow::bail!(
            "{}: line {}: capture {} holds {} objects, but {} counts 0..={} only",
            a.data.join(handcount::dataset::LABELS).display(),
            r.line,
            r.capture,
            r.count.unwrap_or(0),
            a.model.display(),
            classes - 1
        ),
        None => Ok(()),
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.model.extension().is_some_and(|e| e == "hcm") {
        let (scores, set) = run_blob(&a)?;
        let (d, trade_off) = scores.decisions.split_first().expect("the default cost model is always asked for");
        match &scores.familiarity {
            Some(f) => println!(
                "familiarity: {:.1} % of the captures are unfamiliar (farther from every count's centroid than the \
                 blob's threshold, {}): {}; the rest are counted {:.2} % right; {:.1} % of the wrong counts are \
                 flagged; of the counts the decision helper would get wrong it acts on none of {:.1} % (unfamiliar \
                 or look again)",
                100.0 * f.unfamiliar_rate,
                f.threshold,
                if f.unfamiliar_rate > 0.05 {
                    "more than 5 %: this cell's captures are unlike the model's, record some and fine-tune \
                     (README, \"On your own cell\")"
                } else {
                    "the model knows this look"
                },
                100.0 * f.familiar_accuracy,
                100.0 * f.wrong_flagged,
                100.0 * f.wrong_not_acted
            ),
            None => println!("familiarity: this blob carries no statistics (re-export it to tell unfamiliar captures)"),
        }
        println!("decision helper, over-cost {}: minimum confidence -> looks again, over-counts acted on", d.over_cost);
        for t in trade_off {
            println!(
                "  {:.2} -> {:5.1} % {:6.2} %{}",
                t.min_confidence,
                100.0 * t.look_again_rate,
                100.0 * t.acted_over_count_rate,
                if t.min_confidence == d.min_confidence { "  (default)" } else { "" }
            );
        }
        println!(
            "decision helper (over-cost {}, min confidence {}): does not act on {:.1} % (unfamiliar), looks again \
             on {:.1} %, acts on the rest: {:.2} % right, over-counts {:.2} % and under-counts {:.2} % of all captures",
            d.over_cost,
            d.min_confidence,
            100.0 * d.unfamiliar_rate,
            100.0 * d.look_again_rate,
            100.0 * d.acted_accuracy,
            100.0 * d.acted_over_count_rate,
            100.0 * d.acted_under_count_rate
        );
        let idx: Vec<usize> = (0..set.len()).collect();
        write_predictions(&a, &set, &idx, &scores.counts)?;
        return report(
            &a,
            &scores.metrics,
            Some(Decisions { default: d, trade_off, familiarity: &scores.familiarity }),
        );
    }
    let device = Backend::Flex.device();
    if let Some(model) = handcount::baselines::SavedBaseline::load(&a.model, &device)? {
        return run_baseline(&a, model, &device);
    }
    anyhow::ensure!(a.combine.is_none(), "--combine is for the density-map and detector baselines");
    let (config, held_out) = trained_run(&a.model)?;
    if let (true, Some(sim)) = (a.held_out, &config.run.simulate) {
        anyhow::bail!(
            "{} was trained on simulated captures; its held-out set is simulated, not a split of a folder: \
             write it with `{}` and score it without --held-out",
            a.model.display(),
            sim.held_out_command(config.view_size(), config.max_count())
        );
    }
    let set = load(&a.data, &LoadOptions { size: config.view_size(), require_counts: true, ..LoadOptions::default() })?;
    let classes = config.net.classes;
    counts_within(&set, classes, &a)?;
    let model = load_with_prior(&a.model, &config, a.prior.as_ref(), set.shape(), &device)?;
    let idx = scored_captures(&a, &set, held_out)?;
    let pred = predict(&model, &set, &idx, &config, &device);
    report(&a, &score(&a, &set, &idx, &pred, classes)?, None)
}

/// The metrics of `predicted` counts for the captures `captures` of `set`,
/// each capture's count and prediction written out when asked (`--predictions`).
fn score(
    a: &Args,
    set: &handcount::dataset::Dataset,
    captures: &[usize],
    predicted: &[u32],
    classes: usize,
) -> anyhow::Result<handcount::eval::Metrics> {
    let truth: Vec<u32> = captures.iter().map(|&i| set.rows[i].count.unwrap_or(0)).collect();
    write_predictions(a, set, captures, predicted)?;
    Ok(metrics(&truth, predicted, classes))
}

/// A baseline of the paper's comparison (`handcount train --method ...`),
/// scored as a float model: the same metrics, prior correction (where it
/// has a class prior) and held-out split.
fn run_baseline(
    a: &Args,
    model: handcount::baselines::SavedBaseline,
    device: &burn::prelude::Device,
) -> anyhow::Result<()> {
    use handcount::baselines::SavedBaseline;
    anyhow::ensure!(
        a.combine.is_none() || matches!(model, SavedBaseline::Density(_) | SavedBaseline::Detector(_)),
        "--combine is for the density-map and detector baselines"
    );
    let set =
        load(&a.data, &LoadOptions { size: model.view_size() as u32, require_counts: true, ..LoadOptions::default() })?;
    let classes = model.classes();
    counts_within(&set, classes, a)?;
    let run = handcount::train::run_held_out(&a.model);
    let mut model = model;
    if let Some(prior) = &a.prior {
        let trained_shape = run.as_ref().ok().and_then(|(_, shape)| *shape);
        let shift = handcount::train::balanced_to_prior(prior, set.shape().or(trained_shape), classes - 1, &a.model)?;
        model = model.adjust_prior(&shift)?;
    }
    let held_out = match (a.held_out, run) {
        (true, Err(e)) => return Err(e.context("--held-out reads the run's train.json")),
        (true, Ok((_, Some(shape)))) => anyhow::bail!(
            "{} was trained on simulated {shape:?} captures: its held-out set is simulated, not a split of a \
             folder; score a simulated set without --held-out",
            a.model.display()
        ),
        (_, Ok((held_out, _))) => held_out,
        (false, Err(_)) => HeldOut::Names(Vec::new()),
    };
    let idx = scored_captures(a, &set, held_out)?;
    let pred = model.predict(&set, &idx, a.combine, device)?;
    let m = score(a, &set, &idx, &pred, classes)?;
    let ap = model.box_ap(&set, &idx, device)?;
    if matches!(model, SavedBaseline::Detector(_)) {
        match ap {
            Some(ap) => println!("box average precision at IoU 0.5: {:.3} (objects at least a quarter visible)", ap),
            None => println!("box average precision: not measured ({} has no objects.csv)", a.data.display()),
        }
    }
    report(a, &m, None)?;
    if let (Some(ap), Some(path)) = (ap, &a.report) {
        let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path)?)?;
        json["box_ap50"] = serde_json::json!(ap);
        std::fs::write(path, serde_json::to_string_pretty(&json)?)?;
    }
    Ok(())
}

/// The captures of `set` to score: all of them, or with `--held-out` those
/// the model's run held out.
fn scored_captures(a: &Args, set: &handcount::dataset::Dataset, held_out: HeldOut) -> anyhow::Result<Vec<usize>> {
    let not_in_data = |what: String| {
        anyhow::anyhow!("held-out capture {what} is not in {} (is it the run's dataset?)", a.data.display())
    };
    let idx: Vec<usize> = match (a.held_out, held_out) {
        (false, _) => (0..set.len()).collect(),
        (true, HeldOut::Names(names)) => {
            let by_name: std::collections::HashMap<&str, usize> =
                set.rows.iter().enumerate().map(|(i, r)| (r.capture.as_str(), i)).collect();
            names
                .iter()
                .map(|c| by_name.get(c.as_str()).copied().ok_or_else(|| not_in_data(c.clone())))
                .collect::<anyhow::Result<_>>()?
        }
        (true, HeldOut::Indices(idx)) => idx
            .into_iter()
            .map(|i| if i < set.len() { Ok(i) } else { Err(not_in_data(format!("#{i}"))) })
            .collect::<anyhow::Result<_>>()?,
    };
    anyhow::ensure!(!idx.is_empty(), "no captures to score");
    Ok(idx)
}

/// `--predictions`: one row per scored capture (`captures` indexes `set`,
/// `predicted` follows it).
fn write_predictions(
    a: &Args,
    set: &handcount::dataset::Dataset,
    captures: &[usize],
    predicted: &[u32],
) -> anyhow::Result<()> {
    let Some(path) = &a.predictions else { return Ok(()) };
    let mut csv = String::from("capture,count,predicted\n");
    for (&i, p) in captures.iter().zip(predicted) {
        let row = &set.rows[i];
        csv += &format!("{},{},{p}\n", row.capture, row.count.unwrap_or(0));
    }
    std::fs::write(path, csv).with_context(|| format!("writing {}", path.display()))
}

/// What a blob's scoring adds to the report: the decision helper at its
/// defaults and along the trade-off, and the familiarity figures.
struct Decisions<'a> {
    default: &'a handcount::eval::DecisionMetrics,
    trade_off: &'a [handcount::eval::DecisionMetrics],
    familiarity: &'a Option<inference::FamiliarityScores>,
}

fn report(a: &Args, m: &handcount::eval::Metrics, decisions: Option<Decisions>) -> anyhow::Result<()> {
    print!("{}", m.table());
    if let Some(path) = &a.report {
        let mut json = serde_json::to_value(m)?;
        if let Some(d) = decisions {
            json["decision"] = serde_json::to_value(d.default)?;
            json["decision_trade_off"] = serde_json::to_value(d.trade_off)?;
            if let Some(f) = d.familiarity {
                json["familiarity"] = serde_json::to_value(f)?;
            }
        }
        json["prior"] = serde_json::json!(a.prior.as_ref().unwrap_or(&CountSpec::Balanced).to_string());
        json["model"] = serde_json::json!(a.model);
        json["data"] = serde_json::json!(a.data);
        json["held_out_only"] = serde_json::json!(a.held_out);
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.confusion {
        let title = format!("{} on {}", a.model.display(), a.data.display());
        m.confusion_image(&title).save(path).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
