//! The no_std core against the host's reference forward pass, bit for bit:
//! on the golden vectors committed under `tests/golden/` for every shipped
//! blob in `models/`, and on freshly quantized random networks.

use handcount::dataset::{self, LoadOptions};
use handcount::eval::inference;
use handcount::quantize::{self, blob, float::FloatNet, int8::Calibration, reference};
use handcount::research::budget;
use handcount::sim::ObjectShape;
use handcount::train::{Backend, model::NetConfig};
use handcount_core::View;
use handcount_core::forward::Arena;
use std::path::PathBuf;

mod common;
use common::{random_blob, random_blob_of};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn shipped_blobs_reproduce_their_golden_logits_in_the_core_and_the_reference() {
    let mut checked = 0;
    for shape in ObjectShape::ALL {
        let blob_path = root().join("models").join(format!("{}.hcm", shape.name()));
        let golden_dir = root().join("tests/golden").join(shape.name());
        let bytes =
            std::fs::read(&blob_path).unwrap_or_else(|e| panic!("{}: a shipped blob: {e}", blob_path.display()));
        let model = inference::parse(&bytes).expect("the shipped blob parses");
        let net = blob::from_blob(&bytes).expect("the host reads it too");
        // The writer on the core's layout writes the shipped bytes back from
        // what the documentation-written reader read.
        assert!(blob::to_blob(&net).unwrap() == bytes, "{}: the writer reproduces the shipped blob", shape.name());
        let set = dataset::load(&golden_dir, &LoadOptions { size: model.view_side as u32, ..LoadOptions::default() })
            .expect("golden captures load");
        let golden: serde_json::Value =
            serde_json::from_slice(&std::fs::read(golden_dir.join("logits.json")).unwrap()).unwrap();
        let idx: Vec<usize> = (0..set.len()).collect();
        let core = inference::core_logits(&model, &set, &idx).unwrap();
        let mut arena = Box::new(Arena::new());
        let packed = inference::packed_weights(&model).unwrap();
        let plans: Vec<_> =
            common::kernel_sets().into_iter().map(|k| inference::plan(&model, k, &packed).unwrap()).collect();
        for (i, row) in set.rows.iter().enumerate() {
            let want: Vec<i32> = serde_json::from_value(golden["logits"][&row.capture].clone()).unwrap();
            assert_eq!(core[i], want, "{}: core on {}", shape.name(), row.capture);
            // Every kernel set this CPU runs (portable, AVX2, AVX-512 VNNI).
            for plan in &plans {
                for v in View::ALL {
                    arena.put_view(plan, v, &set.pixels[i][v.index()]).unwrap();
                }
                let l = arena.infer(plan).unwrap();
                assert_eq!(l.values[..], want[..], "{}: {:?} on {}", shape.name(), plan.kernels(), row.capture);
            }
            assert_eq!(
                reference::forward(&net, &set.pixels[i]),
                want,
                "{}: reference on {}",
                shape.name(),
                row.capture
            );
            checked += 1;
        }
    }
    assert!(checked >= 12, "golden vectors for at least two shipped models ({checked} captures)");
}

#[test]
fn random_networks_run_bit_exact_in_the_core() {
    // The last one of other widths and classes: the host's layer list, its
    // wiring and the blob follow the network's config, nothing else to change.
    let other = NetConfig::new(5).with_widths([8, 16, 24, 40]).with_hidden(24);
    // The spatial head (1x1 narrowing, flatten): 3 x 3 cells at 24 px, 4 x 4
    // at 32 (its head's width follows the view size, so the config says it).
    let spatial = |view| NetConfig::new(6).with_spatial_channels(Some(8)).with_view_size(view);
    // A deeper encoder: stride-1 blocks after the first and third down blocks.
    let deeper = NetConfig::new(6).with_widths([8, 12, 16, 16]).with_extra_blocks(Some([1, 0, 2]));
    for (view, seed, config) in [
        (16, 1, NetConfig::new(6)),
        (24, 2, NetConfig::new(6)),
        (32, 3, other),
        (24, 4, spatial(24)),
        (32, 5, spatial(32)),
        (24, 6, deeper),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (_, q, bytes, set) = random_blob_of(&config, view, seed, dir.path());
        assert_eq!((q.classes, q.layers[0].c_out), (config.classes, config.widths[0]));
        let blocks = q.layers.iter().filter(|l| l.kind == handcount_core::blob::LayerKind::Shortcut).count();
        assert_eq!(blocks, 3 + config.depth().iter().sum::<usize>());
        let model = inference::parse(&bytes).unwrap();
        assert_eq!(blob::from_blob(&bytes).unwrap(), q, "the blob round-trips through the host reader");
        let idx: Vec<usize> = (0..set.len()).collect();
        let reference = quantize::reference_logits(&q, &set, &idx);
        for kernels in common::kernel_sets() {
            let core = inference::core_logits_with(&model, &set, &idx, kernels).unwrap();
            let bad = quantize::mismatches(&idx, &core, &reference);
            assert!(
                bad.is_empty(),
                "{view} px, {kernels:?}: {} of {} differ, first {:?}",
                bad.len(),
                idx.len(),
                bad.first()
            );
        }
    }
}

