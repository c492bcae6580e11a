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
//! int8 activations are compared, and fed to the float layers after a cut,
//! as `q / a_c`.

use crate::dataset::Dataset;
use crate::quantize::float::{FloatNet, Map, Trace, TraceOrder, tiled_input};
use crate::quantize::net::QuantNet;
use rayon::prelude::*;

/// The figures of [`layer_errors`].
pub struct LayerReport {
    /// For each cut ([`CUTS`]): the share of captures whose count, int8 up to
    /// the cut and float after it, is the float network's count.
    pub hybrid: Vec<(&'static str, f64)>,
    /// For each traced layer: the relative RMS error `||q / a - f|| / ||f||`,
    /// pooled over the captures.
    pub relative_rms: Vec<(String, f64)>,
}

/// Cuts of [`LayerReport::hybrid`], in order: the stem, each block's output,
/// the pool, `z'`, and the int8 logits themselves.
pub const CUTS: [&str; 7] = ["the stem", "block 1", "block 2", "block 3", "the pool", "z'", "the logits"];

/// One capture's float trace and int8 trace (dequantized, in [`TraceOrder`]).
struct Pair {
    float: Trace,
    int8: Vec<Vec<f32>>,
    int8_logits: Vec<i32>,
}

/// [`LayerReport`] of `net` (the int8 network) against `float` on the
/// captures `idx` of `set`.
pub fn layer_errors(float: &FloatNet, net: &QuantNet, set: &Dataset, idx: &[usize]) -> LayerReport {
    let order = TraceOrder { blocks: float.blocks.len() };
    let pairs: Vec<Pair> = idx
        .par_iter()
        .map(|&i| {
            let (int8_logits, int8) = crate::quantize::reference::trace(net, &set.pixels[i]);
            Pair { float: float.trace(&tiled_input(&set.pixels[i], set.size as usize)), int8, int8_logits }
        })
        .collect();
    let Some(first) = pairs.first() else { return LayerReport { hybrid: vec![], relative_rms: vec![] } };
    let names: Vec<String> = first.float.layers().into_iter().map(|(name, _)| name).collect();
    // Each capture's float tensors, in the trace order.
    let float_layers: Vec<Vec<&[f32]>> =
        pairs.iter().map(|p| p.float.layers().into_iter().map(|(_, t)| t).collect()).collect();
    let layers = names.len().min(first.int8.len());
    // Channels of each traced tensor (a map's last dimension, a vector's length).
    let channels: Vec<usize> = net.traced_layers().iter().map(|&(_, c)| c).collect();
    let scales: Vec<Vec<f64>> = (0..layers)
        .map(|l| {
            let c = channels[l];
            let (mut qf, mut ff) = (vec![0.0f64; c], vec![0.0f64; c]);
            for (p, f) in pairs.iter().zip(&float_layers) {
                for (j, (q, f)) in p.int8[l].iter().zip(f[l]).enumerate() {
                    qf[j % c] += (*q as f64) * (*f as f64);
                    ff[j % c] += (*f as f64) * (*f as f64);
                }
            }
            qf.iter().zip(&ff).map(|(qf, ff)| if *ff > 1e-12 && *qf > 0.0 { qf / ff } else { 1.0 }).collect()
        })
        .collect();
    let unscaled = |l: usize, q: &[f32]| -> Vec<f32> {
        let c = channels[l];
        q.iter().enumerate().map(|(j, q)| (*q as f64 / scales[l][j % c]) as f32).collect()
    };
    let argmax = |v: &[f32]| (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b });
    let agreement: Vec<Vec<bool>> = pairs
        .par_iter()
        .map(|p| {
            let want = argmax(&p.float.logits);
            let mut agree = vec![];
            // Cut after the stem (block 0's input) or after block b - 1.
            for b in 0..=float.blocks.len() {
                let l = if b == 0 { TraceOrder::STEM } else { order.block_out(b - 1) };
                let mut h = p.float.clone();
                let y =
                    Map { side: side_of(float, set.size as usize, b), c: channels[l], data: unscaled(l, &p.int8[l]) };
                float.blocks_from(b, y, &mut h);
                agree.push(argmax(&h.logits) == want);
            }
            let mut a = p.float.clone();
            float.head(unscaled(order.pool(), &p.int8[order.pool()]), &mut a);
            let mut z = p.float.clone();
            float.classify(unscaled(order.z_prime(), &p.int8[order.z_prime()]), &mut z);
            agree.extend([
                argmax(&a.logits) == want,
                argmax(&z.logits) == want,
                super::inference::argmax(&p.int8_logits) as usize == want,
            ]);
            agree
        })
        .collect();
    let hybrid = CUTS
        .iter()
        .enumerate()
        .map(|(k, &cut)| (cut, agreement.iter().filter(|h| h[k]).count() as f64 / agreement.len() as f64))
        .collect();
    let relative_rms = (0..layers)
        .map(|l| {
            let (mut err, mut norm) = (0.0f64, 0.0f64);
            for (p, f) in pairs.iter().zip(&float_layers) {
                for (q, f) in unscaled(l, &p.int8[l]).iter().zip(f[l]) {
                    err += ((q - f) as f64).powi(2);
                    norm += (*f as f64).powi(2);
                }
            }
            (names[l].clone(), (err / norm.max(1e-30)).sqrt())
        })
        .collect();
    LayerReport { hybrid, relative_rms }
}

/// Side of block `b`'s input map (`b = 0`: the stem's output) at `view_side`.
fn side_of(float: &FloatNet, view_side: usize, b: usize) -> usize {
    let mut side = float.stem.out_side(2 * view_side);
    for block in &float.blocks[..b] {
        side = block.conv2.out_side(block.conv1.out_side(side));
    }
    side
}
