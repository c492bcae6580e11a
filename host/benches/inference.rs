//! One four-view inference: the no_std int8 core (views put in, planned
//! layers run, logits) with every kernel set this CPU runs (portable, AVX2,
//! AVX-512 VNNI), beside the same network in f32 with Burn (flex, batch 1),
//! and the same int8 network exported to ONNX (`handcount export-onnx`) run
//! by tract, on the shipped sphere model and a golden capture, in one run.
//!
//!     RAYON_NUM_THREADS=1 cargo bench -p handcount --bench inference
//!
//! (one thread: the wrist module runs one inference at a time on one core).

use burn::prelude::*;
use criterion::{Criterion, criterion_group, criterion_main};
use handcount::dataset::{self, LoadOptions};
use handcount::train::{Backend, data, load_model};
use handcount_core::View;
use handcount_core::forward::Kernels;
use std::hint::black_box;
use std::path::PathBuf;

fn inference(c: &mut Criterion) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let bytes = std::fs::read(root.join("models/sphere.hcm")).expect("models/sphere.hcm");
    let model = handcount::eval::inference::parse(&bytes).expect("parses");
    let set = dataset::load(&root.join("tests/golden/sphere"), &LoadOptions::default()).expect("golden captures");
    let views = &set.pixels[3];
    let mut arena = Box::new(handcount_core::forward::Arena::new());
    let packed = handcount::eval::inference::packed_weights(&model).expect("packs");

    let mut group = c.benchmark_group("one_capture_64px");
    group.sample_size(30);
    for k in Kernels::available() {
        let plan = handcount::eval::inference::plan(&model, k, &packed).expect("plans");
        group.bench_function(format!("core_int8_{}", k.name().replace('-', "_")), |b| {
            b.iter(|| {
                arena.clear();
                for v in View::ALL {
                    arena.put_view(&plan, v, &views[v.index()]).unwrap();
                }
                black_box(arena.infer(&plan).unwrap())
            })
        });
    }

    {
        use tract_onnx::prelude::*;
        let onnx = handcount::quantize::onnx::export(&bytes).expect("exports");
        let tract = tract_onnx::onnx()
            .model_for_read(&mut &onnx[..])
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .expect("tract runs the exported graph");
        let side = model.view_side;
        let flat: Vec<u8> = views.iter().flatten().copied().collect();
        let input: Tensor = tract_ndarray::Array4::from_shape_vec((4, side, side, 3), flat).unwrap().into();
        group.bench_function("tract_onnx_qdq_int8", |b| {
            b.iter(|| black_box(tract.run(tvec!(input.clone().into())).unwrap()))
        });
    }

    let float_path = root.join("models/sphere/model.bpk");
    let device = Backend::Flex.device();
    let float = load_model(&float_path, &device).expect("float model").valid();
    let inner = device.clone().inner();
    let mut rng = handcount::sim::capture_rng(0, 0);
    group.bench_function("burn_f32_flex_batch1", |b| {
        b.iter(|| {
            let x = data::batch(&set, data::Views::Tiled, &[3], data::Augment::NONE, &mut rng, &inner);
            black_box(float.forward(x).into_data())
        })
    });
    group.finish();
    println!("network: {} multiply-accumulates per capture", float.config.macs(128));
}

criterion_group!(benches, inference);
criterion_main!(benches);