/// A network with more output channels in all than the plan holds is refused
/// with the layer where it overflows, for every kernel set: never cut short.
#[test]
fn a_network_wider_than_the_plan_is_refused_not_cut() {
    use handcount::eval::inference::CoreError;
    use handcount_core::forward::{PLAN_CHANNELS, PlanError};
    let config = NetConfig::new(6).with_widths([64, 128, 128, 128]).with_extra_blocks(Some([1, 1, 1]));
    let dir = tempfile::tempdir().unwrap();
    let (_, q, bytes, _) = random_blob_of(&config, 16, 7, dir.path());
    // Per-channel values: every layer but a flatten has them.
    let channels = |layers: &[handcount::quantize::net::QuantLayer]| -> usize {
        layers.iter().filter(|l| l.kind != handcount_core::blob::LayerKind::Flatten).map(|l| l.c_out).sum()
    };
    assert!(channels(&q.layers) > PLAN_CHANNELS, "{} channels", channels(&q.layers));
    let model = inference::parse(&bytes).unwrap();
    let packed = inference::packed_weights(&model).unwrap();
    for kernels in common::kernel_sets() {
        match inference::plan(&model, kernels, &packed) {
            Err(CoreError::Plan { source: PlanError::TooManyChannels(layer), .. }) => {
                let (before, upto) = (channels(&q.layers[..layer as usize]), channels(&q.layers[..=layer as usize]));
                assert!(
                    before <= PLAN_CHANNELS && upto > PLAN_CHANNELS,
                    "{kernels:?}: layer {layer}, {before} -> {upto}"
                );
            }
            other => panic!("{kernels:?}: {:?}", other.map(|_| "planned")),
        }
    }
}

#[test]
fn the_int8_network_follows_the_float_network() {
    // Not bit for bit, but close: the dequantized int8 logits stay within a
    // few per cent of the float network's on captures it was calibrated near.
    let dir = tempfile::tempdir().unwrap();
    let (net, q, _, set) = random_blob(32, 4, dir.path());
    let scale = q.layers.last().unwrap().scale_out;
    for i in 0..set.len() {
        let float = handcount::quantize::float::tiled_input(&set.pixels[i], 32);
        let want = net.trace(&float).logits().to_vec();
        let got: Vec<f32> = reference::forward(&q, &set.pixels[i]).iter().map(|&l| l as f32 * scale).collect();
        let err = want.iter().zip(&got).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        let norm = want.iter().map(|a| a * a).sum::<f32>().sqrt();
        assert!(err <= 0.05 * norm + 1e-3, "capture {i}: float {want:?} int8 {got:?}");
    }
}

#[test]
fn empirical_bias_correction_shrinks_the_mean_offsets() {
    // Each channel's mean through the int8 pipeline moves towards the float
    // network's, with and without equalization, and the export keeps the
    // sweep that came closest.
    let dir = tempfile::tempdir().unwrap();
    let (net, _, _, set) = random_blob(16, 5, dir.path());
    for equalize in [0.0, 0.5] {
        let options = Calibration { captures: 16, bias_passes: 2, equalize, ..Calibration::default() };
        let e = quantize::export(&net, &set, &options, &[], None).unwrap();
        let o = &e.bias_offsets;
        assert_eq!(o.len(), 3);
        assert!(o[1] < 0.8 * o[0], "equalize {equalize}: largest offsets per sweep {o:?}");
        // The kept biases are the best sweep's: recomputing from scratch
        // with that many sweeps gives the same network.
        let kept = (0..3).min_by(|a, b| o[*a].total_cmp(&o[*b])).unwrap();
        let again = Calibration { bias_passes: kept, ..options };
        assert_eq!(quantize::export(&net, &set, &again, &[], None).unwrap().net, e.net, "equalize {equalize}");
    }
}

#[test]
fn the_error_budget_emulates_the_integer_pipeline() {
    // With every part rounded, the float emulation of the int8 network's
    // rounding gives about the logit error the integer reference has.
    let dir = tempfile::tempdir().unwrap();
    let (net, _, _, set) = random_blob(16, 6, dir.path());
    let options = Calibration { captures: 8, bias_passes: 1, equalize: 0.0, ..Calibration::default() };
    let q = quantize::export(&net, &set, &options, &[], None).unwrap().net;
    let scale = q.layers.last().unwrap().scale_out as f64;
    let mut mse = 0.0;
    for views in &set.pixels {
        let want = net.trace(&handcount::quantize::float::tiled_input(views, 16)).logits().to_vec();
        for (a, b) in want.iter().zip(reference::forward(&q, views)) {
            mse += (*a as f64 - b as f64 * scale).powi(2);
        }
    }
    mse /= (set.len() * q.classes) as f64;
    let corrected = budget::with_int8_biases(&net, &q).unwrap();
    let idx: Vec<usize> = (0..set.len()).collect();
    let parts = budget::error_budget(&net, &corrected, &q.grid(), &set, &idx).unwrap();
    assert_eq!(parts.len(), 1 + 12 + 12 + 1, "weights, each tensor, all but each, all");
    let all = parts.last().unwrap().1;
    assert!(all > 0.7 * mse && all < 1.4 * mse, "emulated {all}, integer pipeline {mse}");
    assert!(parts.iter().all(|(_, e)| e.is_finite() && *e >= 0.0) && parts[0].1 > 0.0, "{parts:?}");
}

