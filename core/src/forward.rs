//! The int8 forward pass over a caller-provided arena of fixed size, in two
//! steps as in TensorFlow Lite Micro (allocate, then invoke):
//!
//! 1. [`Plan::new`], once per model: walks the parsed layer chain and fixes
//!    each layer's arena slots (a model that plans cannot run out of arena),
//!    its biases and requantization multipliers (decoded from the blob once),
//!    and, for the x86 SIMD kernels, the weights in their layout
//!    ([`crate::kernels::packed`]), made by [`pack_weights`] into storage the
//!    caller provides (a `Vec` on the host) and checked against the blob by
//!    its header; a blob stored packed ([`crate::blob::pack_blob`], what the
//!    x86 firmware image carries) needs no such copy.
//! 2. [`Arena::infer`], per capture: the four RGB8 views, tiled 2x2 into the
//!    arena's input region (`q = v - 128`) as they arrive, then the planned
//!    steps in order; nothing is decoded or repacked, and only the
//!    spatial head's flatten copies (its map into the vector).
//!
//! Each convolution writes into one of three slots of the arena that holds
//! nothing still needed (the input region is split into two of them once the
//! stem has read it), a shortcut is fused into the block's second
//! convolution, and pool, flatten and dense layers work on small vectors on
//! the stack (at most `MAX_VECTOR` bytes). After the layer flagged as the
//! projection comes the f32 Fourier stage ([`crate::fourier`]); the last
//! layer gives i32 logits.
//!
//! Bounded collections: the logits are a `heapless::Vec` of at most
//! [`MAX_CLASSES`] (a longer last layer is an error, not a cut). The plan's
//! per-channel values are fixed arrays of [`PLAN_CHANNELS`] (all layers'
//! output channels together) that the kernels read as slices.

use crate::View;
use crate::blob::{Layer, LayerKind, MAX_LAYERS, Measured, Model};
use crate::fourier;
use crate::kernels::packed;
#[cfg(target_arch = "x86_64")]
use crate::kernels::packed::{PackedConv, PackedShortcut};
use crate::kernels::{self, Conv, KernelError, MAX_CHANNELS, MAX_VECTOR, Shortcut, Tensor};
use crate::planner;
use crate::quant::Requant;

pub use crate::limits::{ARENA_LEN, INPUT_LEN, MAX_CLASSES, MAX_VIEW_SIDE, PLAN_CHANNELS, WIDE_LEN};

/// The working memory of one inference, `N` bytes (heapless-style: the
/// capacity is the type's). `Arena` (of [`ARENA_LEN`]) runs every model the
/// core plans, with any kernels; a board sizes it to its model's plan
/// ([`Plan::arena_len`]: the firmware's build script plans the embedded
/// blob). Keep it in a `static` or on a stack that can hold it; nothing is
/// allocated.
pub struct Arena<const N: usize = ARENA_LEN> {
    bytes: [i8; N],
    /// Rows of each view in the input region so far.
    rows_in: [u16; 4],
    /// The view side they were put in for (0: none yet).
    side: u16,
}

impl Default for Arena {
    fn default() -> Self {
        Self::new()
    }
}

/// Why an inference could not run. (Size problems are found by the plan.)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum InferenceError {
    /// A frame is not `side * side * 3` bytes for the model's view side.
    FrameSize,
    /// Not all four views have been put in.
    MissingViews,
    /// The plan is [`Plan::EMPTY`] or for another view side.
    NotPlanned,
    /// The plan needs more bytes than the arena has ([`Plan::arena_len`]).
    ArenaTooSmall,
    /// A kernel refused its arguments (which layer); the plan checked them,
    /// so this is a bug, reported rather than a panic.
    Kernel(u8, KernelError),
}

/// Why a model could not be planned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PlanError {
    /// A layer's output fits no free slot of the arena (which layer).
    ArenaTooSmall(u8),
    /// The layer sequence is not one the executor runs (which layer).
    Unsupported(u8),
    /// More output channels in all than [`PLAN_CHANNELS`] (at which layer).
    TooManyChannels(u8),
    /// The kernels' instructions are missing on this CPU.
    KernelsUnavailable,
    /// The packed weights are shorter than [`packed_len`] says (bytes needed).
    PackedTooSmall(usize),
    /// The packed weights were made for another blob (or are not packed weights).
    PackedMismatch,
    /// Packing refused a layer (which layer).
    Kernel(u8, KernelError),
}

impl core::fmt::Display for InferenceError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            InferenceError::FrameSize => f.write_str("a view is not side x side x 3 bytes for the model's view side"),
            InferenceError::MissingViews => f.write_str("not all four views are in"),
            InferenceError::NotPlanned => f.write_str("the plan is empty or for another model"),
            InferenceError::ArenaTooSmall => f.write_str("the plan needs a larger arena"),
            InferenceError::Kernel(l, e) => write!(f, "layer {l}: {e} (a bug: the plan checked it)"),
        }
    }
}

impl core::error::Error for InferenceError {}

impl core::fmt::Display for PlanError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            PlanError::ArenaTooSmall(l) => write!(f, "layer {l}: its output fits no free slot of the arena"),
            PlanError::Unsupported(l) => write!(f, "layer {l}: a layer sequence the executor does not run"),
            PlanError::TooManyChannels(l) => write!(
                f,
                "layer {l}: the layers up to it have more output channels together than the plan holds \
                 (PLAN_CHANNELS = {PLAN_CHANNELS})"
            ),
            PlanError::KernelsUnavailable => f.write_str("these kernels need instructions this CPU lacks"),
            PlanError::PackedTooSmall(n) => write!(f, "the packed weights are shorter than the {n} bytes needed"),
            PlanError::PackedMismatch => f.write_str("the packed weights were made for another blob"),
            PlanError::Kernel(l, e) => write!(f, "layer {l}: packing refused it: {e}"),
        }
    }
}

impl core::error::Error for PlanError {}

