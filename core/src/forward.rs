//! The int8 forward pass over a caller-provided arena of fixed size.
//!
//! The four RGB8 views are tiled 2x2 into the arena's input region (`q = v -
//! 128`, scale and zero point from the blob header), one view at a time if they
//! stream in. The layers of the blob then run in order: each convolution writes
//! into one of three slots of the arena that holds nothing still needed (the
//! input region is split into two of them once the stem has read it), a
//! shortcut is fused into the block's second convolution, and pool and dense
//! layers work on small vectors on the stack. After the layer flagged as the
//! projection comes the f32 Fourier stage ([`crate::fourier`]); the last layer
//! gives i32 logits.
//!
//! Bounded collections: the logits are a `heapless::Vec` of at most
//! [`MAX_CLASSES`] (a longer last layer is an error, not a cut). The
//! per-channel scratch (biases, requantization, the pooled vector) stays
//! plain arrays of [`MAX_CHANNELS`]: the kernels write them through `&mut`
//! slices of the layer's channel count, which a `heapless::Vec` would first
//! have to be filled to, with nothing gained.

use crate::View;
use crate::blob::{LayerKind, Model};
use crate::fourier;
use crate::kernels::{self, Conv, KernelError, MAX_CHANNELS, Shortcut, Tensor};
use crate::quant::Requant;

/// Largest view side the arena is sized for.
pub const MAX_VIEW_SIDE: usize = 64;
/// Most classes (counts) a model may have.
pub const MAX_CLASSES: usize = 16;
/// The tiled input: `3 * (2 * MAX_VIEW_SIDE)^2` bytes.
pub const INPUT_LEN: usize = 3 * (2 * MAX_VIEW_SIDE) * (2 * MAX_VIEW_SIDE);
/// The slot after the input region: the stem's output at the largest view side
/// with 16 channels, `(MAX_VIEW_SIDE)^2 * 16`.
pub const WIDE_LEN: usize = MAX_VIEW_SIDE * MAX_VIEW_SIDE * 16;
/// Bytes of the whole arena (114,688 for 64 px views).
pub const ARENA_LEN: usize = INPUT_LEN + WIDE_LEN;

/// The working memory of one inference. Keep it in a `static` or on a stack
/// that can hold it; nothing is allocated.
pub struct Arena {
    bytes: [i8; ARENA_LEN],
    /// Which views are in the input region.
    views_in: [bool; 4],
}

impl Default for Arena {
    fn default() -> Self {
        Self::new()
    }
}

/// Why an inference could not run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum InferenceError {
    /// A frame is not `side * side * 3` bytes for the model's view side.
    FrameSize,
    /// Not all four views have been put in.
    MissingViews,
    /// A layer's output fits no free slot of the arena.
    ArenaTooSmall(u8),
    /// The layer sequence is not one the executor runs (which layer).
    Unsupported(u8),
    /// A kernel refused its arguments (which layer).
    Kernel(u8, KernelError),
}

/// The result of one inference: one i32 logit per count the model knows, at
/// `scale` (what the bit-exactness checks compare). At most [`MAX_CLASSES`]:
/// a model with more is refused ([`InferenceError::Unsupported`]), never cut.
#[derive(Clone, Debug, PartialEq)]
pub struct Logits {
    pub values: heapless::Vec<i32, MAX_CLASSES>,
    pub scale: f32,
}

impl Logits {
    /// The number of counts (0..classes).
    pub fn classes(&self) -> usize {
        self.values.len()
    }
}

// heapless 0.8 formats with defmt 0.3 only; the firmware logs with defmt 1.
#[cfg(feature = "defmt")]
impl defmt::Format for Logits {
    fn format(&self, f: defmt::Formatter) {
        defmt::write!(f, "Logits {{ values: {=[?]}, scale: {} }}", self.values.as_slice(), self.scale)
    }
}

/// Which convolution kernels an inference runs. Both give the same logits,
/// bit for bit (tested); the choice only changes speed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Kernels {
    /// Plain Rust, any target.
    Portable,
    /// AVX-512 VNNI ([`kernels::avx512`]), x86_64 CPUs that have it.
    #[cfg(target_arch = "x86_64")]
    Avx512Vnni,
}

impl Kernels {
    /// The fastest kernels this CPU runs.
    pub fn best() -> Kernels {
        #[cfg(target_arch = "x86_64")]
        if kernels::avx512::available() {
            return Kernels::Avx512Vnni;
        }
        Kernels::Portable
    }
}

