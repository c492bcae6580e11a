//! The ONNX export (`handcount export-onnx`): the graph of each shipped blob
//! loads in tract and counts every golden capture as the core does, its
//! logits close to the core's (float accumulation and ONNX's rounding make
//! them not bit for bit).
use handcount::dataset::{self, LoadOptions};
use handcount::eval::inference;
use handcount::quantize;
use std::path::PathBuf;
use tract_onnx::prelude::*;

mod common;

/// The exported graph of `bytes`, loaded and optimized by tract.
fn runnable(bytes: &[u8]) -> std::sync::Arc<TypedRunnableModel> {
    let onnx = quantize::onnx::export(bytes).unwrap();
    tract_onnx::onnx()
        .model_for_read(&mut &onnx[..])
        .expect("tract reads the graph")
        .into_optimized()
        .expect("and optimizes it")
        .into_runnable()
        .expect("and can run it")
}

/// ONNX's logits for one capture's four views.
fn onnx_logits(runnable: &std::sync::Arc<TypedRunnableModel>, views: &[Vec<u8>; 4], side: usize) -> Vec<f32> {
    let views: Vec<u8> = views.iter().flatten().copied().collect();
    let input = tract_ndarray::Array4::from_shape_vec((4, side, side, 3), views).unwrap();
    let out = runnable.run(tvec!(Tensor::from(input).into())).expect("runs");
    out[0].to_plain_array_view::<f32>().unwrap().iter().copied().collect()
}

#[test]
fn the_spatial_head_exports_its_flatten_in_the_blobs_order() {
    // A random network with the spatial head (3 x 3 cells of 8 channels at 24 px).
    let dir = tempfile::tempdir().unwrap();
    let config = handcount::train::model::NetConfig::new(6).with_spatial_channels(Some(8)).with_view_size(24);
    let (_, net, bytes, set) = common::random_blob_of(&config, 24, 7, dir.path());
    assert!(net.layers.iter().any(|l| l.kind == quantize::net::Kind::Flatten));
    let runnable = runnable(&bytes);
    let scale = net.layers.last().unwrap().scale_out;
    let idx: Vec<usize> = (0..set.len()).collect();
    for (i, reference) in idx.iter().zip(quantize::reference_logits(&net, &set, &idx)) {
        let logits = onnx_logits(&runnable, &set.pixels[*i], 24);
        let real: Vec<f32> = reference.iter().map(|&l| l as f32 * scale).collect();
        let range = real.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = logits.iter().zip(&real).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        // A flatten in the wrong order would scramble the head's inputs: far off, not 2 % off.
        assert!(worst <= 0.02 * range.max(1e-3), "capture {i}: ONNX {logits:?}, reference {real:?}");
    }
}

#[test]
fn the_exported_graph_counts_the_golden_captures_like_the_core() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    for shape in ["sphere", "cylinder", "cube"] {
        let bytes = std::fs::read(root.join(format!("models/{shape}.hcm"))).unwrap();
        let model = inference::parse(&bytes).unwrap();
        let net = quantize::blob::from_blob(&bytes).unwrap();
        let scale = net.layers.last().unwrap().scale_out;
        let runnable = runnable(&bytes);
        let set = dataset::load(&root.join("tests/golden").join(shape), &LoadOptions::default()).unwrap();
        let idx: Vec<usize> = (0..set.len()).collect();
        let core = inference::core_logits(&model, &set, &idx).unwrap();
        let side = model.view_side;
        let mut worst_share = 0f32;
        for (i, core) in idx.iter().zip(&core) {
            let logits = onnx_logits(&runnable, &set.pixels[*i], side);
            assert_eq!(logits.len(), model.classes);
            let core_real: Vec<f32> = core.iter().map(|&l| l as f32 * scale).collect();
            let range = core_real.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = logits.iter().zip(&core_real).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let argmax = |v: &[f32]| (0..v.len()).fold(0, |b, j| if v[j] > v[b] { j } else { b });
            assert_eq!(
                argmax(&logits) as u32,
                inference::argmax(core),
                "{shape} {}: ONNX {logits:?}, core {core_real:?}",
                set.rows[*i].capture
            );
            assert!(worst <= 0.02 * range, "{shape} {}: ONNX {logits:?}, core {core_real:?}", set.rows[*i].capture);
            worst_share = worst_share.max(worst / range);
        }
        println!(
            "{shape}: counts equal on {} captures, largest logit difference {:.2} % of the largest logit",
            idx.len(),
            100.0 * worst_share
        );
    }
}
