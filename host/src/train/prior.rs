//! The count prior of a float model: shifting the classifier's biases from
//! the counts it was trained on to the counts a task meets.

use super::*;

/// Shift the classifier's output biases by `ln(target_c / trained_c)` per
/// count. A model trained on `trained` count frequencies (balanced) then
/// predicts the most probable count for captures met with `target`'s
/// frequencies (Bayes' rule on its softmax; the "logit adjustment" of Menon et
/// al. 2021). Counts with no target weight keep a floor of 1e-6.
pub fn adjust_prior(mut model: CountModel, trained: &[f64], target: &[f64]) -> CountModel {
    model.classifier.fc2 = shift_bias(model.classifier.fc2, &prior_shift(trained, target));
    model
}

/// `ln(target_c / trained_c)` per count ([`adjust_prior`]), a floor of 1e-6 on both.
pub fn prior_shift(trained: &[f64], target: &[f64]) -> Vec<f32> {
    trained.iter().zip(target).map(|(&p, &q)| (q.max(1e-6) / p.max(1e-6)).ln() as f32).collect()
}

/// `layer` with `shift` added to its output biases (a layer without biases is returned as it is).
pub fn shift_bias(mut layer: burn::nn::Linear, shift: &[f32]) -> burn::nn::Linear {
    if let Some(bias) = layer.bias.take() {
        let n = shift.len();
        layer.bias = Some(bias.map(|b| {
            let device = b.device();
            b + Tensor::<1>::from_data(TensorData::new(shift.to_vec(), [n]), &device)
        }));
    }
    layer
}

/// The model of a trained run, its classifier corrected (when `prior` is
/// given) from the balanced counts every run trains on to the count
/// frequencies `prior` names, for captures of `data_shape` (the data's
/// `shape` column; else the shape a simulated run trained on). Only `paper`
/// depends on the shape.
pub fn load_with_prior(
    path: &Path,
    config: &TrainConfig,
    prior: Option<&crate::sim::CountSpec>,
    data_shape: Option<crate::sim::ObjectShape>,
    device: &Device,
) -> anyhow::Result<CountModel> {
    let mut model = load_model(path, device)?;
    let Some(prior) = prior else { return Ok(model) };
    let trained_shape = config.run.simulate.as_ref().map(|s| s.shape);
    let shift = balanced_to_prior(prior, data_shape.or(trained_shape), config.max_count(), path)?;
    model.classifier.fc2 = shift_bias(model.classifier.fc2, &shift);
    Ok(model)
}

/// [`prior_shift`] from the balanced counts every run trains on to `prior`'s,
/// for captures of `shape` (the data's, else the run's); only `paper`
/// depends on the shape and needs one (`model` names the model in the error).
pub fn balanced_to_prior(
    prior: &crate::sim::CountSpec,
    shape: Option<crate::sim::ObjectShape>,
    max_count: usize,
    model: &Path,
) -> anyhow::Result<Vec<f32>> {
    use crate::sim::{CountSpec, ObjectShape};
    let shape = match (shape, prior) {
        (Some(shape), _) => shape,
        (None, CountSpec::Paper) => anyhow::bail!(
            "--prior paper needs the shape: neither the data (its `shape` column) nor {}'s train.json names one",
            model.display()
        ),
        (None, _) => ObjectShape::Sphere,
    };
    let trained = CountSpec::Balanced.probabilities(shape, max_count);
    Ok(prior_shift(&trained, &prior.probabilities(shape, max_count)))
}