/// The result of one inference: one i32 logit per count the model knows, at
/// `scale` (what the bit-exactness checks compare), and how familiar the
/// capture is, where the blob carries the statistics to tell. At most
/// [`MAX_CLASSES`]: a model with more is refused ([`PlanError::Unsupported`]),
/// never cut.
#[derive(Clone, Debug, PartialEq)]
pub struct Logits {
    pub values: heapless::Vec<i32, MAX_CLASSES>,
    pub scale: f32,
    /// `None`: the blob has no familiarity statistics.
    pub familiarity: Option<Familiarity>,
}

/// How far a capture lies from the nearest count's centroid (of its pooled
/// features, or of z' in older blobs), against the farthest a familiar
/// capture lay (the contract's "Familiarity";
/// [`crate::blob::Statistics`]): integers, the same on every target.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Familiarity {
    pub distance: i32,
    pub threshold: i32,
}

impl Familiarity {
    /// Unlike the captures the blob was made on: the counts cannot be trusted.
    pub fn unfamiliar(&self) -> bool {
        self.distance > self.threshold
    }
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
        defmt::write!(
            f,
            "Logits {{ values: {=[?]}, scale: {}, familiarity: {} }}",
            self.values.as_slice(),
            self.scale,
            self.familiarity
        )
    }
}

/// Which convolution kernels an inference runs. All give the same logits,
/// bit for bit (tested); the choice only changes speed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Kernels {
    /// Plain Rust, any target, the blob's weights as they are.
    Portable,
    /// The DSP extension's dual multiply-accumulate ([`kernels::dsp`]),
    /// ARMv7E-M (Cortex-M4, M7); the blob's weights as they are.
    #[cfg(handcount_dsp)]
    Dsp,
    /// AVX2 ([`kernels::avx2`]), x86_64 CPUs that have it; packed weights.
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// AVX-512 VNNI ([`kernels::avx512`]), x86_64 CPUs that have it; packed weights.
    #[cfg(target_arch = "x86_64")]
    Avx512Vnni,
}

impl Kernels {
    /// The fastest kernels this CPU runs.
    pub fn best() -> Kernels {
        #[cfg(target_arch = "x86_64")]
        {
            if kernels::avx512::available() {
                return Kernels::Avx512Vnni;
            }
            if kernels::avx2::available() {
                return Kernels::Avx2;
            }
        }
        Kernels::Portable
    }

    /// Every kernel set this CPU runs, portable first.
    pub fn available() -> heapless::Vec<Kernels, 3> {
        let mut all = heapless::Vec::new();
        let _ = all.push(Kernels::Portable);
        #[cfg(handcount_dsp)]
        let _ = all.push(Kernels::Dsp);
        #[cfg(target_arch = "x86_64")]
        {
            if kernels::avx2::available() {
                let _ = all.push(Kernels::Avx2);
            }
            if kernels::avx512::available() {
                let _ = all.push(Kernels::Avx512Vnni);
            }
        }
        all
    }

    /// Whether this CPU has the instructions.
    pub fn runs_here(self) -> bool {
        Kernels::available().contains(&self)
    }

    /// Whether the kernels read packed weights and tensors in u8 form (the
    /// x86 SIMD kernels).
    pub fn packed(self) -> bool {
        match self {
            Kernels::Portable => false,
            #[cfg(handcount_dsp)]
            Kernels::Dsp => false,
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx2 | Kernels::Avx512Vnni => true,
        }
    }

    /// Whether the kernels write a convolution's output rows in order, each
    /// only after reading the input rows under it (the portable and DSP
    /// kernels): then the plan lets an output overwrite input rows already
    /// read, which shrinks the arena ([`crate::planner`]).
    pub fn writes_rows_in_order(self) -> bool {
        !self.packed()
    }

    /// Short name (`portable`, `dsp`, `avx2`, `avx512-vnni`).
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Portable => "portable",
            #[cfg(handcount_dsp)]
            Kernels::Dsp => "dsp",
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx2 => "avx2",
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx512Vnni => "avx512-vnni",
        }
    }
}

/// Region of the arena: offset and length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Slot {
    at: usize,
    len: usize,
}

const NO_SLOT: Slot = Slot { at: 0, len: 0 };

#[cfg(target_arch = "x86_64")]
fn overlaps(a: Slot, b: Slot) -> bool {
    a.at < b.at + b.len && b.at < a.at + a.len
}

/// `out` mutably and up to two other regions immutably, all disjoint.
#[cfg(target_arch = "x86_64")]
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

/// Bytes of the header of packed weights: magic, the blob's CRC, the length.
pub const PACKED_HEADER_LEN: usize = 12;
const PACKED_MAGIC: [u8; 4] = *b"HCPW";

/// Whether the SIMD kernels need layer `l`'s weights packed beside the blob:
/// a convolution the blob does not store packed already.
fn needs_packing(l: &Layer) -> bool {
    matches!(l.kind, LayerKind::Conv | LayerKind::Shortcut) && !l.packed
}

/// Bytes [`pack_weights`] writes for `model`: the header and the weights of
/// every convolution the blob does not store packed, in the SIMD kernels'
/// layout; 0 for a blob stored packed ([`crate::blob::pack_blob`]), which
/// needs no copy.
pub fn packed_len(model: &Model) -> usize {
    let weights = (0..model.layers)
        .filter_map(|i| model.layer(i))
        .filter(needs_packing)
        .map(|l| packed::packed_len(l.k, l.c_in, l.c_out))
        .sum::<usize>();
    if weights == 0 { 0 } else { PACKED_HEADER_LEN + weights }
}

