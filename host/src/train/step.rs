//! One optimisation step's gradients, computed over `replicas` shards of the
//! batch on as many threads (data parallelism on the CPU's cores).
//!
//! Burn's flex backend runs this network's backward pass on one thread, so a
//! second core only helps when a second shard works beside the first. Each
//! shard runs on its own copy of the model (the same parameters as new
//! autodiff leaves, [`NewLeaves`], so the two graphs stay apart and their
//! backward passes do not wait for one graph lock) and batch norm normalises
//! each shard with its own statistics (ghost batch norm; the running
//! statistics are Burn's per-thread [`burn::module::RunningState`], averaged on
//! sync). Gradients of the shards are summed per parameter.
//!
//! The contrastive loss couples every pair of captures in the batch, so a
//! step takes three phases: each shard's forward pass to `z'` (in parallel);
//! the loss (and the classifier, where it trains) on the whole batch's `z'`
//! and its gradient with respect to `z'` (small, on one thread, so dropout
//! draws its masks in one order and a resumed run repeats them); then each
//! shard's backward pass from its rows of that gradient, as the backward of
//! `sum(z' * dL/dz')` (in parallel). This is exactly the gradient of the loss
//! over the whole batch.

use super::loss;
use super::model::CountModel;
use burn::module::{Module, ModuleMapper, Param};
use burn::nn::loss::CrossEntropyLoss;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::prelude::*;
use rayon::prelude::*;

/// Row ranges of `n` rows split into `parts` nearly equal shards (none empty).
pub fn shard_ranges(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    (0..parts).map(|k| (k * n / parts)..((k + 1) * n / parts)).filter(|r| !r.is_empty()).collect()
}

/// Every parameter as a new autodiff leaf of the same value and id
/// (`detach` keeps `require_grad`). Not `Module::fork`: Burn 0.22.1's fork
/// moves each parameter with a tracked `to_device`, and those nodes stayed
/// in Burn's graph map for the rest of the process, so every later
/// `backward()` swept a longer map (a trivial backward took 6.5 us before
/// and 150 us after 200 two-replica steps; `examples/graph_growth.rs`).
struct NewLeaves;

impl ModuleMapper for NewLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| t.detach())
    }
}

/// The model for each shard: the model itself first, then copies of it
/// whose parameters are new leaves ([`NewLeaves`]).
pub fn replicas<M: Module>(model: &M, n: usize) -> Vec<M> {
    (0..n).map(|k| if k == 0 { model.clone() } else { model.clone().map(&mut NewLeaves) }).collect()
}

/// The step split at `z'`: each shard's forward pass to its rows of `z'` (in
/// parallel), then `head` on the whole batch's `z'` on this thread (the loss,
/// with any layers after `z'`; their randomness, dropout, is drawn in one
/// order), then each shard's backward pass from its rows of `dL/dz'` (in
/// parallel). `head` returns the loss and, for accuracy, the logits if it has
/// any. With `density` (targets `[B, 1, G, G]` and a weight), each shard adds
/// the weighted squared error of the model's density head on its rows to its
/// backward pass ([`density_loss`]; local to each capture, so no coupling
/// across shards). Returns the loss, the density loss, those logits and the
/// gradients.
fn split_at_projection(
    model: &CountModel,
    x: Tensor<4>,
    shards: usize,
    density: Option<(Tensor<4>, f32)>,
    head: impl FnOnce(Tensor<2>) -> (Tensor<1>, Option<Tensor<2>>),
) -> (f64, f64, Option<Tensor<2>>, GradientsParams) {
    let rows = x.dims()[0];
    let ranges = shard_ranges(rows, shards);
    let models = replicas(model, ranges.len());
    let inputs: Vec<Tensor<4>> = ranges.iter().map(|r| x.clone().slice(r.clone())).collect();
    let forward: Vec<(Tensor<2>, Option<Tensor<4>>)> = models
        .par_iter()
        .zip(inputs)
        .map(|(m, x)| if density.is_some() { m.features_and_density(x) } else { (m.features(x), None) })
        .collect();
    let whole = Tensor::cat(forward.iter().map(|(z, _)| z.clone().detach()).collect(), 0).require_grad();
    let (l, logits) = head(whole.clone());
    let value = l.clone().into_scalar::<f32>() as f64;
    let mut head_grads = l.backward();
    let dz = whole.grad_remove(&mut head_grads).expect("z' takes part in the loss");
    let (mut grads, density_values): (Vec<_>, Vec<f64>) = forward
        .into_par_iter()
        .zip(ranges)
        .map(|((z, map), r)| {
            let upstream = Tensor::from_inner(dz.clone().slice(r.clone())).detach();
            let mut objective = (z * upstream).sum();
            let mut aux = 0.0;
            if let (Some(map), Some((target, weight))) = (map, &density) {
                let part = density_loss(map, target.clone().slice(r), rows) * *weight;
                aux = part.clone().into_scalar::<f32>() as f64;
                objective = objective + part;
            }
            (objective.backward(), aux)
        })
        .unzip();
    // The layers after z' (the classifier, if any) have their gradients in
    // the head's graph, on `model`'s own parameters.
    let mut all = vec![model.clone()];
    all.extend(models);
    grads.insert(0, head_grads);
    let mut acc = GradientsAccumulator::<CountModel>::new();
    for (m, g) in all.iter().zip(grads) {
        acc.accumulate(model, GradientsParams::from_grads(g, m));
    }
    (value, density_values.iter().sum(), logits, acc.grads())
}