/// Region of the arena: offset and length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Slot {
    at: usize,
    len: usize,
}

const HALF: usize = INPUT_LEN / 2;
const SLOTS: [Slot; 3] =
    [Slot { at: INPUT_LEN, len: WIDE_LEN }, Slot { at: 0, len: HALF }, Slot { at: HALF, len: INPUT_LEN - HALF }];
const INPUT: Slot = Slot { at: 0, len: INPUT_LEN };

fn overlaps(a: Slot, b: Slot) -> bool {
    a.at < b.at + b.len && b.at < a.at + a.len
}

/// `out` mutably and up to two other regions immutably, all disjoint.
fn split(bytes: &mut [i8], out: Slot, a: Slot, b: Option<Slot>) -> Option<(&mut [i8], &[i8], &[i8])> {
    if overlaps(out, a) || b.is_some_and(|b| overlaps(out, b)) || out.at + out.len > bytes.len() {
        return None;
    }
    let (lo, rest) = bytes.split_at_mut(out.at);
    let (out_bytes, hi) = rest.split_at_mut(out.len);
    let (lo, hi): (&[i8], &[i8]) = (lo, hi);
    let pick = |s: Slot| -> Option<&[i8]> {
        if s.at + s.len <= out.at {
            lo.get(s.at..s.at + s.len)
        } else {
            hi.get(s.at - (out.at + out.len)..s.at - (out.at + out.len) + s.len)
        }
    };
    Some((
        out_bytes,
        pick(a)?,
        match b {
            Some(b) => pick(b)?,
            None => &[],
        },
    ))
}

impl Arena {
    pub const fn new() -> Arena {
        Arena { bytes: [0; ARENA_LEN], views_in: [false; 4] }
    }

    /// Forget the views put in so far (the next capture starts).
    pub fn clear(&mut self) {
        self.views_in = [false; 4];
    }