/// Pack `model`'s convolution weights for the SIMD kernels into
/// `out[..packed_len(model)]` (once, ahead of [`Plan::new`]; the firmware
/// does it at build time). Returns the bytes written.
pub fn pack_weights(model: &Model, out: &mut [u8]) -> Result<usize, PlanError> {
    let need = packed_len(model);
    if out.len() < need {
        return Err(PlanError::PackedTooSmall(need));
    }
    if need == 0 {
        return Ok(0);
    }
    let blob = model.bytes();
    out[..4].copy_from_slice(&PACKED_MAGIC);
    out[4..8].copy_from_slice(&blob[blob.len() - 4..]);
    out[8..12].copy_from_slice(&(need as u32).to_le_bytes());
    let mut at = PACKED_HEADER_LEN;
    for i in 0..model.layers {
        let l = model.layer(i).ok_or(PlanError::Unsupported(i as u8))?;
        if needs_packing(&l) {
            let len = packed::packed_len(l.k, l.c_in, l.c_out);
            packed::pack(l.weights, (l.k, l.c_in, l.c_out), &mut out[at..at + len])
                .map_err(|e| PlanError::Kernel(i as u8, e))?;
            at += len;
        }
    }
    Ok(need)
}

/// One convolution (or dense layer) of a step: shape, weights (the blob's,
/// or packed), where its per-channel values start in the plan, and the input
/// it reads.
#[derive(Clone, Copy, Debug)]
struct Operand<'a> {
    k: usize,
    stride: usize,
    c_in: usize,
    c_out: usize,
    weights: &'a [u8],
    /// The weights are in the packed layout.
    packed: bool,
    /// First of its `c_out` entries in [`Plan`]'s `bias` and `requant`.
    at: usize,
    input: Slot,
    side: usize,
    zp_in: i32,
}

const NO_OPERAND: Operand<'static> = Operand {
    k: 1,
    stride: 1,
    c_in: 0,
    c_out: 0,
    weights: &[],
    packed: false,
    at: 0,
    input: NO_SLOT,
    side: 0,
    zp_in: 0,
};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Op {
    Conv,
    Pool,
    Flatten,
    Dense,
}

/// One planned layer (a shortcut conv rides in the conv it is fused into).
#[derive(Clone, Copy, Debug)]
struct Step<'a> {
    layer: u8,
    op: Op,
    main: Operand<'a>,
    shortcut: Option<Operand<'a>>,
    output: Slot,
    out_side: usize,
    zp_out: i32,
    relu: bool,
    projection: bool,
    scale_out: f32,
}

const NO_STEP: Step<'static> = Step {
    layer: 0,
    op: Op::Dense,
    main: NO_OPERAND,
    shortcut: None,
    output: NO_SLOT,
    out_side: 0,
    zp_out: 0,
    relu: false,
    projection: false,
    scale_out: 1.0,
};

/// A model prepared for one kernel set: every step's slots, per-channel
/// values and weights fixed, checked so that the inference cannot fail for
/// size reasons. About 20 KiB; keep it in a `static` or on a roomy stack.
pub struct Plan<'a> {
    kernels: Kernels,
    view_side: usize,
    steps: [Step<'a>; MAX_LAYERS],
    len: usize,
    /// Per output channel of every layer: the bias (portable kernels) or
    /// the u8-form starting accumulator (packed kernels).
    bias: [i32; PLAN_CHANNELS],
    /// Per output channel: the requantization (for a shortcut, its
    /// multiplier to the main accumulator's scale).
    requant: [Requant; PLAN_CHANNELS],
    input_zero_point: i32,
    fourier_weight: f32,
    classifier_input_scale: f32,
    /// The blob's familiarity statistics, if it has them.
    statistics: Option<crate::blob::Statistics<'a>>,
    /// Where the tiled input goes in the arena.
    input: Slot,
    /// Bytes of arena the plan uses.
    arena_len: usize,
}

