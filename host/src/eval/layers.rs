//! Where int8 loses the count: each layer of the int8 reference against the
//! folded float network on the same captures (`handcount verify --layers`).
//!
//! The blob holds the network after cross-layer range equalization
//! ([`crate::quantize::float::FloatNet::equalize`]): every channel of an
//! activation is scaled by a positive factor `s_c` and the next layer's
//! inputs by `1 / s_c`, which leaves the function unchanged but puts the
//! int8 activations in another basis than the float model's. So each
//! channel's factor is recovered first, by least squares over the captures
//! (`a_c = sum(q f) / sum(f f)`, 1 where nothing was equalized), and the
//! int8 activations are compared, and fed to the float layers after a hand-over,
//! as `q / a_c`.

use crate::dataset::Dataset;
use crate::quantize::float::{Activation, FloatNet, Trace, tiled_input};
use crate::quantize::net::QuantNet;
use rayon::prelude::*;

/// The figures of [`layer_errors`].
pub struct LayerReport {
    /// For each tensor where int8 can hand over to float
    /// ([`crate::quantize::graph::Graph::handovers`]: the stem, each block's
    /// output, the pool, the hidden dense layers' outputs, `z'`, and the
    /// logits themselves), by name: the share of captures whose count, int8 up to
    /// it and float after it, is the float network's count.
    pub hybrid: Vec<(String, f64)>,
    /// For each traced tensor: the relative RMS error `||q / a - f|| / ||f||`,
    /// pooled over the captures.
    pub relative_rms: Vec<(String, f64)>,
}

/// One capture's float trace and int8 trace (dequantized, in graph order).
struct Pair {
    float: Trace,
    int8: Vec<Vec<f32>>,
    int8_logits: Vec<i32>,
}

/// [`LayerReport`] of `net` (the int8 network) against `float` on the
/// captures `idx` of `set`; an error when the two are not the same network.
pub fn layer_errors(
    float: &FloatNet,
    net: &QuantNet,
    set: &Dataset,
    idx: &[usize],
) -> Result<LayerReport, crate::quantize::QuantizeError> {
    let graph = float.graph(set.size as usize);
    graph.check().map_err(crate::quantize::QuantizeError::Mismatch)?;
    if net.graph().names() != graph.names() || net.view_side != set.size as usize {
        return Err(crate::quantize::QuantizeError::Mismatch(format!(
            "the blob ({} tensors at {} px) is not the float network ({} tensors at {} px)",
            net.graph().tensors.len(),
            net.view_side,
            graph.tensors.len(),
            set.size
        )));
    }
    let pairs: Vec<Pair> = idx
        .par_iter()
        .map(|&i| {
            let (int8_logits, int8) = crate::quantize::reference::trace(net, &set.pixels[i]);
            Pair { float: float.trace(&tiled_input(&set.pixels[i], set.size as usize)), int8, int8_logits }
        })
        .collect();
    let Some(first) = pairs.first() else { return Ok(LayerReport { hybrid: vec![], relative_rms: vec![] }) };
    let names = graph.names();
    let tensors = names.len().min(first.int8.len()).min(first.float.tensors.len());
    // Channels of each traced tensor (a map's last dimension, a vector's length).
    let channels: Vec<usize> = graph.tensors.iter().map(|t| t.channels).collect();
    let scales: Vec<Vec<f64>> = (0..tensors)
        .map(|t| {
            let c = channels[t];
            let (mut qf, mut ff) = (vec![0.0f64; c], vec![0.0f64; c]);
            for p in &pairs {
                for (j, (q, f)) in p.int8[t].iter().zip(&p.float.tensors[t]).enumerate() {
                    qf[j % c] += (*q as f64) * (*f as f64);
                    ff[j % c] += (*f as f64) * (*f as f64);
                }
            }
            qf.iter().zip(&ff).map(|(qf, ff)| if *ff > 1e-12 && *qf > 0.0 { qf / ff } else { 1.0 }).collect()
        })
        .collect();
    let unscaled = |t: usize, q: &[f32]| -> Vec<f32> {
        let c = channels[t];
        q.iter().enumerate().map(|(j, q)| (*q as f64 / scales[t][j % c]) as f32).collect()
    };
    let argmax = |v: &[f32]| (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b });
    let (handovers, logits) = (graph.handovers(), graph.logits());
    let agreement: Vec<Vec<bool>> = pairs
        .par_iter()
        .map(|p| {
            let want = argmax(p.float.logits());
            handovers
                .iter()
                .map(|&t| {
                    if t == logits {
                        return super::inference::argmax(&p.int8_logits) as usize == want;
                    }
                    let x = Activation::of(&graph, t, unscaled(t, &p.int8[t]));
                    argmax(float.run_from(graph.tensors[t].layer + 1, x).logits()) == want
                })
                .collect()
        })
        .collect();
    let hybrid = handovers
        .iter()
        .enumerate()
        .map(|(k, &t)| (names[t].clone(), agreement.iter().filter(|h| h[k]).count() as f64 / agreement.len() as f64))
        .collect();
    let relative_rms = (0..tensors)
        .map(|t| {
            let (mut err, mut norm) = (0.0f64, 0.0f64);
            for p in &pairs {
                for (q, f) in unscaled(t, &p.int8[t]).iter().zip(&p.float.tensors[t]) {
                    err += ((q - f) as f64).powi(2);
                    norm += (*f as f64).powi(2);
                }
            }
            (names[t].clone(), (err / norm.max(1e-30)).sqrt())
        })
        .collect();
    Ok(LayerReport { hybrid, relative_rms })
}
