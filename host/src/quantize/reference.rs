//! The slow, obvious int8 forward pass, one function per op, written from the
//! numeric contract in `handcount_core::quant` (not from the core's kernels).
//! It works on [`QuantNet`] directly, before any blob exists, so the core's
//! parse of the blob is under test too. Wide integers (i128) everywhere, so
//! nothing here can wrap where the contract does not say so.

use super::net::{Kind, QuantLayer, QuantNet, Statistics};
use handcount_core::blob::Measured;

/// `(a * m + 2^(n-1)) >> n`, saturated to i32.
pub fn rescale(a: i64, (m, n): (i32, u8)) -> i32 {
    let wide = (a as i128 * m as i128 + (1i128 << (n - 1))) >> n;
    wide.clamp(i32::MIN as i128, i32::MAX as i128) as i32
}

/// `clamp(zp_out + rescale(acc), lo, 127)`, `lo` = zp_out after a ReLU.
fn to_i8(acc: i64, rq: (i32, u8), zp_out: i32, relu: bool) -> i8 {
    let lo = if relu { zp_out } else { -128 };
    (zp_out as i64 + rescale(acc, rq) as i64).clamp(lo as i64, 127) as i8
}

/// An int8 map, channels innermost.
#[derive(Clone, Debug)]
struct Map {
    side: usize,
    c: usize,
    zp: i32,
    q: Vec<i8>,
}

/// Exact accumulators of a convolution with zero padding (padding taps hold
/// the real value 0 and contribute nothing).
fn conv_acc(x: &Map, l: &QuantLayer) -> (usize, Vec<i64>) {
    let pad = l.k / 2;
    let out_side = (x.side + 2 * pad - l.k) / l.stride + 1;
    let mut acc = vec![0i64; out_side * out_side * l.c_out];
    for oy in 0..out_side {
        for ox in 0..out_side {
            for co in 0..l.c_out {
                let mut a = l.bias[co] as i64;
                for ky in 0..l.k {
                    for kx in 0..l.k {
                        let iy = (oy * l.stride + ky) as i64 - pad as i64;
                        let ix = (ox * l.stride + kx) as i64 - pad as i64;
                        if iy < 0 || ix < 0 || iy >= x.side as i64 || ix >= x.side as i64 {
                            continue;
                        }
                        for ci in 0..l.c_in {
                            let xv = x.q[(iy as usize * x.side + ix as usize) * x.c + ci] as i64 - x.zp as i64;
                            let w = l.weights[((co * l.k + ky) * l.k + kx) * l.c_in + ci] as i64;
                            a += xv * w;
                        }
                    }
                }
                acc[(oy * out_side + ox) * l.c_out + co] = a;
            }
        }
    }
    (out_side, acc)
}

fn dense_acc(x: &[i8], zp: i32, l: &QuantLayer) -> Vec<i64> {
    (0..l.c_out)
        .map(|co| {
            l.bias[co] as i64
                + (0..l.c_in).map(|ci| (x[ci] as i64 - zp as i64) * l.weights[co * l.c_in + ci] as i64).sum::<i64>()
        })
        .collect()
}

/// Steps 1-6 of the contract's f32 stage.
pub fn classifier_input(q: &[i8], scale: f32, zp: i32, w1: f32, out_scale: f32) -> Vec<i8> {
    fn unit(v: &mut [f32]) {
        let mut ss = 0.0f32;
        for x in v.iter() {
            ss += x * x;
        }
        let norm = ss.sqrt().max(1e-12);
        for x in v.iter_mut() {
            *x /= norm;
        }
    }
    let mut z: Vec<f32> = q.iter().map(|&q| (q as i32 - zp) as f32 * scale).collect();
    unit(&mut z);
    let mut buf: [f32; 128] = z.clone().try_into().expect("the projection has 128 values");
    let x = microfft::real::rfft_128(&mut buf);
    let mut f = vec![0.0f32; 128];
    f[0] = x[0].re.abs();
    f[64] = x[0].im.abs();
    for k in 1..64 {
        let m = (x[k].re * x[k].re + x[k].im * x[k].im).sqrt();
        f[k] = m;
        f[128 - k] = m;
    }
    for v in &mut f {
        *v /= 11.313708f32;
    }
    let mut u: Vec<f32> = z.iter().zip(&f).map(|(z, f)| z + w1 * f).collect();
    unit(&mut u);
    u.iter().map(|v| (v / out_scale).round().clamp(-127.0, 127.0) as i8).collect()
}