    /// Put one view (RGB8, `side * side * 3` bytes, rows top to bottom) into
    /// its tile of the input. Returns whether all four are now in.
    pub fn put_view(&mut self, model: &Model, view: View, rgb: &[u8]) -> Result<bool, InferenceError> {
        let s = model.view_side;
        if rgb.len() != s * s * 3 || s > MAX_VIEW_SIDE {
            return Err(InferenceError::FrameSize);
        }
        let (col, row) = view.tile();
        let side = 2 * s;
        for y in 0..s {
            let src = &rgb[y * s * 3..(y + 1) * s * 3];
            let dst = &mut self.bytes[((row * s + y) * side + col * s) * 3..][..s * 3];
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = (v as i32 - 128) as i8;
            }
        }
        self.views_in[view.index()] = true;
        Ok(self.views_in.iter().all(|&v| v))
    }

    /// Whether all four views are in.
    pub fn complete(&self) -> bool {
        self.views_in.iter().all(|&v| v)
    }

    /// Run the model on the views put in, with the fastest kernels this CPU
    /// runs. The layers overwrite the input, so the views count as used: put
    /// in four again before the next inference.
    pub fn infer(&mut self, model: &Model) -> Result<Logits, InferenceError> {
        self.infer_with(model, Kernels::best())
    }

    /// [`Arena::infer`] with the given kernels.
    pub fn infer_with(&mut self, model: &Model, kernels: Kernels) -> Result<Logits, InferenceError> {
        if !self.complete() {
            return Err(InferenceError::MissingViews);
        }
        self.views_in = [false; 4];
        // The SIMD kernels keep tensors in u8 form (see `kernels::avx512`).
        let u8_form = match kernels {
            Kernels::Portable => false,
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx512Vnni => {
                if !kernels::avx512::available() {
                    return Err(InferenceError::Kernel(0, KernelError::Unsupported));
                }
                let side = 2 * model.view_side;
                let input = self.bytes.get_mut(..side * side * 3).ok_or(InferenceError::FrameSize)?;
                kernels::avx512::to_u8_form(input);
                true
            }
        };
        let conv2d = |x: &Tensor, c: &Conv, s: Option<&Shortcut>, zp: i32, relu: bool, out: &mut [i8]| {
            #[cfg(target_arch = "x86_64")]
            if u8_form {
                return kernels::avx512::conv2d(x, c, s, zp, relu, out);
            }
            kernels::conv2d(x, c, s, zp, relu, out)
        };
        let mut cur = INPUT;
        let (mut side, mut channels, mut zp) = (2 * model.view_side, 3usize, model.input_zero_point);
        // The block input a pending shortcut reads, with its side and zero point.
        let mut pending: Option<(usize, Slot, usize, i32)> = None;
        let mut vector = [0i8; MAX_CHANNELS];
        let mut vector_len = 0usize;
        let mut vector_zp = 0i32;
        let mut logits = Logits { values: heapless::Vec::new(), scale: 1.0 };
        let mut rq = [Requant::ZERO; MAX_CHANNELS];
        let mut rq_sc = [Requant::ZERO; MAX_CHANNELS];
        let mut bias = [0i32; MAX_CHANNELS];
        let mut bias_sc = [0i32; MAX_CHANNELS];
        for i in 0..model.layers {
            let tag = i as u8;
            let l = model.layer(i).ok_or(InferenceError::Unsupported(tag))?;
            for c in 0..l.c_out {
                rq[c] = l.requant(c);
                bias[c] = l.bias(c);
            }
            let conv = Conv { k: l.k, stride: l.stride, c_out: l.c_out, weights: l.weights, bias: &bias, requant: &rq };
            match l.kind {
                LayerKind::Shortcut => pending = Some((i, cur, side, zp)),
                LayerKind::Conv => {
                    let fused = pending.filter(|p| p.0 + 2 == i);
                    let block_in = pending.map(|p| p.1);
                    let out_side = conv.out_side(side);
                    let need = out_side * out_side * l.c_out;
                    let out = *SLOTS
                        .iter()
                        .find(|s| s.len >= need && !overlaps(**s, cur) && block_in.is_none_or(|b| !overlaps(**s, b)))
                        .ok_or(InferenceError::ArenaTooSmall(tag))?;
                    let out = Slot { at: out.at, len: need };
                    let (dst, src, sc_src) =
                        split(&mut self.bytes, out, cur, block_in).ok_or(InferenceError::ArenaTooSmall(tag))?;
                    let x = Tensor { data: src, h: side, w: side, c: channels, zero_point: zp };
                    let result = match fused {
                        Some((j, _, sc_side, sc_zp)) => {
                            let s = model.layer(j).ok_or(InferenceError::Unsupported(tag))?;
                            for c in 0..s.c_out {
                                rq_sc[c] = s.requant(c);
                                bias_sc[c] = s.bias(c);
                            }
                            let shortcut = Shortcut {
                                input: Tensor { data: sc_src, h: sc_side, w: sc_side, c: s.c_in, zero_point: sc_zp },
                                conv: Conv {
                                    k: s.k,
                                    stride: s.stride,
                                    c_out: s.c_out,
                                    weights: s.weights,
                                    bias: &bias_sc,
                                    requant: &rq_sc,
                                },
                                to_main: &rq_sc,
                            };
                            conv2d(&x, &conv, Some(&shortcut), l.zp_out, l.relu, dst)
                        }
                        None => conv2d(&x, &conv, None, l.zp_out, l.relu, dst),
                    };
                    result.map_err(|e| InferenceError::Kernel(tag, e))?;
                    if fused.is_some() {
                        pending = None;
                    }
                    (cur, side, channels, zp) = (out, out_side, l.c_out, l.zp_out);
                }
                LayerKind::GlobalAveragePool => {
                    if u8_form {
                        let t = self.bytes.get_mut(cur.at..cur.at + cur.len).ok_or(InferenceError::Unsupported(tag))?;
                        #[cfg(target_arch = "x86_64")]
                        kernels::avx512::to_u8_form(t);
                    }
                    let src = self.bytes.get(cur.at..cur.at + cur.len).ok_or(InferenceError::Unsupported(tag))?;
                    let x = Tensor { data: src, h: side, w: side, c: channels, zero_point: zp };
                    kernels::global_average_pool(&x, &rq, l.zp_out, &mut vector)
                        .map_err(|e| InferenceError::Kernel(tag, e))?;
                    (vector_len, vector_zp) = (l.c_out, l.zp_out);
                }
                LayerKind::Dense => {
                    let mut acc = [0i32; MAX_CHANNELS];
                    kernels::dense_accumulate(&vector[..vector_len], vector_zp, l.weights, &bias, &mut acc[..l.c_out])
                        .map_err(|e| InferenceError::Kernel(tag, e))?;
                    if i + 1 == model.layers {
                        for c in 0..l.c_out {
                            logits.values.push(rq[c].rescale(acc[c])).map_err(|_| InferenceError::Unsupported(tag))?;
                        }
                        logits.scale = l.scale_out;
                        return Ok(logits);
                    }
                    let lo = if l.relu { l.zp_out } else { -128 };
                    for c in 0..l.c_out {
                        vector[c] = crate::quant::requantize(acc[c], rq[c], l.zp_out, lo, 127);
                    }
                    (vector_len, vector_zp) = (l.c_out, l.zp_out);
                    if l.projection {
                        if l.c_out != fourier::N {
                            return Err(InferenceError::Unsupported(tag));
                        }
                        let mut q = [0i8; fourier::N];
                        q.copy_from_slice(&vector[..fourier::N]);
                        let z = fourier::classifier_input(
                            &q,
                            l.scale_out,
                            l.zp_out,
                            model.fourier_weight,
                            model.classifier_input_scale,
                        );
                        vector[..fourier::N].copy_from_slice(&z);
                        vector_zp = 0;
                    }
                }
            }
        }
        Err(InferenceError::Unsupported(model.layers.saturating_sub(1) as u8))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blob::test_blob::{NET, emit};

    fn frame(seed: u8) -> [u8; 16 * 16 * 3] {
        core::array::from_fn(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
    }

    #[test]
    fn four_views_in_any_order_give_the_same_logits() {
        let blob = emit(&NET, 16, 3);
        let len = u32::from_le_bytes(blob[8..12].try_into().unwrap()) as usize;
        let model = Model::parse(&blob[..len], MAX_VIEW_SIDE, MAX_CLASSES).unwrap();
        let mut arena = Arena::new();
        assert_eq!(arena.infer(&model), Err(InferenceError::MissingViews));
        for (k, v) in View::ALL.into_iter().enumerate() {
            assert_eq!(arena.put_view(&model, v, &frame(k as u8)).unwrap(), k == 3);
        }
        let a = arena.infer(&model).unwrap();
        assert_eq!(a.classes(), 3);
        let mut again = Arena::new();
        for (k, v) in View::ALL.into_iter().enumerate().rev() {
            again.put_view(&model, v, &frame(k as u8)).unwrap();
        }
        assert_eq!(again.infer(&model).unwrap(), a);
        assert_eq!(arena.put_view(&model, View::Back, &[0; 10]), Err(InferenceError::FrameSize));
    }

    #[test]
    fn every_kernel_set_gives_the_same_logits_and_an_inference_uses_up_the_views() {
        let blob = emit(&NET, 16, 3);
        let len = u32::from_le_bytes(blob[8..12].try_into().unwrap()) as usize;
        let model = Model::parse(&blob[..len], MAX_VIEW_SIDE, MAX_CLASSES).unwrap();
        let mut arena = Arena::new();
        let mut run = |kernels: Kernels, seed: u8| {
            for v in View::ALL {
                arena.put_view(&model, v, &frame(seed.wrapping_add(v.index() as u8))).unwrap();
            }
            let logits = arena.infer_with(&model, kernels);
            assert_eq!(arena.infer_with(&model, kernels), Err(InferenceError::MissingViews));
            logits
        };
        for seed in [0, 77, 200] {
            let portable = run(Kernels::Portable, seed).unwrap();
            assert_eq!(run(Kernels::best(), seed).unwrap(), portable);
        }
    }

    #[test]
    fn corrupted_models_with_a_valid_crc_never_panic() {
        let clean = emit(&NET, 16, 3);
        let total = u32::from_le_bytes(clean[8..12].try_into().unwrap()) as usize;
        let mut state = 0x1234_5678u32;
        let mut rand = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state
        };
        let mut arena = Arena::new();
        let (mut parsed, mut ran) = (0, 0);
        for _ in 0..2000 {
            let mut b = clean;
            for _ in 0..1 + rand() % 4 {
                let at = rand() as usize % (total - 4);
                b[at] = rand() as u8;
            }
            let crc = crc32fast::hash(&b[..total - 4]);
            b[total - 4..total].copy_from_slice(&crc.to_le_bytes());
            if let Ok(model) = Model::parse(&b[..total], MAX_VIEW_SIDE, MAX_CLASSES) {
                arena.clear();
                for v in View::ALL {
                    let f = [rand() as u8; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3];
                    let _ = arena.put_view(&model, v, &f[..model.view_side * model.view_side * 3]);
                }
                parsed += 1;
                ran += arena.infer(&model).is_ok() as usize;
            }
        }
        // Most edits land in weights and still parse: the executor saw them.
        assert!(parsed > 500 && ran > 500, "parsed {parsed}, ran {ran}");
    }
}