impl<'a> Plan<'a> {
    /// A plan of nothing (for statics); [`Plan::prepare`] fills it in.
    pub const EMPTY: Plan<'static> = Plan {
        kernels: Kernels::Portable,
        view_side: 0,
        steps: [NO_STEP; MAX_LAYERS],
        len: 0,
        bias: [0; PLAN_CHANNELS],
        requant: [Requant::ZERO; PLAN_CHANNELS],
        input_zero_point: 0,
        fourier_weight: 0.0,
        classifier_input_scale: 1.0,
        statistics: None,
        input: NO_SLOT,
        arena_len: 0,
    };

    /// Plan `model` for `kernels`. The packed kernels need `packed` from
    /// [`pack_weights`] for this very blob; the portable ones ignore it (pass
    /// `&[]`).
    pub fn new(model: &Model<'a>, kernels: Kernels, packed: &'a [u8]) -> Result<Plan<'a>, PlanError> {
        let mut plan: Plan<'a> = Plan::EMPTY;
        plan.prepare(model, kernels, packed)?;
        Ok(plan)
    }

    /// [`Plan::new`] in place (no plan-sized temporary on the stack). On an
    /// error the plan is left empty.
    pub fn prepare(&mut self, model: &Model<'a>, kernels: Kernels, packed: &'a [u8]) -> Result<(), PlanError> {
        self.len = 0;
        self.view_side = 0;
        let result = self.fill(model, kernels, packed);
        if result.is_err() {
            self.len = 0;
            self.view_side = 0;
        }
        result
    }

    fn fill(&mut self, model: &Model<'a>, kernels: Kernels, packed: &'a [u8]) -> Result<(), PlanError> {
        if !kernels.runs_here() {
            return Err(PlanError::KernelsUnavailable);
        }
        let mut packed_at = PACKED_HEADER_LEN;
        let need = packed_len(model);
        if kernels.packed() && need > 0 {
            let blob = model.bytes();
            if packed.len() < need {
                return Err(PlanError::PackedTooSmall(need));
            }
            if packed[..4] != PACKED_MAGIC
                || packed[4..8] != blob[blob.len() - 4..]
                || packed[8..12] != (need as u32).to_le_bytes()
            {
                return Err(PlanError::PackedMismatch);
            }
        }
        self.kernels = kernels;
        self.input_zero_point = model.input_zero_point;
        self.fourier_weight = model.fourier_weight;
        self.classifier_input_scale = model.classifier_input_scale;
        self.statistics = model.statistics();
        let mut channels_at = 0usize;
        // The tensors (0: the tiled input, then each convolution's output)
        // with the steps that write and last read them (the input is written
        // at step 0, planned step `j` is step `j + 1`), placed in the arena
        // once all are known (crate::planner).
        let input_len = 3 * (2 * model.view_side) * (2 * model.view_side);
        let mut tensors = [planner::Lifetime { len: 0, first: 0, last: 0 }; planner::MAX_TENSORS];
        tensors[0] = planner::Lifetime { len: input_len, first: 0, last: 0 };
        let mut n_tensors = 1;
        // Per planned step: the tensors it reads (main, shortcut) and writes.
        let mut reads = [None::<(usize, Option<usize>)>; MAX_LAYERS];
        let mut writes = [None::<usize>; MAX_LAYERS];
        let (mut cur, mut side, mut c, mut zp) = (0usize, 2 * model.view_side, 3usize, model.input_zero_point);
        // A shortcut waiting for its block's second conv (two layers on),
        // with the tensor it reads.
        let mut pending: Option<(usize, Operand<'a>, usize)> = None;
        for i in 0..model.layers {
            let tag = i as u8;
            let l = model.layer(i).ok_or(PlanError::Unsupported(tag))?;
            // The layer's per-channel values, decoded once (a flatten has none).
            let per_channel = if l.kind == LayerKind::Flatten { 0 } else { l.c_out };
            if channels_at + per_channel > PLAN_CHANNELS {
                return Err(PlanError::TooManyChannels(tag));
            }
            let at = channels_at;
            channels_at += per_channel;
            for ch in 0..per_channel {
                self.bias[at + ch] = l.bias(ch);
                self.requant[at + ch] = l.requant(ch);
            }
            let spatial = matches!(l.kind, LayerKind::Conv | LayerKind::Shortcut);
            // The weights the kernels read: the blob's, or for the SIMD
            // kernels and a blob not stored packed, the packed copy.
            let (mut weights, mut weights_packed) = (l.weights, l.packed);
            if spatial && kernels.packed() {
                if !l.packed {
                    let len = packed::packed_len(l.k, l.c_in, l.c_out);
                    weights = packed.get(packed_at..packed_at + len).ok_or(PlanError::PackedMismatch)?;
                    packed_at += len;
                    weights_packed = true;
                }
                let taps = l.k * l.k * l.c_in;
                packed::start_values(l.weights, l.packed, taps, zp, &mut self.bias[at..at + l.c_out])
                    .map_err(|e| PlanError::Kernel(tag, e))?;
            }
            let operand = Operand {
                k: l.k,
                stride: l.stride,
                c_in: l.c_in,
                c_out: l.c_out,
                weights,
                packed: weights_packed,
                at,
                input: NO_SLOT,
                side,
                zp_in: zp,
            };
            let step_no = self.len + 1;
            let mut step = Step {
                layer: tag,
                op: Op::Dense,
                main: operand,
                shortcut: None,
                output: NO_SLOT,
                out_side: 1,
                zp_out: l.zp_out,
                relu: l.relu,
                projection: l.projection,
                scale_out: l.scale_out,
            };
            match l.kind {
                LayerKind::Shortcut => {
                    pending = Some((i, operand, cur));
                    continue;
                }
                LayerKind::Conv => {
                    let adds = crate::blob::wiring(|j| model.layer(j).map(|l| l.kind), i).adds;
                    let fused = pending.filter(|p| Some(p.0) == adds).map(|p| (p.1, p.2));
                    let out_side = kernels::out_side(side, l.k, l.stride);
                    let need = out_side * out_side * l.c_out;
                    if n_tensors == planner::MAX_TENSORS {
                        return Err(PlanError::Unsupported(tag));
                    }
                    let out = n_tensors;
                    n_tensors += 1;
                    tensors[out] = planner::Lifetime { len: need, first: step_no, last: step_no };
                    tensors[cur].last = step_no;
                    reads[self.len] = Some((cur, fused.map(|f| f.1)));
                    writes[self.len] = Some(out);
                    if let Some((_, block_in)) = fused {
                        tensors[block_in].last = step_no;
                    }
                    if let Some((sc, _)) = fused {
                        let sc_out = kernels::out_side(sc.side, sc.k, sc.stride);
                        if sc.c_out != l.c_out || sc_out != out_side {
                            return Err(PlanError::Unsupported(tag));
                        }
                        pending = None;
                    }
                    step.op = Op::Conv;
                    step.shortcut = fused.map(|f| f.0);
                    step.out_side = out_side;
                    (cur, side, c, zp) = (out, out_side, l.c_out, l.zp_out);
                }
                LayerKind::GlobalAveragePool => {
                    if pending.is_some() {
                        return Err(PlanError::Unsupported(tag));
                    }
                    tensors[cur].last = step_no;
                    reads[self.len] = Some((cur, None));
                    step.op = Op::Pool;
                    (c, zp) = (l.c_out, l.zp_out);
                }
                LayerKind::Flatten => {
                    if pending.is_some() || cur == 0 || l.c_out != side * side * c || l.c_out > MAX_VECTOR {
                        return Err(PlanError::Unsupported(tag));
                    }
                    tensors[cur].last = step_no;
                    reads[self.len] = Some((cur, None));
                    step.op = Op::Flatten;
                    (c, zp) = (l.c_out, l.zp_out);
                }
                LayerKind::Dense => {
                    let last = i + 1 == model.layers;
                    if l.c_in != c || (l.projection && l.c_out != fourier::N) || (last && l.c_out > MAX_CLASSES) {
                        return Err(PlanError::Unsupported(tag));
                    }
                    (c, zp) = (l.c_out, if l.projection { 0 } else { l.zp_out });
                }
            }
            if l.c_out > MAX_CHANNELS && l.kind != LayerKind::Flatten {
                return Err(PlanError::Unsupported(tag));
            }
            self.steps[self.len] = step;
            self.len += 1;
        }
        if pending.is_some() || self.len == 0 || self.steps[self.len - 1].op != Op::Dense {
            return Err(PlanError::Unsupported(model.layers.saturating_sub(1) as u8));
        }
        self.place(kernels, &tensors[..n_tensors], &reads, &writes)?;
        self.view_side = model.view_side;
        Ok(())
    }

    /// Place the tensors in the arena and give each step its slots. The
    /// portable and DSP kernels write their output rows in order behind
    /// their reads, so an output may start below an input it reads for the
    /// last time and overlap it ([`planner::overlap_gap`]); the x86 SIMD
    /// kernels read ahead, and their tensors never share bytes.
    fn place(
        &mut self,
        kernels: Kernels,
        tensors: &[planner::Lifetime],
        reads: &[Option<(usize, Option<usize>)>; MAX_LAYERS],
        writes: &[Option<usize>; MAX_LAYERS],
    ) -> Result<(), PlanError> {
        let mut overlaps = [planner::Overlap { below: 0, above: 0, gap: 0 }; planner::MAX_OVERLAPS];
        let mut n = 0;
        let row_ordered = if kernels.writes_rows_in_order() { self.len } else { 0 };
        for (j, step) in self.steps[..row_ordered].iter().enumerate() {
            let (Some(out), Some((main, shortcut))) = (writes[j], reads[j]) else { continue };
            let out_row = step.out_side * step.main.c_out;
            let operands = [Some((main, step.main)), shortcut.zip(step.shortcut)];
            for (t, o) in operands.into_iter().flatten() {
                if tensors[t].last == j + 1 && n < overlaps.len() {
                    let gap = planner::overlap_gap(out_row, step.out_side, o.side * o.c_in, o.stride, o.k);
                    overlaps[n] = planner::Overlap { below: out, above: t, gap };
                    n += 1;
                }
            }
        }
        let mut at = [0usize; planner::MAX_TENSORS];
        let extent = planner::place(tensors, &overlaps[..n], &mut at);
        if extent > ARENA_LEN {
            return Err(PlanError::ArenaTooSmall(self.steps[self.len - 1].layer));
        }
        let slot = |t: usize| Slot { at: at[t], len: tensors[t].len };
        self.input = slot(0);
        for (j, step) in self.steps[..self.len].iter_mut().enumerate() {
            let Some((main, shortcut)) = reads[j] else { continue };
            step.main.input = slot(main);
            if let (Some(sc), Some(t)) = (step.shortcut.as_mut(), shortcut) {
                sc.input = slot(t);
            }
            if let Some(t) = writes[j] {
                step.output = slot(t);
            }
        }
        self.arena_len = extent;
        Ok(())
    }

    /// Bytes of arena this plan's inference uses (an [`Arena`] of at least
    /// as many runs it).
    pub fn arena_len(&self) -> usize {
        self.arena_len
    }

    /// The kernels this plan runs.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Planned steps (a shortcut rides in its block's second conv).
    pub fn steps(&self) -> usize {
        self.len
    }

    /// Step `i`: the blob layer it ends with, what it is, and its
    /// multiply-accumulates (`None` past the end).
    pub fn step(&self, i: usize) -> Option<StepInfo> {
        let s = self.steps.get(i).filter(|_| i < self.len)?;
        let conv = |o: &Operand, out_side: usize| (out_side * out_side * o.c_out * o.k * o.k * o.c_in) as u64;
        let (kind, macs) = match s.op {
            Op::Conv => {
                let sc = s.shortcut.map_or(0, |o| conv(&o, s.out_side));
                (if s.shortcut.is_some() { "conv + shortcut" } else { "conv" }, conv(&s.main, s.out_side) + sc)
            }
            Op::Pool => ("global average pool", (s.main.side * s.main.side * s.main.c_in) as u64),
            Op::Flatten => ("flatten", 0),
            Op::Dense => ("dense", (s.main.c_in * s.main.c_out) as u64),
        };
        let in_side = if s.op == Op::Dense { 1 } else { s.main.side };
        Some(StepInfo {
            layer: s.layer as usize,
            kind,
            k: s.main.k,
            c_in: s.main.c_in,
            c_out: s.main.c_out,
            in_side,
            macs,
        })
    }

    /// Multiply-accumulates of one inference (pool additions counted as one each).
    pub fn macs(&self) -> u64 {
        (0..self.len).filter_map(|i| self.step(i)).map(|s| s.macs).sum()
    }
}

