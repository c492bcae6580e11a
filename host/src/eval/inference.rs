//! Running the int8 core (`handcount-core`) over datasets on the host: parse
//! a blob for the core's compiled sizes, pack and plan it, run every capture
//! (rayon, one arena per worker) and score the counts and the decision
//! helper. `eval`, `demo`, `count`, `verify` and `bench` go through here.

use crate::dataset::Dataset;
use handcount_core::View;
use handcount_core::blob::{BlobError, Model};
use handcount_core::decide::{CostModel, Prior, decide};
use handcount_core::forward::{self, Arena, InferenceError, Kernels, MAX_CLASSES, MAX_VIEW_SIDE, Plan, PlanError};

/// Why the core could not run a blob over a dataset: the core's own errors,
/// with what the host was doing.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("not a usable model blob: {0}")]
    Blob(#[from] BlobError),
    #[error("packing the weights: {0}")]
    Pack(#[source] PlanError),
    #[error("planning the model for {kernels} kernels: {source}")]
    Plan { kernels: &'static str, source: PlanError },
    #[error("capture {capture}: {source}")]
    Inference { capture: String, source: InferenceError },
}

/// Parse `bytes` for the core's compiled buffer sizes.
pub fn parse(bytes: &[u8]) -> Result<Model<'_>, CoreError> {
    Ok(Model::parse(bytes, MAX_VIEW_SIDE, MAX_CLASSES)?)
}

/// `model`'s convolution weights packed for the core's SIMD kernels
/// ([`forward::pack_weights`]), made once per model.
pub fn packed_weights(model: &Model) -> Result<Vec<u8>, CoreError> {
    let mut packed = vec![0u8; forward::packed_len(model)];
    forward::pack_weights(model, &mut packed).map_err(CoreError::Pack)?;
    Ok(packed)
}

/// `model` stored packed ([`handcount_core::blob::pack_blob`]), as the x86
/// firmware image embeds it: no packed copy needed beside it.
pub fn stored_packed(model: &Model) -> Result<Vec<u8>, CoreError> {
    let mut blob = vec![0u8; handcount_core::blob::packed_blob_len(model)];
    handcount_core::blob::pack_blob(model, &mut blob)?;
    Ok(blob)
}

/// `model` planned for `kernels` ([`Plan::new`]; `packed` from
/// [`packed_weights`], unused by the portable kernels), boxed: a plan is
/// about 20 KiB.
pub fn plan<'a>(model: &Model<'a>, kernels: Kernels, packed: &'a [u8]) -> Result<Box<Plan<'a>>, CoreError> {
    let mut plan: Box<Plan<'a>> = Box::new(Plan::EMPTY);
    plan.prepare(model, kernels, packed).map_err(|source| CoreError::Plan { kernels: kernels.name(), source })?;
    Ok(plan)
}

/// The core's i32 logits for each capture of `set` listed in `captures`
/// (rayon, one arena per worker), with the fastest kernels this CPU runs.
pub fn core_logits(model: &Model, set: &Dataset, captures: &[usize]) -> Result<Vec<Vec<i32>>, CoreError> {
    core_logits_with(model, set, captures, Kernels::best())
}

/// [`core_logits`] with the given kernels.
pub fn core_logits_with(
    model: &Model,
    set: &Dataset,
    captures: &[usize],
    kernels: Kernels,
) -> Result<Vec<Vec<i32>>, CoreError> {
    Ok(core_run(model, set, captures, kernels)?.iter().map(|l| l.values.to_vec()).collect())
}

/// The core's outputs (logits with their scale) for each capture of `set`
/// listed in `captures` (rayon, one arena per worker).
pub fn core_run(
    model: &Model,
    set: &Dataset,
    captures: &[usize],
    kernels: Kernels,
) -> Result<Vec<handcount_core::forward::Logits>, CoreError> {
    use rayon::prelude::*;
    let packed = if kernels.packed() { packed_weights(model)? } else { Vec::new() };
    let plan = plan(model, kernels, &packed)?;
    let plan = &*plan;
    captures
        .par_iter()
        .map_init(
            || Box::new(Arena::new()),
            |arena, &i| {
                arena.clear();
                let failed = |source| CoreError::Inference { capture: set.rows[i].capture.clone(), source };
                for v in View::ALL {
                    arena.put_view(plan, v, &set.pixels[i][v.index()]).map_err(failed)?;
                }
                arena.infer(plan).map_err(failed)
            },
        )
        .collect()
}

/// Index of the largest logit (the first on ties).
pub fn argmax(logits: &[i32]) -> u32 {
    let mut best = 0;
    for (i, &l) in logits.iter().enumerate() {
        if l > logits[best] {
            best = i;
        }
    }
    best as u32
}

/// The core's counts (the most probable under `prior`) on `set` and their
/// metrics against the labels (`set` loaded with counts required).
pub fn core_metrics(model: &Model, set: &Dataset, prior: &Prior) -> Result<super::Metrics, CoreError> {
    Ok(core_scores(model, set, &[], prior)?.metrics)
}

/// What one run of the core over a dataset gives: each capture's count, their
/// metrics, and what the decision helper does for each cost model asked for.
pub struct Scores {
    /// The most probable count of each capture under the prior, in the
    /// dataset's order.
    pub counts: Vec<u32>,
    pub metrics: super::Metrics,
    pub decisions: Vec<super::DecisionMetrics>,
    /// Where the blob carries familiarity statistics: how many captures are
    /// unfamiliar and how the rest are counted.
    pub familiarity: Option<FamiliarityScores>,
}

/// A set's familiarity as the blob's statistics see it: the share of
/// captures flagged unfamiliar, the counting on the rest (the figure a
/// cell that only acts on familiar captures gets), and the share of the
/// wrong counts that the flag catches.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FamiliarityScores {
    pub threshold: i32,
    pub unfamiliar_rate: f64,
    /// Accuracy of the most probable count on the familiar captures.
    pub familiar_accuracy: f64,
    /// Of the captures whose most probable count is wrong, the share flagged.
    pub wrong_flagged: f64,
    /// Of the captures the decision helper (at its defaults) counts wrong,
    /// the share it does not act on: flagged unfamiliar or looked at again.
    pub wrong_not_acted: f64,
}

