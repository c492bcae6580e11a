//! Simulator throughput: four-view 64x64 captures simulated and written to
//! disk in the capture format, on all cores (rayon), per shape with the
//! paper's count distribution. `cargo bench -p handcount --bench simulate`.

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use handcount::dataset::simulate_to_dir;
use handcount::sim::{CountSpec, ObjectShape, SimConfig};
use indicatif::ProgressBar;

const CAPTURES: usize = 200;

fn simulate(c: &mut Criterion) {
    let mut group = c.benchmark_group("simulate_write_64px");
    group.sample_size(10);
    group.throughput(Throughput::Elements(CAPTURES as u64));
    for shape in ObjectShape::ALL {
        let mut seed = 0;
        group.bench_function(shape.name(), |b| {
            // A fresh folder per run, made and removed outside the timed part.
            b.iter_batched(
                || tempfile::tempdir().expect("temp dir"),
                |dir| {
                    seed += 1;
                    let config =
                        SimConfig { shape, n: CAPTURES, seed, counts: CountSpec::Paper, ..SimConfig::default() };
                    simulate_to_dir(&config, dir.path(), &ProgressBar::hidden()).expect("simulate");
                    dir
                },
                BatchSize::PerIteration,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, simulate);
criterion_main!(benches);