/// What one planned step does (for profiles and reports).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepInfo {
    /// The blob layer it ends with.
    pub layer: usize,
    pub kind: &'static str,
    pub k: usize,
    pub c_in: usize,
    pub c_out: usize,
    /// Input side (1 for dense layers).
    pub in_side: usize,
    pub macs: u64,
}

impl Arena {
    /// An arena that runs every model the core plans.
    pub const fn new() -> Arena {
        Arena::sized()
    }
}

impl<const N: usize> Arena<N> {
    /// An arena of `N` bytes.
    pub const fn sized() -> Arena<N> {
        Arena { bytes: [0; N], rows_in: [0; 4], side: 0 }
    }

    /// Forget the views put in so far (the next capture starts).
    pub fn clear(&mut self) {
        self.rows_in = [0; 4];
    }

    /// Put one view (RGB8, `side * side * 3` bytes, rows top to bottom) into
    /// its tile of the input, where `plan` places it. Returns whether all
    /// four are now in.
    pub fn put_view(&mut self, plan: &Plan, view: View, rgb: &[u8]) -> Result<bool, InferenceError> {
        if rgb.len() != plan.view_side * plan.view_side * 3 {
            return Err(if plan.view_side == 0 { InferenceError::NotPlanned } else { InferenceError::FrameSize });
        }
        self.rows_in[view.index()] = 0;
        self.put_rows(plan, view, 0, rgb)
    }