#[test]
fn requantization_agrees_on_ties_extremes_and_a_sweep() {
    use handcount_core::quant::Requant;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let specials = [0, 1, -1, 2, -2, 3, -3, i32::MAX, i32::MIN, i32::MAX - 1, i32::MIN + 1, 1 << 24, -(1 << 24)];
    let mut cases = 0;
    for n in 1..=62u8 {
        for m in [0, 1 << 30, (1 << 30) + 1, i32::MAX, 1_518_500_250] {
            for &a in &specials {
                let core = Requant { m, n }.rescale(a);
                assert_eq!(core, reference::rescale(a as i64, (m, n)), "a {a} m {m} n {n}");
                cases += 1;
            }
            for _ in 0..20 {
                let a = next() as i32;
                assert_eq!(Requant { m, n }.rescale(a), reference::rescale(a as i64, (m, n)), "a {a} m {m} n {n}");
            }
        }
    }
    assert!(cases > 3000);
}

#[test]
fn the_fourier_stage_agrees_with_the_reference() {
    let mut q = [0i8; 128];
    for seed in 0..200u32 {
        for (i, v) in q.iter_mut().enumerate() {
            *v = ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed * 97) >> 24) as u8 as i8;
        }
        let zp = (seed % 11) as i32 - 5;
        let out = [1.0 / 127.0, 0.003, 0.0011][seed as usize % 3];
        let core = handcount_core::fourier::classifier_input(&q, 0.013, zp, 0.5, out);
        assert_eq!(core.to_vec(), reference::classifier_input(&q, 0.013, zp, 0.5, out), "seed {seed}");
    }
}

/// `verify --layers`' analysis on a shipped model: the int8 network's count
/// agrees with the float one's at every hand-over on the golden captures (where the
/// blob and the float model agree), and no layer drifts far once the blob's
/// range equalization is undone.
#[test]
fn the_layer_analysis_of_a_shipped_model_finds_int8_close_to_float() {
    let bytes = std::fs::read(root().join("models/sphere.hcm")).unwrap();
    let net = blob::from_blob(&bytes).unwrap();
    let device = Backend::Flex.device();
    // The blob carries the model's own scores (no prior folded in): so does the float model.
    let bpk = root().join("models/sphere/model.bpk");
    let (config, _) = handcount::train::trained_run(&bpk).unwrap();
    let float = handcount::train::load_with_prior(&bpk, &config, None, Some(ObjectShape::Sphere), &device);
    let float = FloatNet::fold(&float.unwrap());
    let set = dataset::load(&root().join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let idx: Vec<usize> = (0..set.len()).collect();
    let report = handcount::eval::layers::layer_errors(&float, &net, &set, &idx).unwrap();
    let handovers: Vec<&str> = report.hybrid.iter().map(|(c, _)| c.as_str()).collect();
    // The deeper encoder (`--depth 1,1,1`): a block at stride 1 after each down block.
    let blocks = ["block1.out", "block2.out", "block3.out", "block4.out", "block5.out", "block6.out"];
    assert_eq!(handovers, [&["stem"][..], &blocks, &["pool", "head1", "z'", "fc1", "logits"]].concat());
    for (tensor, share) in &report.hybrid {
        assert!(*share >= 5.0 / 6.0, "int8 to {tensor}: {share}");
    }
    assert!(!report.relative_rms.is_empty());
    for (layer, err) in &report.relative_rms {
        // Compared in the float basis (equalization undone): a few per cent.
        // In the equalized basis the maps differed by 25-51 %.
        assert!(err.is_finite() && *err < 0.1, "{layer}: {err}");
    }
}

/// The wrist's time budget, in multiply-accumulates per inference: 1.5 ms
/// of the core on one AVX2 core at the 40 GMAC/s its kernels reach there
/// (docs/lab/depth.md), 60 M. Every shipped blob fits it (the
/// default network's own bound, 25 M, is `training.rs`'s).
const MAC_BUDGET: u64 = 60_000_000;

#[test]
fn every_shipped_blob_fits_the_wrists_time_budget() {
    for shape in ObjectShape::ALL {
        let bytes = std::fs::read(root().join(format!("models/{}.hcm", shape.name()))).unwrap();
        let model = inference::parse(&bytes).unwrap();
        let plan = inference::plan(&model, handcount_core::forward::Kernels::Portable, &[]).unwrap();
        let macs = plan.macs();
        assert!(macs <= MAC_BUDGET, "{}: {macs} multiply-accumulates, over the {MAC_BUDGET} budget", shape.name());
    }
}
