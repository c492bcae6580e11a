//! The training convolutions' three products (forward, input gradient,
//! weight gradient) at every convolution of the default encoder, and
//! training batch norm both ways on every convolution's output, on one
//! replica's shard (16 rows of a batch-32 step) over the global rayon pool:
//! `cargo bench -p handcount-net --features train-kernels --bench train_kernels`.
//! The whole step, with the autodiff graph around these, is `step_profile`'s
//! (host/examples).

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use handcount_net::NetConfig;
use handcount_net::train_kernels::batch_norm::{self, NormShape};
use handcount_net::train_kernels::conv::{self, ConvGeometry};

const SHARD: usize = 16;

/// Every convolution of the encoder as `(name, geometry)`, from the default
/// [`NetConfig`]'s widths and view side (the tiled input is twice that).
fn encoder_convolutions() -> Vec<(String, ConvGeometry)> {
    let config = NetConfig::new(6);
    let w = config.widths;
    let mut side = 2 * config.view_size;
    let geometry = |c_in, side, c_out, kernel, stride| ConvGeometry {
        batch: SHARD,
        c_in,
        height: side,
        width: side,
        c_out,
        kernel,
        stride,
        padding: kernel / 2,
    };
    let mut all = vec![("stem".to_string(), geometry(3, side, w[0], 3, 2))];
    side /= 2;
    for b in 0..w.len() - 1 {
        let (ci, co) = (w[b], w[b + 1]);
        all.push((format!("block{}_conv1", b + 1), geometry(ci, side, co, 3, 2)));
        all.push((format!("block{}_conv2", b + 1), geometry(co, side / 2, co, 3, 1)));
        all.push((format!("block{}_shortcut", b + 1), geometry(ci, side, co, 1, 2)));
        side /= 2;
    }
    all
}

/// `n` values in -1..=1, a different spread for each `seed` (the products'
/// time does not depend on them; they only must not be all zero).
fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n).map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0).collect()
}

fn products(c: &mut Criterion) {
    let mut group = c.benchmark_group("train_conv_shard16");
    group.sample_size(20).measurement_time(std::time::Duration::from_secs(2));
    for (name, g) in encoder_convolutions() {
        let (lx, lw, ly) = g.lengths();
        let (x, w, dy) = (values(lx, 1), values(lw, 2), values(ly, 3));
        group.bench_function(BenchmarkId::new("forward", &name), |b| b.iter(|| conv::forward(&g, &x, &w)));
        group.bench_function(BenchmarkId::new("input_grad", &name), |b| b.iter(|| conv::input_grad(&g, &w, &dy)));
        group.bench_function(BenchmarkId::new("weight_grad", &name), |b| b.iter(|| conv::weight_grad(&g, &x, &dy)));
    }
    group.finish();
}

fn norms(c: &mut Criterion) {
    let mut group = c.benchmark_group("train_batch_norm_shard16");
    group.sample_size(20).measurement_time(std::time::Duration::from_secs(2));
    for (name, g) in encoder_convolutions() {
        let s = NormShape { batch: g.batch, channels: g.c_out, pixels: g.out_height() * g.out_width() };
        let n = s.batch * s.channels * s.pixels;
        let (x, dy, gamma, beta) = (values(n, 4), values(n, 5), values(s.channels, 6), values(s.channels, 7));
        let stats = batch_norm::forward(&s, &x, &gamma, &beta, 1e-5);
        group.bench_function(BenchmarkId::new("forward", &name), |b| {
            b.iter(|| batch_norm::forward(&s, &x, &gamma, &beta, 1e-5))
        });
        group.bench_function(BenchmarkId::new("backward", &name), |b| {
            b.iter(|| batch_norm::backward(&s, &x, &gamma, &stats.mean, &stats.variance, 1e-5, &dy))
        });
    }
    group.finish();
}

criterion_group!(benches, products, norms);
criterion_main!(benches);