/// The tiled int8 input of four RGB8 views: `q = v - 128`.
pub fn input(views: &[Vec<u8>; 4], side: usize) -> Vec<i8> {
    let full = 2 * side;
    let mut q = vec![0i8; full * full * 3];
    for v in handcount_core::View::ALL {
        let (col, row) = v.tile();
        for y in 0..side {
            for x in 0..side {
                for ch in 0..3 {
                    q[((row * side + y) * full + col * side + x) * 3 + ch] =
                        (views[v.index()][(y * side + x) * 3 + ch] as i32 - 128) as i8;
                }
            }
        }
    }
    q
}

/// The i32 logits of one capture.
pub fn forward(net: &QuantNet, views: &[Vec<u8>; 4]) -> Vec<i32> {
    run(net, views, None).logits
}

/// What one reference pass gives.
pub struct Out {
    pub logits: Vec<i32>,
    /// The classifier input `q'` (int8 at the classifier input scale).
    pub classifier_input: Vec<i8>,
    /// The pooled encoder features (the global average pool's int8 output;
    /// empty for a network without a pool).
    pub pooled: Vec<i8>,
    /// Where the net carries familiarity statistics: the least weighted
    /// squared distance from the vector they measure to a count's centroid
    /// (the contract's "Familiarity").
    pub distance: Option<i32>,
}

/// The logits, the classifier input and the familiarity distance.
pub fn forward_all(net: &QuantNet, views: &[Vec<u8>; 4]) -> Out {
    run(net, views, None)
}

/// The contract's familiarity distance of `v`:
/// `min over k of ((sum over i of (v[i] - c[k][i])^2 * w[k][i]) >> 14)`, the
/// sum exact (here in i128), every weight `2^14` where the statistics have
/// none (z').
pub fn distance(v: &[i8], stats: &Statistics) -> i32 {
    const UNIT: i128 = 1 << 14;
    let weight = |k: usize, i: usize| stats.weights.get(k).map_or(UNIT, |w| w[i] as i128);
    (0..stats.centroids.len())
        .map(|k| {
            let c = &stats.centroids[k];
            let sum: i128 = (0..v.len().min(c.len()))
                .map(|i| {
                    let d = v[i] as i128 - c[i] as i128;
                    d * d * weight(k, i)
                })
                .sum();
            // Floor division by 2^14 (the sum is never negative).
            (sum / UNIT) as i32
        })
        .min()
        .unwrap_or(0)
}

/// The logits and every layer's output in real units (`(q - zp) * scale`): each
/// convolution (a block's second one after its shortcut), the pool, each dense
/// layer, the classifier input z' and the logits, in the order of
/// [`super::graph::Graph`].
pub fn trace(net: &QuantNet, views: &[Vec<u8>; 4]) -> (Vec<i32>, Vec<Vec<f32>>) {
    let mut t = vec![];
    let logits = run(net, views, Some(&mut t)).logits;
    (logits, t)
}

