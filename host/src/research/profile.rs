//! Where a stage-1 training step spends its time, part by part: each layer's
//! forward and backward pass at the shape it has in a real batch, the Fourier
//! term and SupCon loss, Adam, batch assembly with augmentation and the
//! simulator. Printed by `cargo run --release -p handcount --example
//! step_profile`; docs/lab/throughput.md keeps the table.
//!
//! Each convolution and batch norm is timed twice: with the training kernels
//! the step uses (`handcount_net::train_kernels`) and, as a row outside the
//! sum, through Burn's own operations.
//!
//! Each part is timed alone: a layer's backward is that of `sum(layer(x))`
//! with `x` requiring a gradient (its input gradient and its weight gradient),
//! so the parts add up to about a whole step without its bookkeeping.

use crate::dataset::Dataset;
use crate::train::data::{self, Augment, Views};
use crate::train::loss;
use crate::train::model::{ConvBn, CountModel};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// One row of the profile: median seconds of the forward and backward pass.
#[derive(Clone, Debug)]
pub struct Part {
    pub name: String,
    pub forward: f64,
    pub backward: f64,
    /// Another way of computing the row above it, for comparison: not part
    /// of the step's sum.
    pub alternative: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median forward and backward seconds of `f` on a fresh `[shape]` input over `reps` runs.
fn time_part<const D: usize, const E: usize>(
    name: &str,
    shape: [usize; D],
    reps: usize,
    device: &Device,
    f: impl Fn(Tensor<D>) -> Tensor<E>,
) -> Part {
    let (mut fw, mut bw) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let x = Tensor::<D>::random(shape, burn::tensor::Distribution::Normal(0.0, 1.0), device);
        // Drawn before the clock starts, not inside the part's first operation.
        let x = Tensor::<D>::from_data(x.into_data(), device).require_grad();
        let t = Instant::now();
        let y = f(x).sum();
        let _ = y.clone().into_scalar::<f32>();
        fw.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let _ = y.backward();
        bw.push(t.elapsed().as_secs_f64());
    }
    Part { name: name.to_string(), forward: median(fw), backward: median(bw), alternative: false }
}

