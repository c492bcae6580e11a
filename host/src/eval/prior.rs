//! The task's count prior on the host: `--prior paper|uniform|W0,W1,...` made
//! into the core's [`Prior`] for a blob, which weighs the blob's scores at
//! decision time (the numeric contract's "The count prior"). The prior
//! belongs to the task, not to the model: the shipped blobs carry their own
//! scores, trained on balanced counts, and `count`, `eval`, `verify` and the
//! images take the prior at run time.

use crate::sim::{CountSpec, ObjectShape};
use handcount_core::blob::{Model, Scores};
use handcount_core::decide::Prior;

/// The objects a blob records it was trained on, if it does.
pub fn blob_shape(model: &Model) -> Option<ObjectShape> {
    ObjectShape::from_blob_code(model.shape)
}

/// The core's prior for `spec` on `model`: `paper` takes the paper's count
/// frequencies for the objects the blob was trained on (or, for a blob
/// that does not say, the data's `shape` column, `data_shape`); weights are
/// given one per count of the model. Either way they become whole numbers,
/// the largest [`Prior::MAX_WEIGHT`] ([`whole_weights`]), the form the
/// images take, so the host and an image given [`weights_text`] decide
/// alike. Refused, saying why, when it does not fit the model or the blob's
/// scores already carry a prior.
pub fn for_blob(spec: &CountSpec, model: &Model, data_shape: Option<ObjectShape>) -> anyhow::Result<Prior> {
    let prior = match spec {
        CountSpec::Balanced => Prior::UNIFORM,
        CountSpec::Paper => {
            let shape = blob_shape(model).or(data_shape).ok_or_else(|| {
                anyhow::anyhow!(
                    "--prior paper needs the objects' shape: the blob does not record one and the data names none \
                     (a `shape` column in labels.csv); give the weights W0,W1,... instead"
                )
            })?;
            let w = whole_weights(&spec.probabilities(shape, model.classes - 1));
            Prior::new(&w).map_err(|e| anyhow::anyhow!("--prior paper: {e}"))?
        }
        CountSpec::Weights(w) => Prior::new(&whole_weights(w)).map_err(|e| anyhow::anyhow!("--prior: {e}"))?,
    };
    prior.fits_model(model).map_err(|e| anyhow::anyhow!("--prior {spec}: {e}"))?;
    Ok(prior)
}

/// `weights` as whole numbers: as they are when they already are (at most
/// [`Prior::MAX_WEIGHT`]), so `--prior 20,40,30,8,1,1` is the images'
/// `prior=20,40,30,8,1,1`; otherwise scaled so that the largest is
/// `MAX_WEIGHT`, each rounded (relative weights: the same prior to six
/// digits). All zero stays all zero (and is refused by [`Prior::new`]).
pub fn whole_weights(weights: &[f64]) -> Vec<f32> {
    let whole = |w: &f64| w.fract() == 0.0 && (0.0..=Prior::MAX_WEIGHT as f64).contains(w);
    if weights.iter().all(whole) {
        return weights.iter().map(|&w| w as f32).collect();
    }
    let max = weights.iter().cloned().fold(0.0, f64::max);
    let scale = if max > 0.0 { Prior::MAX_WEIGHT as f64 / max } else { 0.0 };
    weights.iter().map(|&w| (w * scale).round() as f32).collect()
}

/// What a blob's scores are, in words (`count` and `eval` print it).
pub fn scores_note(model: &Model) -> &'static str {
    match model.scores {
        Scores::AsTrained => "the model's own scores (trained on balanced counts), weighed by the task's prior",
        Scores::PriorFolded => "a count prior was folded into this blob at export: its scores are used as they are",
        Scores::NotRecorded => {
            "this blob does not record its count prior (made before blobs did; the shipped ones then had the \
             paper's folded in): its scores are used as they are"
        }
    }
}

/// The weights as `W0,W1,...` (whole numbers: what the images' `prior=` word
/// takes), or `uniform`.
pub fn weights_text(prior: &Prior) -> String {
    if prior.is_uniform() {
        return "uniform".into();
    }
    prior.weights().iter().map(|w| format!("{w}")).collect::<Vec<_>>().join(",")
}
