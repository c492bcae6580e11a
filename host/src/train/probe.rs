//! What a run measures of its model between epochs and after: predictions,
//! embeddings, the nearest-centroid probe of stage 1, and the batch-norm
//! statistics recalibrated on the training captures.

use super::*;

/// Predicted counts for the captures `captures` of `set`, in batches; with
/// single views, the largest of each capture's four predictions.
pub fn predict(
    model: &CountModel,
    set: &Dataset,
    captures: &[usize],
    config: &TrainConfig,
    device: &Device,
) -> Vec<u32> {
    let model = model.valid();
    let device = device.clone().inner();
    let mut rng = crate::sim::capture_rng(0, 0);
    let samples = config.views.samples(captures);
    let mut per_sample = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(64) {
        let x = data::batch(set, config.views, chunk, Augment::NONE, &mut rng, &device);
        let logits = model.forward(x);
        per_sample.extend(logits.argmax(1).into_data().iter::<i64>().map(|p| p as u32));
    }
    per_sample.chunks(config.views.per_capture()).map(|c| c.iter().copied().max().unwrap_or(0)).collect()
}

/// `z'` of the `samples` of `set` (no augmentation), one row per sample.
pub(super) fn embed(
    model: &CountModel,
    set: &Dataset,
    samples: &[usize],
    config: &TrainConfig,
    device: &Device,
) -> Vec<Vec<f32>> {
    let embedder = model.embedder.valid();
    let device = device.clone().inner();
    let mut rng = crate::sim::capture_rng(0, 0);
    let mut rows = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(64) {
        let x = data::batch(set, config.views, chunk, Augment::NONE, &mut rng, &device);
        let z = loss::fourier_features(embedder.project(x), model.fourier_weight());
        let flat: Vec<f32> = z.into_data().iter::<f32>().collect();
        rows.extend(flat.chunks(model::PROJECTION).map(|r| r.to_vec()));
    }
    rows
}

/// Captures of the training set whose `z'` the stage-1 probe averages per count.
const PROBE_CAPTURES: usize = 600;

/// How far stage 1 has come without a classifier: each held-out capture
/// gets the count whose mean training `z'` is nearest (by dot product) to its own.
impl Trainer<'_> {
    pub(super) fn centroid_probe(
        &self,
        model: &CountModel,
        set: &Dataset,
        order: &[usize],
        labels: &[u32],
        held: &HeldOutSet,
    ) -> Option<f64> {
        let Trainer { config, ref device, .. } = *self;
        if config.views != Views::Tiled || held.captures.is_empty() {
            return None;
        }
        let classes = config.net.classes;
        let probe: Vec<usize> = order.iter().copied().take(PROBE_CAPTURES).collect();
        let mut centroids = vec![vec![0.0f32; model::PROJECTION]; classes];
        for (z, &i) in embed(model, set, &probe, config, device).iter().zip(&probe) {
            centroids[labels[i] as usize].iter_mut().zip(z).for_each(|(c, v)| *c += v);
        }
        let right = embed(model, &held.set, &held.captures, config, device)
            .iter()
            .zip(&held.captures)
            .filter(|(z, i)| {
                let score = |c: &Vec<f32>| {
                    c.iter().zip(z.iter()).map(|(a, b)| a * b).sum::<f32>()
                        / c.iter().map(|a| a * a).sum::<f32>().sqrt().max(1e-12)
                };
                let best =
                    (0..classes).max_by(|&a, &b| score(&centroids[a]).total_cmp(&score(&centroids[b]))).unwrap_or(0);
                best as u32 == held.labels[**i]
            })
            .count();
        Some(right as f64 / held.captures.len() as f64)
    }
}

/// Batches used to re-estimate batch-norm statistics.
const RECALIBRATION_BATCHES: usize = 30;

/// Re-estimate the encoder's batch-norm running statistics for the current
/// weights: forward passes in training mode over `samples`, no weight update.
/// During training the running averages trail weights that are still moving,
/// and inference with them scored far below the same model on batch statistics
/// (42 against 58 of 64 captures in one run); the frozen encoder of stage 2,
/// the stage-1 probe and the saved model read them.
impl Trainer<'_> {
    pub(super) fn recalibrate_batch_norm(&self, model: &CountModel, set: &Dataset, samples: &[usize]) {
        let (config, run) = (self.config, &self.config.run);
        let how = (run.batch, run.augmentation(), run.seed);
        recalibrate_embedder(&model.embedder, set, samples, config.views, how, &self.device);
    }
}

/// [`recalibrate_batch_norm`] for any embedder: [`RECALIBRATION_BATCHES`]
/// batches of `samples` (`how`: batch size, augmentation, seed), drawn in
/// a shuffled order of their own.
pub fn recalibrate_embedder(
    embedder: &model::Embedder,
    set: &Dataset,
    samples: &[usize],
    views: Views,
    how: (usize, Augment, u64),
    device: &Device,
) {
    let (batch, aug, seed) = how;
    let mut rng = crate::sim::capture_rng(seed ^ 0xba7c, 0);
    let mut order = samples.to_vec();
    order.shuffle(&mut rng);
    // Fold in updates still pending on other threads (the replicas' shards
    // run on rayon's workers), so that none of them lands afterwards.
    let _ = embedder.valid();
    for (k, chunk) in order.chunks(batch).take(RECALIBRATION_BATCHES).enumerate() {
        let x = data::batch(set, views, chunk, aug, &mut rng, device);
        // Momentum 1/(k+1): the statistics become the plain mean over these
        // batches, with nothing left of the values before (which depend on
        // how the replicas' updates interleaved), so a resumed run matches.
        let _ = embedder.with_bn_momentum(1.0 / (k + 1) as f64).project(x);
    }
    embedder.sync_running_stats();
}