fn run(net: &QuantNet, views: &[Vec<u8>; 4], mut trace: Option<&mut Vec<Vec<f32>>>) -> Out {
    let (mut far, mut z, mut pooled) = (None, vec![], vec![]);
    let mut record = |q: &[i8], zp: i32, scale: f32| {
        if let Some(t) = trace.as_mut() {
            t.push(q.iter().map(|&q| (q as i32 - zp) as f32 * scale).collect());
        }
    };
    let mut x = Map { side: 2 * net.view_side, c: 3, zp: net.input_zero_point, q: input(views, net.view_side) };
    let mut shortcut: Option<(usize, Map)> = None;
    let mut vector: Vec<i8> = vec![];
    let mut vector_zp = 0;
    for (i, l) in net.layers.iter().enumerate() {
        match l.kind {
            Kind::Shortcut => shortcut = Some((i, x.clone())),
            Kind::Conv => {
                let (side, mut acc) = conv_acc(&x, l);
                if let Some((j, block_in)) = shortcut.as_ref().filter(|(j, _)| j + 2 == i) {
                    let sc = &net.layers[*j];
                    let (_, acc_sc) = conv_acc(block_in, sc);
                    for (p, a) in acc.iter_mut().enumerate() {
                        let add = rescale(acc_sc[p], sc.requant[p % l.c_out]) as i64;
                        *a = (*a + add).clamp(i32::MIN as i64, i32::MAX as i64);
                    }
                    shortcut = None;
                }
                let q: Vec<i8> =
                    acc.iter().enumerate().map(|(p, &a)| to_i8(a, l.requant[p % l.c_out], l.zp_out, l.relu)).collect();
                record(&q, l.zp_out, l.scale_out);
                x = Map { side, c: l.c_out, zp: l.zp_out, q };
            }
            Kind::GlobalAveragePool => {
                vector = (0..x.c)
                    .map(|c| {
                        let sum: i64 = (0..x.side * x.side).map(|p| x.q[p * x.c + c] as i64 - x.zp as i64).sum();
                        to_i8(sum, l.requant[c], l.zp_out, false)
                    })
                    .collect();
                vector_zp = l.zp_out;
                record(&vector, l.zp_out, l.scale_out);
                pooled = vector.clone();
                if let Some(s) = net.familiarity.as_ref().filter(|s| s.measured == Measured::PooledFeatures) {
                    far = Some(distance(&vector, s));
                }
            }
            Kind::Flatten => {
                // Element (y * side + x) * c + ch: row y, column x, channel ch.
                let at = |y: usize, xx: usize, ch: usize| x.q[(y * x.side + xx) * x.c + ch];
                vector = (0..x.side)
                    .flat_map(|y| (0..x.side).flat_map(move |xx| (0..x.c).map(move |ch| (y, xx, ch))))
                    .map(|(y, xx, ch)| at(y, xx, ch))
                    .collect();
                vector_zp = x.zp;
                record(&vector, x.zp, l.scale_out);
            }
            Kind::Dense => {
                let acc = dense_acc(&vector, vector_zp, l);
                if i + 1 == net.layers.len() {
                    let logits: Vec<i32> = acc.iter().zip(&l.requant).map(|(&a, &rq)| rescale(a, rq)).collect();
                    if let Some(t) = trace.as_mut() {
                        t.push(logits.iter().map(|&v| v as f32 * l.scale_out).collect());
                    }
                    return Out { logits, classifier_input: z, pooled, distance: far };
                }
                vector = acc.iter().zip(&l.requant).map(|(&a, &rq)| to_i8(a, rq, l.zp_out, l.relu)).collect();
                vector_zp = l.zp_out;
                record(&vector, l.zp_out, l.scale_out);
                if l.projection {
                    vector = classifier_input(
                        &vector,
                        l.scale_out,
                        l.zp_out,
                        net.fourier_weight,
                        net.classifier_input_scale,
                    );
                    vector_zp = 0;
                    record(&vector, 0, net.classifier_input_scale);
                    if let Some(s) = net.familiarity.as_ref().filter(|s| s.measured == Measured::ClassifierInput) {
                        far = Some(distance(&vector, s));
                    }
                    z = vector.clone();
                }
            }
        }
    }
    Out { logits: vec![], classifier_input: z, pooled, distance: far }
}