    /// Put rows `first_row..` of one view (whole RGB8 rows, `side * 3` bytes
    /// each) into its tile, as a camera link delivers them: the rows of a
    /// view must come in order, from row 0 (a row out of order is
    /// [`InferenceError::FrameSize`]). Returns whether all four views are
    /// now complete.
    pub fn put_rows(&mut self, plan: &Plan, view: View, first_row: usize, rgb: &[u8]) -> Result<bool, InferenceError> {
        let s = plan.view_side;
        if s == 0 {
            return Err(InferenceError::NotPlanned);
        }
        let row_len = s * 3;
        let rows = rgb.len() / row_len;
        if s > MAX_VIEW_SIDE
            || !rgb.len().is_multiple_of(row_len)
            || first_row != self.rows_in[view.index()] as usize
            || first_row + rows > s
        {
            return Err(InferenceError::FrameSize);
        }
        if self.side as usize != s {
            // Views put in for another plan's side are not this capture's.
            self.rows_in = [0; 4];
            self.side = s as u16;
            if first_row != 0 {
                return Err(InferenceError::FrameSize);
            }
        }
        let (col, row) = view.tile();
        let side = 2 * s;
        let input =
            self.bytes.get_mut(plan.input.at..plan.input.at + plan.input.len).ok_or(InferenceError::ArenaTooSmall)?;
        for (y, src) in (first_row..).zip(rgb.chunks_exact(row_len)) {
            let dst = &mut input[((row * s + y) * side + col * s) * 3..][..row_len];
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = (v as i32 - 128) as i8;
            }
        }
        self.rows_in[view.index()] += rows as u16;
        Ok(self.complete())
    }

    /// Whether all four views are in.
    pub fn complete(&self) -> bool {
        self.side > 0 && self.rows_in.iter().all(|&r| r == self.side)
    }

    /// Run the planned model on the views put in. The layers overwrite the
    /// input, so the views count as used: put in four again before the next
    /// inference.
    pub fn infer(&mut self, plan: &Plan) -> Result<Logits, InferenceError> {
        self.infer_observed(plan, &mut |_| {})
    }

    /// [`Arena::infer`], calling `after_step(i)` after planned step `i` (a
    /// profiler reads its clock there; `i` past the last step: the input's
    /// conversion before step 0 is done).
    pub fn infer_observed(&mut self, plan: &Plan, after_step: &mut dyn FnMut(usize)) -> Result<Logits, InferenceError> {
        if !self.complete() {
            return Err(InferenceError::MissingViews);
        }
        if plan.len == 0 {
            return Err(InferenceError::NotPlanned);
        }
        if plan.arena_len > N {
            return Err(InferenceError::ArenaTooSmall);
        }
        if self.side as usize != plan.view_side {
            return Err(InferenceError::MissingViews);
        }
        self.rows_in = [0; 4];
        let packed = plan.kernels.packed();
        if packed {
            let input =
                self.bytes.get_mut(plan.input.at..plan.input.at + plan.input.len).ok_or(InferenceError::NotPlanned)?;
            packed::to_u8_form(input);
        }
        after_step(usize::MAX);
        let mut vector = [0i8; MAX_VECTOR];
        let mut vector_zp = 0i32;
        let mut logits = Logits { values: heapless::Vec::new(), scale: 1.0, familiarity: None };
        for (i, step) in plan.steps[..plan.len.min(MAX_LAYERS)].iter().enumerate() {
            if i > 0 {
                after_step(i - 1);
            }
            let tag = step.layer;
            let kernel_error = |e| InferenceError::Kernel(tag, e);
            let m = &step.main;
            let values = |o: &Operand| {
                let r = o.at..o.at + o.c_out;
                (plan.bias.get(r.clone()).unwrap_or(&[]), plan.requant.get(r).unwrap_or(&[]))
            };
            let (bias, requant) = values(m);
            match step.op {
                Op::Conv => {
                    let shape =
                        |o: &Operand| Tensor { data: &[], h: o.side, w: o.side, c: o.c_in, zero_point: o.zp_in };
                    let shortcut = step.shortcut.map(|s| (s, shape(&s), values(&s)));
                    if !packed {
                        // The portable and DSP kernels: the tensors in place in
                        // the arena, where the output may overlap an input.
                        let range = |s: Slot| s.at..s.at + s.len;
                        let mut mem = kernels::InArena {
                            buf: &mut self.bytes,
                            input: range(m.input),
                            shortcut_input: step.shortcut.map_or(0..0, |s| range(s.input)),
                            out: range(step.output),
                        };
                        run_unpacked(plan.kernels, &mut mem, &shape(m), m, (bias, requant), shortcut, step)
                            .map_err(kernel_error)?;
                    } else {
                        #[cfg(target_arch = "x86_64")]
                        {
                            let (dst, src, sc_src) =
                                split(&mut self.bytes, step.output, m.input, step.shortcut.map(|s| s.input))
                                    .ok_or(InferenceError::Kernel(tag, KernelError::BufferTooSmall))?;
                            let x = Tensor { data: src, ..shape(m) };
                            let shortcut = shortcut.map(|(s, t, v)| (s, Tensor { data: sc_src, ..t }, v));
                            run_packed(plan.kernels, &x, m, (bias, requant), shortcut, step, dst)
                                .map_err(kernel_error)?;
                        }
                    }
                }
                Op::Pool => {
                    let t =
                        self.bytes.get_mut(m.input.at..m.input.at + m.input.len).ok_or(InferenceError::NotPlanned)?;
                    if packed {
                        packed::to_u8_form(t);
                    }
                    let x = Tensor { data: t, h: m.side, w: m.side, c: m.c_in, zero_point: m.zp_in };
                    kernels::global_average_pool(&x, requant, step.zp_out, &mut vector).map_err(kernel_error)?;
                    vector_zp = step.zp_out;
                    if let Some(s) = plan.statistics.filter(|s| s.measured == Measured::PooledFeatures) {
                        let pooled = vector.get(..m.c_in).ok_or(kernel_error(KernelError::BadShape))?;
                        logits.familiarity = Some(Familiarity { distance: s.distance(pooled), threshold: s.threshold });
                    }
                }
                Op::Flatten => {
                    // The map's bytes are the vector (cells row-major, channels
                    // innermost): `c_out` of them, which the plan checked fit.
                    let t = self.bytes.get_mut(m.input.at..m.input.at + m.c_out).ok_or(InferenceError::NotPlanned)?;
                    let v = vector.get_mut(..t.len()).ok_or(kernel_error(KernelError::BadShape))?;
                    v.copy_from_slice(t);
                    if packed {
                        packed::to_u8_form(v);
                    }
                    vector_zp = step.zp_out;
                }
                Op::Dense => {
                    let mut acc = [0i32; MAX_CHANNELS];
                    let c_out = m.c_out.min(MAX_CHANNELS);
                    let x = vector.get(..m.c_in).ok_or(InferenceError::Kernel(tag, KernelError::BadShape))?;
                    kernels::dense_accumulate(x, vector_zp, m.weights, bias, &mut acc[..c_out])
                        .map_err(kernel_error)?;
                    if core::ptr::eq(step, &plan.steps[plan.len - 1]) {
                        for (a, r) in acc[..c_out].iter().zip(requant) {
                            logits.values.push(r.rescale(*a)).map_err(|_| kernel_error(KernelError::BadShape))?;
                        }
                        logits.scale = step.scale_out;
                        after_step(i);
                        return Ok(logits);
                    }
                    let lo = if step.relu { step.zp_out } else { -128 };
                    for ((v, a), r) in vector.iter_mut().zip(&acc[..c_out]).zip(requant) {
                        *v = crate::quant::requantize(*a, *r, step.zp_out, lo, 127);
                    }
                    vector_zp = step.zp_out;
                    if step.projection {
                        let mut q = [0i8; fourier::N];
                        q.copy_from_slice(vector.get(..fourier::N).ok_or(kernel_error(KernelError::BadShape))?);
                        let z = fourier::classifier_input(
                            &q,
                            step.scale_out,
                            step.zp_out,
                            plan.fourier_weight,
                            plan.classifier_input_scale,
                        );
                        vector[..fourier::N].copy_from_slice(&z);
                        vector_zp = 0;
                        if let Some(s) = plan.statistics.filter(|s| s.measured == Measured::ClassifierInput) {
                            logits.familiarity = Some(Familiarity { distance: s.distance(&z), threshold: s.threshold });
                        }
                    }
                }
            }
        }
        Err(InferenceError::NotPlanned)
    }
}