/// The profile of one batch-`batch` stage-1 step at `view` px views (the tiled
/// input is twice that), each part the median of `reps` runs on the current
/// thread and rayon pool. `set` supplies captures for batch assembly.
pub fn stage1(set: &Dataset, batch: usize, view: usize, reps: usize, device: &Device) -> Vec<Part> {
    let model = CountModel::new(6, device);
    let widths = model.config.widths;
    let enc = &model.embedder.encoder;
    let relu = burn::nn::Relu::new();
    let mut parts = Vec::new();
    let mut side = 2 * view;
    // A conv + batch norm layer as two rows: the convolution, then batch norm
    // (and the ReLU after it where there is one) on the conv's output shape.
    let layer =
        |parts: &mut Vec<Part>, name: String, c: &ConvBn, shape: [usize; 4], stride: usize, relu_after: bool| {
            let [b, _, h, _] = shape;
            let co = c.conv.weight.dims()[0];
            let out = [b, co, h / stride, h / stride];
            let what = if relu_after { "batch norm + relu" } else { "batch norm" };
            let norm = |x| {
                let y = c.norm(x);
                if relu_after { relu.forward(y) } else { y }
            };
            // Each part with the training kernels, then through Burn's own
            // operations as a row outside the sum.
            for (part, shape, f) in
                [("conv", shape, &(|x| c.conv_forward(x)) as &dyn Fn(Tensor<4>) -> Tensor<4>), (what, out, &norm)]
            {
                parts.push(time_part(&format!("{name}: {part}"), shape, reps, device, f));
                let own = crate::train::model::train_kernels::OWN_KERNELS.swap(false, Ordering::Relaxed);
                let burns = time_part(&format!("{name}: {part}, Burn's"), shape, reps, device, f);
                crate::train::model::train_kernels::OWN_KERNELS.store(own, Ordering::Relaxed);
                parts.push(Part { alternative: true, ..burns });
            }
        };
    layer(&mut parts, format!("stem 3x3/2 (3->16, {side} px)"), &enc.stem, [batch, 3, side, side], 2, true);
    side /= 2;
    for (i, b) in enc.blocks.iter().enumerate() {
        let (ci, co) = (widths[i], widths[i + 1]);
        let name = |what: &str| format!("block {} {what}", i + 1);
        layer(
            &mut parts,
            name(&format!("conv1 3x3/2 ({ci}->{co}, {side} px)")),
            &b.conv1,
            [batch, ci, side, side],
            2,
            true,
        );
        layer(
            &mut parts,
            name(&format!("conv2 3x3 ({co}->{co}, {} px)", side / 2)),
            &b.conv2,
            [batch, co, side / 2, side / 2],
            1,
            false,
        );
        layer(
            &mut parts,
            name(&format!("shortcut 1x1/2 ({ci}->{co})")),
            &b.shortcut,
            [batch, ci, side, side],
            2,
            false,
        );
        parts.push(time_part(&name("add + relu"), [batch, co, side / 2, side / 2], reps, device, |x| {
            relu.forward(x.clone() + x)
        }));
        side /= 2;
    }
    let last = model.config.features();
    parts.push(time_part("global average pool", [batch, last, side, side], reps, device, |x: Tensor<4>| {
        x.mean_dim(3).mean_dim(2).flatten::<2>(1, 3)
    }));
    parts.push(time_part("projection head", [batch, last], reps, device, |h| model.embedder.head(h)));
    let labels: Vec<u32> = (0..batch as u32).map(|i| (i / 2) % 6).collect();
    parts.push(time_part("Fourier term + SupCon loss", [batch, crate::train::model::PROJECTION], reps, device, |z| {
        loss::supcon_loss(loss::fourier_features(loss::l2_normalize(z), model.fourier_weight()), &labels, 0.1)
            .reshape([1, 1])
    }));

    // Adam over every parameter, from a real gradient.
    let x = Tensor::<4>::random([batch, 3, 2 * view, 2 * view], burn::tensor::Distribution::Normal(0.0, 1.0), device);
    let mut optim = AdamConfig::new().init();
    let mut m = model.clone();
    let mut times = Vec::new();
    for _ in 0..reps {
        let z = loss::fourier_features(m.embedder.project(x.clone()), 0.5);
        let grads = GradientsParams::from_grads(loss::supcon_loss(z, &labels, 0.1).backward(), &m);
        let t = Instant::now();
        m = optim.step(1e-3, m, grads);
        times.push(t.elapsed().as_secs_f64());
    }
    parts.push(Part {
        name: "Adam step (all parameters)".into(),
        forward: median(times),
        backward: 0.0,
        alternative: false,
    });

    // Batch assembly: tiling, normalisation and augmentation of `batch` samples.
    let mut rng = crate::sim::capture_rng(1, 2);
    let samples: Vec<usize> = (0..batch).map(|i| (i / 2) % set.len()).collect();
    let times = (0..reps)
        .map(|_| {
            let t = Instant::now();
            let b = data::batch(set, Views::Tiled, &samples, Augment::DEFAULT, &mut rng, device);
            std::hint::black_box(b);
            t.elapsed().as_secs_f64()
        })
        .collect();
    parts.push(Part {
        name: "batch assembly + augmentation".into(),
        forward: median(times),
        backward: 0.0,
        alternative: false,
    });
    parts
}

/// The table in Markdown, with each part's share of the sum.
pub fn table(parts: &[Part]) -> String {
    let total: f64 = parts.iter().filter(|p| !p.alternative).map(|p| p.forward + p.backward).sum();
    let mut s = String::from("| part | forward ms | backward ms | share |\n| --- | --- | --- | --- |\n");
    for p in parts {
        let share = if p.alternative {
            "(not in the sum)".to_string()
        } else {
            format!("{:.1} %", 100.0 * (p.forward + p.backward) / total)
        };
        s += &format!("| {} | {:.1} | {:.1} | {share} |\n", p.name, 1e3 * p.forward, 1e3 * p.backward);
    }
    s += &format!("| sum | | | {:.1} ms |\n", 1e3 * total);
    s
}