/// The density head's squared error on one shard, summed over its cells and
/// divided by the whole batch's `rows`: the shards' parts add up to the
/// batch's mean per capture.
pub fn density_loss(predicted: Tensor<4>, target: Tensor<4>, rows: usize) -> Tensor<1> {
    (predicted - target).powi_scalar(2).sum() / rows as f32
}

/// Stage 1: SupCon (with the Fourier term) over the whole batch `x` with
/// `labels`, gradients of the encoder and head, and the rows of `memory` as
/// further keys; the batch's `z'` is then pushed into `memory`. With
/// `density` (targets from [`super::data::density_targets`] and their
/// weight), also the density head's loss; the model must then have that head
/// ([`CountModel::with_density_head`]). Returns the SupCon loss, the weighted
/// density loss (0 without) and the gradients.
pub fn supcon(
    model: &CountModel,
    x: Tensor<4>,
    labels: &[u32],
    temperature: f32,
    shards: usize,
    memory: &mut loss::Memory,
    density: Option<(Tensor<4>, f32)>,
) -> (f64, f64, GradientsParams) {
    let keys = memory.keys(&x.device());
    let mut batch_z = None;
    let (value, density_value, _, grads) = split_at_projection(model, x, shards, density, |z| {
        batch_z = Some(z.clone());
        let keys = keys.as_ref().map(|(rows, labels)| (rows.clone(), &labels[..]));
        (loss::supcon_loss_with(z, labels, keys, temperature), None)
    });
    memory.push(&batch_z.expect("the head saw z'"), labels);
    (value, density_value, grads)
}

fn targets(labels: &[u32], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(TensorData::new(labels.iter().map(|&v| v as i64).collect::<Vec<_>>(), [labels.len()]), device)
}

fn correct(logits: &Tensor<2>, labels: &[u32]) -> usize {
    let pred = logits.clone().argmax(1).into_data();
    pred.iter::<i64>().zip(labels).filter(|(p, t)| *p as u32 == **t).count()
}

/// Cross-entropy of the whole model (encoder, head, classifier) end to end,
/// split at `z'` as in [`supcon`]. Returns the loss, the number of right
/// predictions and the gradients.
pub fn cross_entropy(
    model: &CountModel,
    x: Tensor<4>,
    labels: &[u32],
    ce: &CrossEntropyLoss,
    shards: usize,
) -> (f64, usize, GradientsParams) {
    let device = x.device();
    let (value, _, logits, grads) = split_at_projection(model, x, shards, None, |z| {
        let logits = model.classifier.forward(z);
        (ce.forward(logits.clone(), targets(labels, &device)), Some(logits))
    });
    (value, logits.map_or(0, |l| correct(&l, labels)), grads)
}

/// Cross-entropy of the classifier alone on a frozen embedder (stage 2): the
/// embedder's forward passes in parallel shards, without gradients, then the
/// classifier on the whole batch.
pub fn classifier(
    model: &CountModel,
    frozen: &super::model::Embedder,
    x: Tensor<4>,
    labels: &[u32],
    ce: &CrossEntropyLoss,
    shards: usize,
) -> (f64, usize, GradientsParams) {
    let device = x.device();
    let x = x.inner();
    let fourier_weight = model.fourier_weight();
    let ranges = shard_ranges(labels.len(), shards);
    let z: Vec<_> = ranges
        .into_par_iter()
        .map(|r| loss::fourier_features(frozen.project(x.clone().slice(r)), fourier_weight))
        .collect();
    let logits = model.classifier.forward(Tensor::from_inner(Tensor::cat(z, 0)).detach());
    let l = ce.forward(logits.clone(), targets(labels, &device));
    let value = l.clone().into_scalar::<f32>() as f64;
    (value, correct(&logits, labels), GradientsParams::from_grads(l.backward(), model))
}