/// A fused shortcut as planned: its operand, input tensor, and per-channel
/// values (starting values or biases, and multipliers to the main scale).
type PlannedShortcut<'a> = (Operand<'a>, Tensor<'a>, (&'a [i32], &'a [Requant]));

/// The main and shortcut convolutions as the unpacked kernels take them.
fn unpacked_convs<'a>(
    m: &Operand<'a>,
    (bias, requant): (&'a [i32], &'a [Requant]),
    shortcut: Option<PlannedShortcut<'a>>,
) -> (Conv<'a>, Option<Shortcut<'a>>) {
    let conv = |o: &Operand<'a>, bias, requant| Conv {
        k: o.k,
        stride: o.stride,
        c_out: o.c_out,
        weights: o.weights,
        packed: o.packed,
        bias,
        requant,
    };
    let sc = shortcut.map(|(s, input, (b, r))| Shortcut { input, conv: conv(&s, b, r), to_main: r });
    (conv(m, bias, requant), sc)
}

/// One planned convolution through the portable or DSP kernels, its
/// tensors in the arena (`mem`; `x` and the shortcut's input: shapes).
fn run_unpacked(
    kernels: Kernels,
    mem: &mut kernels::InArena,
    x: &Tensor,
    m: &Operand,
    values: (&[i32], &[Requant]),
    shortcut: Option<PlannedShortcut>,
    step: &Step,
) -> Result<(), KernelError> {
    let (conv, sc) = unpacked_convs(m, values, shortcut);
    match kernels {
        #[cfg(handcount_dsp)]
        Kernels::Dsp => kernels::dsp::conv2d_in(mem, x, &conv, sc.as_ref(), step.zp_out, step.relu),
        _ => kernels::conv2d_in(mem, x, &conv, sc.as_ref(), step.zp_out, step.relu),
    }
}