/// From one run of the core over `set`: its counts (the most probable under
/// the task's `prior`; the largest logit when it is uniform) and their
/// metrics, and, for each of `costs`, what its decision helper
/// ([`handcount_core::decide`]) does under that prior: how often the arm
/// would look again, and the over- and under-counts among the captures it
/// would act on.
pub fn core_scores(model: &Model, set: &Dataset, costs: &[CostModel], prior: &Prior) -> Result<Scores, CoreError> {
    let idx: Vec<usize> = (0..set.len()).collect();
    let logits = core_run(model, set, &idx, Kernels::best())?;
    let truth: Vec<u32> = set.rows.iter().map(|r| r.count.unwrap_or(0)).collect();
    let counts: Vec<u32> =
        logits.iter().map(|l| decide(l, &CostModel::default(), prior).most_probable as u32).collect();
    let decisions = costs
        .iter()
        .map(|costs| {
            let decided: Vec<(u32, handcount_core::decide::Action)> = logits
                .iter()
                .map(|l| {
                    let d = decide(l, costs, prior);
                    (d.count as u32, d.action())
                })
                .collect();
            super::decision_metrics(&truth, &decided, costs.over_cost(), costs.min_confidence())
        })
        .collect();
    let familiarity = model.statistics().map(|s| {
        let flagged: Vec<bool> = logits.iter().map(|l| l.familiarity.is_some_and(|f| f.unfamiliar())).collect();
        let frac = |k: usize, of: usize| if of == 0 { 0.0 } else { k as f64 / of as f64 };
        let rows = || truth.iter().zip(&counts).zip(&flagged);
        let familiar = rows().filter(|(_, f)| !**f).count();
        let wrong = rows().filter(|((t, c), _)| t != c).count();
        let helper: Vec<_> = logits.iter().map(|l| decide(l, &CostModel::default(), prior)).collect();
        let helper_wrong = || truth.iter().zip(&helper).filter(|(t, d)| d.count as u32 != **t);
        let not_acted =
            helper_wrong().filter(|(_, d)| !matches!(d.action(), handcount_core::decide::Action::Act(_))).count();
        FamiliarityScores {
            threshold: s.threshold,
            unfamiliar_rate: frac(truth.len() - familiar, truth.len()),
            familiar_accuracy: frac(rows().filter(|((t, c), f)| !**f && t == c).count(), familiar),
            wrong_flagged: frac(rows().filter(|((t, c), f)| **f && t != c).count(), wrong),
            wrong_not_acted: frac(not_acted, helper_wrong().count()),
        }
    });
    Ok(Scores { metrics: super::metrics(&truth, &counts, model.classes), counts, decisions, familiarity })
}