/// One planned convolution through the x86 SIMD kernels (packed weights,
/// tensors in u8 form, never overlapping).
#[cfg(target_arch = "x86_64")]
fn run_packed(
    kernels: Kernels,
    x: &Tensor,
    m: &Operand,
    (bias, requant): (&[i32], &[Requant]),
    shortcut: Option<PlannedShortcut>,
    step: &Step,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let (zp_out, relu) = (step.zp_out, step.relu);
    match kernels {
        #[cfg(target_arch = "x86_64")]
        Kernels::Avx2 | Kernels::Avx512Vnni => {
            let conv = PackedConv {
                k: m.k,
                stride: m.stride,
                c_in: m.c_in,
                c_out: m.c_out,
                weights: m.weights,
                init: bias,
                requant,
            };
            let sc = shortcut.map(|(s, input, (b, r))| PackedShortcut {
                input,
                conv: PackedConv {
                    k: s.k,
                    stride: s.stride,
                    c_in: s.c_in,
                    c_out: s.c_out,
                    weights: s.weights,
                    init: b,
                    requant: r,
                },
                to_main: r,
            });
            if kernels == Kernels::Avx2 {
                kernels::avx2::conv2d(x, &conv, sc.as_ref(), zp_out, relu, out)
            } else {
                kernels::avx512::conv2d(x, &conv, sc.as_ref(), zp_out, relu, out)
            }
        }
        _ => Err(KernelError::Unsupported),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blob::test_blob::{NET, emit};

    fn frame(seed: u8) -> [u8; 16 * 16 * 3] {
        core::array::from_fn(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
    }

    fn model(blob: &[u8]) -> Model<'_> {
        let len = u32::from_le_bytes(blob[8..12].try_into().unwrap()) as usize;
        Model::parse(&blob[..len], MAX_VIEW_SIDE, MAX_CLASSES).unwrap()
    }

    #[test]
    fn four_views_in_any_order_give_the_same_logits() {
        let blob = emit(&NET, 16, 3);
        let model = model(&blob);
        let plan = Plan::new(&model, Kernels::Portable, &[]).unwrap();
        let mut arena = Arena::new();
        assert_eq!(arena.infer(&plan), Err(InferenceError::MissingViews));
        for (k, v) in View::ALL.into_iter().enumerate() {
            assert_eq!(arena.put_view(&plan, v, &frame(k as u8)).unwrap(), k == 3);
        }
        let a = arena.infer(&plan).unwrap();
        assert_eq!(a.classes(), 3);
        let mut again = Arena::new();
        for (k, v) in View::ALL.into_iter().enumerate().rev() {
            again.put_view(&plan, v, &frame(k as u8)).unwrap();
        }
        assert_eq!(again.infer(&plan).unwrap(), a);
        assert_eq!(arena.put_view(&plan, View::Back, &[0; 10]), Err(InferenceError::FrameSize));
        // Rows as a link delivers them, a few at a time: the same logits.
        let row = 16 * 3;
        for (k, v) in View::ALL.into_iter().enumerate() {
            let f = frame(k as u8);
            assert_eq!(again.put_rows(&plan, v, 1, &f[..row]), Err(InferenceError::FrameSize), "rows in order");
            for (i, rows) in f.chunks(5 * row).enumerate() {
                assert_eq!(again.put_rows(&plan, v, 5 * i, rows).unwrap(), k == 3 && 5 * i + 5 >= 16);
            }
        }
        assert_eq!(again.infer(&plan).unwrap(), a);
    }

    #[test]
    fn every_kernel_set_gives_the_same_logits_and_an_inference_uses_up_the_views() {
        for net in [&NET[..], &crate::blob::test_blob::SPATIAL[..]] {
            same_logits_on_every_kernel_set(net);
        }
    }

    fn same_logits_on_every_kernel_set(net: &[(u8, u8, u8, u8, u16, u16)]) {
        let blob = emit(net, 16, 3);
        let model = model(&blob);
        let mut packed = [0u8; 8192];
        let n = pack_weights(&model, &mut packed).unwrap();
        assert_eq!(n, packed_len(&model));
        let mut arena = Arena::new();
        let mut run = |plan: &Plan, seed: u8| {
            for v in View::ALL {
                arena.put_view(plan, v, &frame(seed.wrapping_add(v.index() as u8))).unwrap();
            }
            let logits = arena.infer(plan);
            assert_eq!(arena.infer(plan), Err(InferenceError::MissingViews));
            logits
        };
        // The same network stored packed: no packed copy, the same logits.
        let mut stored_packed = [0u8; 8192];
        let len = crate::blob::pack_blob(&model, &mut stored_packed).unwrap();
        assert_eq!(len, crate::blob::packed_blob_len(&model));
        let packed_model = Model::parse(&stored_packed[..len], 64, 8).unwrap();
        assert!((0..packed_model.layers).filter_map(|i| packed_model.layer(i)).any(|l| l.packed));
        assert_eq!(packed_len(&packed_model), 0);
        // Packing a blob stored packed changes nothing.
        let mut again = [0u8; 8192];
        assert_eq!(crate::blob::pack_blob(&packed_model, &mut again), Ok(len));
        assert_eq!(again[..len], stored_packed[..len]);
        let portable = Plan::new(&model, Kernels::Portable, &[]).unwrap();
        for kernels in Kernels::available() {
            let plan = Plan::new(&model, kernels, &packed[..n]).unwrap();
            let from_packed_blob = Plan::new(&packed_model, kernels, &[]).unwrap();
            assert_eq!(plan.kernels(), kernels);
            for seed in [0, 77, 200] {
                let want = run(&portable, seed).unwrap();
                assert_eq!(run(&plan, seed).unwrap(), want, "{kernels:?}");
                assert_eq!(run(&from_packed_blob, seed).unwrap(), want, "{kernels:?}, blob stored packed");
            }
        }
    }

    #[test]
    fn a_plan_refuses_packed_weights_of_another_blob_or_too_few() {
        let blob = emit(&NET, 16, 3);
        let model = model(&blob);
        let mut packed = [0u8; 8192];
        let n = pack_weights(&model, &mut packed).unwrap();
        assert_eq!(pack_weights(&model, &mut packed[..n - 1]), Err(PlanError::PackedTooSmall(n)));
        if let Some(&simd) = Kernels::available().iter().find(|k| k.packed()) {
            assert_eq!(Plan::new(&model, simd, &packed[..n - 1]).err(), Some(PlanError::PackedTooSmall(n)));
            let mut other = packed;
            other[5] ^= 1; // another blob's CRC
            assert_eq!(Plan::new(&model, simd, &other[..n]).err(), Some(PlanError::PackedMismatch));
        }
        let mut arena = Arena::new();
        assert_eq!(arena.put_view(&Plan::EMPTY, View::Back, &frame(1)), Err(InferenceError::NotPlanned));
        let plan = Plan::new(&model, Kernels::Portable, &[]).unwrap();
        for v in View::ALL {
            arena.put_view(&plan, v, &frame(1)).unwrap();
        }
        assert_eq!(arena.infer(&Plan::EMPTY), Err(InferenceError::NotPlanned));
        // A plan that needs more bytes than the arena has is refused, not run.
        let mut small = Arena::<64>::sized();
        assert_eq!(small.put_view(&plan, View::Back, &frame(1)), Err(InferenceError::ArenaTooSmall));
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
        let mut packed = [0u8; 8192];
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
                parsed += 1;
                let Ok(n) = pack_weights(&model, &mut packed) else { continue };
                for kernels in Kernels::available() {
                    let Ok(plan) = Plan::new(&model, kernels, &packed[..n]) else { continue };
                    arena.clear();
                    for v in View::ALL {
                        let f = [rand() as u8; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3];
                        let _ = arena.put_view(&plan, v, &f[..model.view_side * model.view_side * 3]);
                    }
                    // Planned means it runs: no size or shape failure is left.
                    assert!(arena.infer(&plan).is_ok(), "{kernels:?}: planned but failed");
                    ran += 1;
                }
            }
        }
        // Most edits land in weights and still parse: the executor saw them.
        assert!(parsed > 500 && ran > 500, "parsed {parsed}, ran {ran}");
    }
}
