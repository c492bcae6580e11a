//! The model blob (`.hcm`): a checked view over `&[u8]`, in the manner of
//! smoltcp's wire layer. [`Model::parse`] checks every field once; the
//! accessors after it cannot fail or read out of bounds. Nothing is copied.
//!
//! All integers little-endian. Offsets count from the start of the blob.
//!
//! ```text
//! header, 32 bytes
//!    0  4  magic "HCM1"
//!    4  2  format version (FORMAT_VERSION)
//!    6  2  header length (32)
//!    8  4  total length of the blob, CRC included (exactly the bytes parsed:
//!          a longer slice is refused)
//!   12  2  view side (pixels; the input is the 2x2 tiling, twice that)
//!   14  1  classes (counts 0..classes)
//!   15  1  layers in the table
//!   16  4  f32 Fourier weight w1
//!   20  4  f32 input scale (zero point in the next byte)
//!   24  1  i8 input zero point
//!   25  1  the scores' count prior (Scores): 0 not recorded (blobs made
//!          before this byte was: the shipped ones folded the paper's in),
//!          1 as trained (balanced counts; the task's prior is applied at
//!          decision time, see the contract), 2 a prior folded into the
//!          classifier at export
//!   26  1  the objects it was trained on (Shape): 0 not recorded, 1 sphere,
//!          2 cylinder, 3 cube (names the paper's count frequencies)
//!   27  1  reserved, zero
//!   28  4  f32 classifier input scale s' (of z', see the contract; <= 1)
//! layer table, 32 bytes per layer, in execution order
//!    0  1  kind: 1 conv, 2 shortcut conv (reads the same input as the next
//!          conv; its accumulator adds into the conv after that, the block's
//!          second), 3 global average pool, 4 dense, 5 flatten (the map as
//!          one vector, cells in row-major order, channels innermost: output
//!          channels = side * side * input channels; same scale and zero
//!          point, no sections)
//!    1  1  flags: bit 0 ReLU; bit 1 projection (a dense layer of 128
//!          outputs after which the f32 Fourier stage runs; exactly one);
//!          bit 2 packed (conv and shortcut only: the weights are stored in
//!          the x86 SIMD kernels' layout, below)
//!    2  1  kernel side (1 or 3; 1 for pool, flatten and dense)
//!    3  1  stride (1 or 2; 1 for pool, flatten and dense)
//!    4  2  input channels
//!    6  2  output channels
//!    8  1  i8 input zero point
//!    9  1  i8 output zero point
//!   10  2  reserved, zero
//!   12  4  f32 output scale
//!   16  4  offset of the weights: i8, [c_out][k][k][c_in] (none for pool
//!          and flatten: zero); packed: the same bytes in blocks of 16
//!          output channels, each block the patch in groups of 4 taps, each
//!          group [lane][4]: weight (co, t) of a patch of `taps = k*k*c_in`
//!          at (co / 16) * ceil(taps / 4) * 64 + (t / 4) * 64 + (co % 16) * 4
//!          + t % 4, ceil(c_out / 16) * ceil(taps / 4) * 64 bytes, the places
//!          past c_out or taps zero
//!   20  4  offset of the biases: i32 per output channel (none for pool and
//!          flatten: zero)
//!   24  4  offset of the requantization: per output channel i32 m, u8 n,
//!          3 zero bytes (for a shortcut conv: its accumulator to the next
//!          conv's accumulator scale; none for flatten: zero)
//!   28  4  offset of the familiarity statistics (optional, on at most
//!          one layer: zero for none): on the global average pool, i32
//!          threshold, `classes` centroids of the pooled features, c_out i8
//!          each at the pool's output scale and zero point, then `classes` x
//!          c_out u16 weights; on the projection (blobs made before the pool
//!          carried them), i32 threshold, then `classes` centroids of z', 128
//!          i8 each at the classifier input scale s'; see the contract's
//!          "Familiarity"
//! data sections (each starts 4-aligned)
//! CRC-32 (IEEE 802.3, as zlib) of every byte before it, 4 bytes
//! ```
//!
//! The packed layout is the one the x86 SIMD kernels read
//! ([`crate::kernels::packed`]); every kernel set runs a blob in either
//! layout, with the same results. The host writes blobs unpacked; an x86
//! firmware image carries its blob packed ([`pack_blob`]), so the weights
//! sit in flash once, not twice.

use crate::kernels::{MAX_CHANNELS, MAX_VECTOR, packed};
use crate::quant::Requant;

pub const MAGIC: [u8; 4] = *b"HCM1";
pub const FORMAT_VERSION: u16 = 1;
pub const HEADER_LEN: usize = field::CLASSIFIER_INPUT_SCALE.end;
pub const LAYER_LEN: usize = field::layer::FAMILIARITY.end;
/// Bytes of one output channel's requantization entry (`m`, `n`, padding).
pub const REQUANT_LEN: usize = 8;
/// The CRC trailer.
pub const CRC_LEN: usize = 4;
/// Most layers a blob may list.
pub const MAX_LAYERS: usize = 32;

/// Byte ranges of the fields in the table above: the one place the layout's
/// offsets are written in code. [`Model::parse`], [`Header::emit`],
/// [`LayerRecord::emit`] and [`seal`] read and write through them.
pub mod field {
    use core::ops::Range;
    pub const MAGIC: Range<usize> = 0..4;
    pub const VERSION: Range<usize> = 4..6;
    pub const HEADER_LEN: Range<usize> = 6..8;
    pub const TOTAL_LEN: Range<usize> = 8..12;
    pub const VIEW_SIDE: Range<usize> = 12..14;
    pub const CLASSES: usize = 14;
    pub const LAYERS: usize = 15;
    pub const FOURIER_WEIGHT: Range<usize> = 16..20;
    pub const INPUT_SCALE: Range<usize> = 20..24;
    pub const INPUT_ZERO_POINT: usize = 24;
    pub const SCORES: usize = 25;
    pub const SHAPE: usize = 26;
    pub const RESERVED: usize = 27;
    pub const CLASSIFIER_INPUT_SCALE: Range<usize> = 28..32;

    /// A layer record's fields, from the record's start.
    pub mod layer {
        use core::ops::Range;
        pub const KIND: usize = 0;
        pub const FLAGS: usize = 1;
        pub const KERNEL: usize = 2;
        pub const STRIDE: usize = 3;
        pub const C_IN: Range<usize> = 4..6;
        pub const C_OUT: Range<usize> = 6..8;
        pub const ZP_IN: usize = 8;
        pub const ZP_OUT: usize = 9;
        pub const RESERVED: Range<usize> = 10..12;
        pub const SCALE_OUT: Range<usize> = 12..16;
        pub const WEIGHTS: Range<usize> = 16..20;
        pub const BIAS: Range<usize> = 20..24;
        pub const REQUANT: Range<usize> = 24..28;
        pub const FAMILIARITY: Range<usize> = 28..32;
    }

    /// A requantization entry's fields.
    pub mod requant {
        use core::ops::Range;
        pub const M: Range<usize> = 0..4;
        pub const N: usize = 4;
        pub const PADDING: Range<usize> = 5..8;
    }
}

/// Bits of a layer record's flags byte.
pub mod flag {
    pub const RELU: u8 = 1;
    pub const PROJECTION: u8 = 2;
    pub const PACKED: u8 = 4;
}

/// What count prior the blob's scores carry (header byte 25).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Scores {
    /// Made before the blob said (until then `export --prior` folded a prior
    /// in unrecorded; the shipped blobs had the paper's): the scores are
    /// used as they are, and a task's prior cannot be applied.
    NotRecorded,
    /// The model's own scores, trained on balanced counts: the task's prior
    /// is applied at decision time (`decide::Prior`).
    AsTrained,
    /// A count prior was folded into the classifier at export: the scores
    /// are used as they are, and another prior is refused.
    PriorFolded,
}

impl Scores {
    pub const fn code(self) -> u8 {
        match self {
            Scores::NotRecorded => 0,
            Scores::AsTrained => 1,
            Scores::PriorFolded => 2,
        }
    }

    pub const fn from_code(code: u8) -> Option<Scores> {
        match code {
            0 => Some(Scores::NotRecorded),
            1 => Some(Scores::AsTrained),
            2 => Some(Scores::PriorFolded),
            _ => None,
        }
    }

    /// Whether a task's prior may weigh these scores.
    pub const fn takes_a_prior(self) -> bool {
        matches!(self, Scores::AsTrained)
    }
}

/// The objects a model was trained to count (header byte 26).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Shape {
    NotRecorded,
    Sphere,
    Cylinder,
    Cube,
}

impl Shape {
    pub const fn code(self) -> u8 {
        match self {
            Shape::NotRecorded => 0,
            Shape::Sphere => 1,
            Shape::Cylinder => 2,
            Shape::Cube => 3,
        }
    }

    pub const fn from_code(code: u8) -> Option<Shape> {
        match code {
            0 => Some(Shape::NotRecorded),
            1 => Some(Shape::Sphere),
            2 => Some(Shape::Cylinder),
            3 => Some(Shape::Cube),
            _ => None,
        }
    }
}

/// Why a blob was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BlobError {
    /// Shorter than its header, table or stated length.
    Truncated,
    /// Longer than its stated length (a second blob, or bytes appended):
    /// refused rather than read as the first part alone.
    TrailingBytes,
    BadMagic,
    UnsupportedVersion(u16),
    /// The stored CRC differs from the computed one.
    BadCrc,
    /// A header field out of range (which field, by offset).
    BadHeader(u8),
    /// A layer record out of range or inconsistent (which layer).
    BadLayer(u8),
    /// The layers do not chain (channels or sides), or need larger buffers
    /// than the core was compiled with (which layer).
    Unsupported(u8),
}

impl core::fmt::Display for BlobError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            BlobError::Truncated => f.write_str("shorter than its header, layer table or stated length"),
            BlobError::TrailingBytes => f.write_str("longer than its stated length"),
            BlobError::BadMagic => f.write_str("not a model blob (no HCM1 magic)"),
            BlobError::UnsupportedVersion(v) => write!(f, "format version {v}, this core reads {FORMAT_VERSION}"),
            BlobError::BadCrc => f.write_str("its CRC does not match its bytes (damaged)"),
            BlobError::BadHeader(at) => write!(f, "header field at byte {at} out of range"),
            BlobError::BadLayer(l) => write!(f, "layer {l}: its record is out of range or inconsistent"),
            BlobError::Unsupported(l) => {
                write!(f, "layer {l}: the layers do not chain, or need larger buffers than this core was built with")
            }
        }
    }
}

impl core::error::Error for BlobError {}

/// What a layer does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LayerKind {
    Conv,
    /// A convolution of the current block's input whose accumulator is added
    /// into the block's second convolution, two layers on (see [`crate::quant`]).
    Shortcut,
    GlobalAveragePool,
    Dense,
    /// The map read as one vector (the spatial head): no arithmetic.
    Flatten,
}

/// How one layer is wired into the chain: the one statement of the rule
/// (the parser, the plan and the host's quantizer graph all read it here).
/// A shortcut reads the input of the convolution after it, and its
/// accumulator is added into the convolution two layers on (the block's
/// second); every other layer reads the output of the layer before it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Wiring {
    /// For a convolution: the shortcut layer whose accumulator it adds.
    pub adds: Option<usize>,
    /// For a shortcut: the convolution that adds its accumulator (`None`
    /// when layer `i + 2` is not a convolution: a malformed chain).
    pub added_by: Option<usize>,
}

/// The [`Wiring`] of layer `i` of a chain whose layer kinds `kind` gives
/// (`None` past the end).
pub fn wiring(kind: impl Fn(usize) -> Option<LayerKind>, i: usize) -> Wiring {
    let here = kind(i);
    let adds = (here == Some(LayerKind::Conv) && i >= 2 && kind(i - 2) == Some(LayerKind::Shortcut)).then(|| i - 2);
    let added_by = (here == Some(LayerKind::Shortcut) && kind(i + 2) == Some(LayerKind::Conv)).then_some(i + 2);
    Wiring { adds, added_by }
}

impl LayerKind {
    /// The kind byte of a layer record.
    pub const fn code(self) -> u8 {
        match self {
            LayerKind::Conv => 1,
            LayerKind::Shortcut => 2,
            LayerKind::GlobalAveragePool => 3,
            LayerKind::Dense => 4,
            LayerKind::Flatten => 5,
        }
    }

    /// Whether its record points at weights and biases (not a pool's or a flatten's).
    pub const fn has_weights(self) -> bool {
        matches!(self, LayerKind::Conv | LayerKind::Shortcut | LayerKind::Dense)
    }

    pub const fn from_code(code: u8) -> Option<LayerKind> {
        match code {
            1 => Some(LayerKind::Conv),
            2 => Some(LayerKind::Shortcut),
            3 => Some(LayerKind::GlobalAveragePool),
            4 => Some(LayerKind::Dense),
            5 => Some(LayerKind::Flatten),
            _ => None,
        }
    }
}

/// The header's values, to write a blob ([`Header::emit`]); the magic,
/// version, header length, total length and CRC are the layout's own
/// ([`seal`] writes the last two).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Header {
    pub view_side: u16,
    pub classes: u8,
    pub layers: u8,
    pub fourier_weight: f32,
    pub input_scale: f32,
    pub input_zero_point: i8,
    pub scores: Scores,
    pub shape: Shape,
    pub classifier_input_scale: f32,
}

impl Header {
    pub fn emit(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[field::MAGIC].copy_from_slice(&MAGIC);
        b[field::VERSION].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
        b[field::HEADER_LEN].copy_from_slice(&(HEADER_LEN as u16).to_le_bytes());
        b[field::VIEW_SIDE].copy_from_slice(&self.view_side.to_le_bytes());
        b[field::CLASSES] = self.classes;
        b[field::LAYERS] = self.layers;
        b[field::FOURIER_WEIGHT].copy_from_slice(&self.fourier_weight.to_le_bytes());
        b[field::INPUT_SCALE].copy_from_slice(&self.input_scale.to_le_bytes());
        b[field::INPUT_ZERO_POINT] = self.input_zero_point as u8;
        b[field::SCORES] = self.scores.code();
        b[field::SHAPE] = self.shape.code();
        b[field::CLASSIFIER_INPUT_SCALE].copy_from_slice(&self.classifier_input_scale.to_le_bytes());
        b
    }
}

/// One layer record's values, to write a blob ([`LayerRecord::emit`]):
/// section offsets from the blob's start (ignored for a pool's weights and
/// biases, which it has none of).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerRecord {
    pub kind: LayerKind,
    pub relu: bool,
    pub projection: bool,
    /// The weights are stored packed (see the layout).
    pub packed: bool,
    pub k: u8,
    pub stride: u8,
    pub c_in: u16,
    pub c_out: u16,
    pub zp_in: i8,
    pub zp_out: i8,
    pub scale_out: f32,
    pub weights: u32,
    pub bias: u32,
    pub requant: u32,
    /// The familiarity statistics' offset (0: none; the pool or the projection only).
    pub familiarity: u32,
}

impl LayerRecord {
    /// Read a record: `None` for an unknown kind, an unknown flag bit or a
    /// reserved byte that is not zero. The values' ranges and the sections
    /// are [`Model::parse`]'s to check.
    pub fn parse(r: &[u8; LAYER_LEN]) -> Option<LayerRecord> {
        use field::layer as f;
        let flags = r[f::FLAGS];
        if flags & !(flag::RELU | flag::PROJECTION | flag::PACKED) != 0 || r[f::RESERVED].iter().any(|&z| z != 0) {
            return None;
        }
        Some(LayerRecord {
            kind: LayerKind::from_code(r[f::KIND])?,
            relu: flags & flag::RELU != 0,
            projection: flags & flag::PROJECTION != 0,
            packed: flags & flag::PACKED != 0,
            k: r[f::KERNEL],
            stride: r[f::STRIDE],
            c_in: u16_at(r, f::C_IN.start),
            c_out: u16_at(r, f::C_OUT.start),
            zp_in: r[f::ZP_IN] as i8,
            zp_out: r[f::ZP_OUT] as i8,
            scale_out: f32_at(r, f::SCALE_OUT.start),
            weights: u32_at(r, f::WEIGHTS.start),
            bias: u32_at(r, f::BIAS.start),
            requant: u32_at(r, f::REQUANT.start),
            familiarity: u32_at(r, f::FAMILIARITY.start),
        })
    }

    pub fn emit(&self) -> [u8; LAYER_LEN] {
        use field::layer as f;
        let mut r = [0u8; LAYER_LEN];
        r[f::KIND] = self.kind.code();
        r[f::FLAGS] = if self.relu { flag::RELU } else { 0 }
            | if self.projection { flag::PROJECTION } else { 0 }
            | if self.packed { flag::PACKED } else { 0 };
        r[f::KERNEL] = self.k;
        r[f::STRIDE] = self.stride;
        r[f::C_IN].copy_from_slice(&self.c_in.to_le_bytes());
        r[f::C_OUT].copy_from_slice(&self.c_out.to_le_bytes());
        r[f::ZP_IN] = self.zp_in as u8;
        r[f::ZP_OUT] = self.zp_out as u8;
        r[f::SCALE_OUT].copy_from_slice(&self.scale_out.to_le_bytes());
        if self.kind.has_weights() {
            r[f::WEIGHTS].copy_from_slice(&self.weights.to_le_bytes());
            r[f::BIAS].copy_from_slice(&self.bias.to_le_bytes());
        }
        if self.kind != LayerKind::Flatten {
            r[f::REQUANT].copy_from_slice(&self.requant.to_le_bytes());
            r[f::FAMILIARITY].copy_from_slice(&self.familiarity.to_le_bytes());
        }
        r
    }
}

/// One output channel's requantization entry (`M = m * 2^-n`).
pub fn emit_requant(r: Requant) -> [u8; REQUANT_LEN] {
    let mut e = [0u8; REQUANT_LEN];
    e[field::requant::M].copy_from_slice(&r.m.to_le_bytes());
    e[field::requant::N] = r.n;
    e
}

/// Finish a blob whose last [`CRC_LEN`] bytes are the CRC's place: write
/// the total length into the header and the CRC of every byte before it.
pub fn seal(blob: &mut [u8]) -> Result<(), BlobError> {
    let total = blob.len();
    if total < HEADER_LEN + CRC_LEN {
        return Err(BlobError::Truncated);
    }
    let stated = u32::try_from(total).map_err(|_| BlobError::BadHeader(field::TOTAL_LEN.start as u8))?;
    blob[field::TOTAL_LEN].copy_from_slice(&stated.to_le_bytes());
    let body = total - CRC_LEN;
    let crc = crc32fast::hash(&blob[..body]);
    blob[body..].copy_from_slice(&crc.to_le_bytes());
    Ok(())
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_bits(u32_at(b, at))
}

/// One layer record, checked.
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a> {
    pub kind: LayerKind,
    pub relu: bool,
    /// The Fourier stage follows this layer.
    pub projection: bool,
    pub k: usize,
    pub stride: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub zp_in: i32,
    pub zp_out: i32,
    pub scale_out: f32,
    /// `c_out * k * k * c_in` bytes, to be read as i8 (empty for pool), or
    /// when `packed` in the packed layout ([`crate::kernels::packed`]).
    pub weights: &'a [u8],
    /// The weights are stored packed (a conv or shortcut only).
    pub packed: bool,
    bias: &'a [u8],
    requant: &'a [u8],
    /// The familiarity statistics (the pool's or the projection's; empty for none).
    familiarity: &'a [u8],
}

/// Which vector the familiarity statistics measure.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Measured {
    /// The pooled encoder features (the global average pool's output), with
    /// a weight per count and feature: what the encoder saw of the look,
    /// which the contrastive training does not teach it to forget.
    PooledFeatures,
    /// z' as the classifier reads it, unweighted (blobs made before the
    /// pool carried the statistics; SupCon maps another look onto the
    /// counts' clusters there, so it tells less).
    ClassifierInput,
}

/// What the blob knows of the captures it was made on (the export's
/// calibration set): where each count's vector lies, how much each value
/// spreads within a count, and how far from the nearest count a familiar
/// capture falls. The core measures every capture against it (the
/// contract's "Familiarity").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Statistics<'a> {
    /// The largest distance of a familiar capture.
    pub threshold: i32,
    /// The vector measured.
    pub measured: Measured,
    /// Values in a centroid (the measured vector's length).
    pub dim: usize,
    /// `classes` centroids of `dim` i8 each.
    centroids: &'a [u8],
    /// `classes` x `dim` u16 weights, little-endian (empty: every weight
    /// [`Statistics::UNIT_WEIGHT`], the classifier input's statistics).
    weights: &'a [u8],
}

impl<'a> Statistics<'a> {
    /// The weight that leaves a squared difference as it is: the distance
    /// is the weighted sum shifted right by [`Statistics::WEIGHT_SHIFT`].
    pub const UNIT_WEIGHT: u32 = 1 << Self::WEIGHT_SHIFT;
    pub const WEIGHT_SHIFT: u32 = 14;

    /// Bytes of the statistics of `classes` counts measured on `measured`,
    /// a vector of `dim` values.
    pub const fn len(classes: usize, dim: usize, measured: Measured) -> usize {
        match measured {
            Measured::PooledFeatures => 4 + classes * dim * 3,
            Measured::ClassifierInput => 4 + classes * dim,
        }
    }

    /// Read a section of [`Statistics::len`] bytes (the parser sized it).
    fn read(section: &'a [u8], classes: usize, dim: usize, measured: Measured) -> Option<Statistics<'a>> {
        let threshold = i32::from_le_bytes(*section.first_chunk::<4>()?);
        let (centroids, weights) = section.get(4..)?.split_at_checked(classes * dim)?;
        let weights_len = if measured == Measured::PooledFeatures { 2 * classes * dim } else { 0 };
        let weights_valid =
            weights.chunks_exact(2).all(|w| u16::from_le_bytes([w[0], w[1]]) as u32 <= 2 * Self::UNIT_WEIGHT);
        (threshold >= 0 && weights.len() == weights_len && weights_valid).then_some(Statistics {
            threshold,
            measured,
            dim,
            centroids,
            weights,
        })
    }

    /// The centroid of count `c` (empty past the last).
    pub fn centroid(&self, c: usize) -> &'a [u8] {
        self.centroids.get(c * self.dim..(c + 1) * self.dim).unwrap_or(&[])
    }

    /// The weight of value `i` for count `c` ([`Statistics::UNIT_WEIGHT`]
    /// without weights).
    pub fn weight(&self, c: usize, i: usize) -> u32 {
        let at = 2 * (c * self.dim + i);
        match self.weights.get(at..at + 2) {
            Some(w) => u16::from_le_bytes([w[0], w[1]]) as u32,
            None => Self::UNIT_WEIGHT,
        }
    }

    /// The least weighted squared distance from `v` (the measured vector,
    /// `dim` values) to a centroid: exact (the contract's "Familiarity").
    pub fn distance(&self, v: &[i8]) -> i32 {
        let classes = self.centroids.len() / self.dim.max(1);
        (0..classes)
            .map(|c| {
                let sum: i64 = v
                    .iter()
                    .zip(self.centroid(c))
                    .enumerate()
                    .map(|(i, (&a, &b))| (a as i64 - b as i8 as i64).pow(2) * self.weight(c, i) as i64)
                    .sum();
                (sum >> Self::WEIGHT_SHIFT) as i32
            })
            .min()
            .unwrap_or(0)
    }
}

/// The vector a layer's familiarity statistics would measure (`None`: a
/// layer that may not carry them).
fn measured(kind: LayerKind, projection: bool) -> Option<Measured> {
    match (kind, projection) {
        (LayerKind::GlobalAveragePool, _) => Some(Measured::PooledFeatures),
        (LayerKind::Dense, true) => Some(Measured::ClassifierInput),
        _ => None,
    }
}

impl Layer<'_> {
    /// Bias of output channel `c` (0 past the end; the parser sized them).
    pub fn bias(&self, c: usize) -> i32 {
        if (c + 1) * 4 <= self.bias.len() { u32_at(self.bias, c * 4) as i32 } else { 0 }
    }

    /// Requantization of output channel `c`.
    pub fn requant(&self, c: usize) -> Requant {
        use field::requant as f;
        match self.requant.get(c * REQUANT_LEN..(c + 1) * REQUANT_LEN) {
            Some(e) => Requant { m: u32_at(e, f::M.start) as i32, n: e[f::N] },
            None => Requant::ZERO,
        }
    }
}

impl Layer<'_> {
    /// The section contents are in range: weights symmetric (never -128),
    /// multipliers valid, padding zero, biases under 2^30 (keeps the
    /// accumulator inside i32, see the contract).
    fn values_valid(&self) -> bool {
        if self.kind == LayerKind::Flatten {
            return true; // no sections
        }
        let taps = self.k * self.k * self.c_in;
        !self.weights.contains(&0x80)
            && (!self.packed || packed::padding_is_zero(self.weights, taps, self.c_out))
            && (0..self.c_out).all(|c| {
                self.requant(c).is_valid()
                    && self.requant[c * REQUANT_LEN..][field::requant::PADDING].iter().all(|&z| z == 0)
                    && self.bias(c).unsigned_abs() < 1 << 30
            })
    }
}

/// A parsed blob.
#[derive(Clone, Copy, Debug)]
pub struct Model<'a> {
    bytes: &'a [u8],
    pub view_side: usize,
    pub classes: usize,
    pub layers: usize,
    pub fourier_weight: f32,
    pub input_scale: f32,
    pub input_zero_point: i32,
    /// The count prior the scores carry.
    pub scores: Scores,
    /// The objects it was trained on.
    pub shape: Shape,
    /// Scale of the classifier's int8 input `z'`.
    pub classifier_input_scale: f32,
}

fn section(bytes: &[u8], offset: u32, len: usize) -> Option<&[u8]> {
    let start = offset as usize;
    if !start.is_multiple_of(4) || start < HEADER_LEN {
        return None;
    }
    bytes.get(start..start.checked_add(len)?)
}

fn finite_positive(x: f32) -> bool {
    x.is_finite() && x > 0.0
}

impl<'a> Model<'a> {
    /// Check everything; `max_side` and `max_classes` are the sizes the
    /// caller's buffers were compiled for.
    pub fn parse(bytes: &'a [u8], max_side: usize, max_classes: usize) -> Result<Model<'a>, BlobError> {
        use field as f;
        // A header field out of range, named by its offset.
        let bad = |at: usize| BlobError::BadHeader(at as u8);
        if bytes.len() < HEADER_LEN + CRC_LEN {
            return Err(BlobError::Truncated);
        }
        if bytes[f::MAGIC] != MAGIC {
            return Err(BlobError::BadMagic);
        }
        let version = u16_at(bytes, f::VERSION.start);
        if version != FORMAT_VERSION {
            return Err(BlobError::UnsupportedVersion(version));
        }
        if u16_at(bytes, f::HEADER_LEN.start) as usize != HEADER_LEN {
            return Err(bad(f::HEADER_LEN.start));
        }
        let total = u32_at(bytes, f::TOTAL_LEN.start) as usize;
        if total > bytes.len() {
            return Err(BlobError::Truncated);
        }
        if total < bytes.len() && total >= HEADER_LEN + CRC_LEN {
            return Err(BlobError::TrailingBytes);
        }
        if total < HEADER_LEN + CRC_LEN {
            return Err(bad(f::TOTAL_LEN.start));
        }
        let bytes = &bytes[..total];
        let body = total - CRC_LEN;
        if crc32fast::hash(&bytes[..body]) != u32_at(bytes, body) {
            return Err(BlobError::BadCrc);
        }
        let view_side = u16_at(bytes, f::VIEW_SIDE.start) as usize;
        if view_side == 0 || view_side > max_side {
            return Err(bad(f::VIEW_SIDE.start));
        }
        let classes = bytes[f::CLASSES] as usize;
        if classes < 2 || classes > max_classes {
            return Err(bad(f::CLASSES));
        }
        let layers = bytes[f::LAYERS] as usize;
        if layers == 0 || layers > MAX_LAYERS {
            return Err(bad(f::LAYERS));
        }
        let fourier_weight = f32_at(bytes, f::FOURIER_WEIGHT.start);
        if !fourier_weight.is_finite() || fourier_weight < 0.0 {
            return Err(bad(f::FOURIER_WEIGHT.start));
        }
        let input_scale = f32_at(bytes, f::INPUT_SCALE.start);
        if !finite_positive(input_scale) {
            return Err(bad(f::INPUT_SCALE.start));
        }
        let scores = Scores::from_code(bytes[f::SCORES]).ok_or(bad(f::SCORES))?;
        let shape = Shape::from_code(bytes[f::SHAPE]).ok_or(bad(f::SHAPE))?;
        if bytes[f::RESERVED] != 0 {
            return Err(bad(f::RESERVED));
        }
        let classifier_input_scale = f32_at(bytes, f::CLASSIFIER_INPUT_SCALE.start);
        if !finite_positive(classifier_input_scale) || classifier_input_scale > 1.0 {
            return Err(bad(f::CLASSIFIER_INPUT_SCALE.start));
        }
        if HEADER_LEN + layers * LAYER_LEN > body {
            return Err(BlobError::Truncated);
        }
        let model = Model {
            bytes,
            view_side,
            classes,
            layers,
            fourier_weight,
            input_scale,
            input_zero_point: bytes[f::INPUT_ZERO_POINT] as i8 as i32,
            scores,
            shape,
            classifier_input_scale,
        };
        for i in 0..layers {
            model.view(i).filter(Layer::values_valid).ok_or(BlobError::BadLayer(i as u8))?;
        }
        // The chain: channels, sides and zero points must follow from layer to
        // layer; after the pool or the flatten only dense layers, flat vectors.
        let mut side = 2 * view_side;
        let mut channels = 3;
        let mut zero_point = model.input_zero_point;
        // The scale of the last convolution's output (what a flatten keeps).
        let mut map_scale: Option<f32> = None;
        let mut flat = false;
        for i in 0..layers {
            let l = model.view(i).ok_or(BlobError::BadLayer(i as u8))?;
            let unsupported = BlobError::Unsupported(i as u8);
            // A shortcut reads the same input as the conv after it; the chain
            // continues from that conv.
            if l.c_in != channels || l.zp_in != zero_point || flat != (l.kind == LayerKind::Dense) {
                return Err(unsupported);
            }
            // Only a flatten's and a dense layer's vectors may be longer than
            // a map's channels.
            if l.c_out > MAX_CHANNELS && l.kind != LayerKind::Flatten {
                return Err(unsupported);
            }
            match l.kind {
                LayerKind::Conv => {
                    side = crate::kernels::out_side(side, l.k, l.stride);
                    // No output may be larger than the arena's largest slot.
                    if side * side * l.c_out > crate::limits::WIDE_LEN {
                        return Err(unsupported);
                    }
                    channels = l.c_out;
                    zero_point = l.zp_out;
                    map_scale = Some(l.scale_out);
                }
                LayerKind::Shortcut => {
                    // Then the block: conv1 on the same input, conv2 on conv1's
                    // output ([`wiring`]), both landing where the shortcut does.
                    let into = wiring(|j| model.view(j).map(|v| v.kind), i).added_by.ok_or(unsupported)?;
                    let conv1 = model.view(i + 1).filter(|n| n.kind == LayerKind::Conv).ok_or(unsupported)?;
                    let conv2 = model.view(into).ok_or(unsupported)?;
                    if conv1.c_out != l.c_out || conv1.stride != l.stride || conv2.c_out != l.c_out || conv2.stride != 1
                    {
                        return Err(unsupported);
                    }
                }
                LayerKind::GlobalAveragePool => {
                    flat = true;
                    channels = l.c_out;
                    zero_point = l.zp_out;
                }
                LayerKind::Flatten => {
                    // Every cell of a convolution's map, as they are (not the
                    // network input: the spatial head flattens its narrowing).
                    if l.c_out != side * side * l.c_in
                        || l.zp_out != l.zp_in
                        || map_scale.is_none_or(|s| s.to_bits() != l.scale_out.to_bits())
                    {
                        return Err(unsupported);
                    }
                    flat = true;
                    channels = l.c_out;
                }
                LayerKind::Dense => {
                    channels = l.c_out;
                    // The Fourier stage hands the next layer z' at zero point 0.
                    zero_point = if l.projection { 0 } else { l.zp_out };
                }
            }
        }
        // At most one set of familiarity statistics.
        let mut with_statistics = (0..layers).filter(|&i| model.view(i).is_some_and(|l| !l.familiarity.is_empty()));
        if let Some(second) = with_statistics.nth(1) {
            return Err(BlobError::BadLayer(second as u8));
        }
        let last = layers - 1;
        let projections = (0..layers).filter(|&i| model.view(i).is_some_and(|l| l.projection)).count();
        let projection_last = model.view(last).is_some_and(|l| l.projection);
        if channels != classes
            || projections != 1
            || projection_last
            || model.view(last).is_none_or(|l| l.kind != LayerKind::Dense)
        {
            return Err(BlobError::Unsupported(last as u8));
        }
        Ok(model)
    }

    /// Layer `i`'s record: kinds, shapes and sections in bounds (the values
    /// inside the sections are checked once, by [`Layer::values_valid`] in
    /// [`Model::parse`]).
    fn view(&self, i: usize) -> Option<Layer<'a>> {
        if i >= self.layers {
            return None;
        }
        let b = self.bytes;
        let r = b.get(HEADER_LEN + i * LAYER_LEN..HEADER_LEN + (i + 1) * LAYER_LEN)?;
        let rec = LayerRecord::parse(r.try_into().ok()?)?;
        let kind = rec.kind;
        let (k, stride) = (rec.k as usize, rec.stride as usize);
        let (c_in, c_out) = (rec.c_in as usize, rec.c_out as usize);
        // A dense layer may read a flattened map, a flatten write one;
        // [`Model::parse`] holds every other layer to MAX_CHANNELS.
        if c_in == 0 || c_out == 0 || c_in > MAX_VECTOR || c_out > MAX_VECTOR {
            return None;
        }
        if kind != LayerKind::Dense && c_in > MAX_CHANNELS {
            return None;
        }
        let spatial = matches!(kind, LayerKind::Conv | LayerKind::Shortcut);
        if spatial && !((k == 1 || k == 3) && (stride == 1 || stride == 2)) {
            return None;
        }
        if !spatial && (k != 1 || stride != 1 || rec.packed) {
            return None;
        }
        if kind == LayerKind::GlobalAveragePool && c_in != c_out {
            return None;
        }
        if rec.projection && (kind != LayerKind::Dense || c_out != crate::fourier::N) {
            return None;
        }
        if !finite_positive(rec.scale_out) {
            return None;
        }
        let weights_len = if rec.packed { packed::packed_len(k, c_in, c_out) } else { c_out * k * k * c_in };
        let (weights, bias) = if kind.has_weights() {
            (section(b, rec.weights, weights_len)?, section(b, rec.bias, 4 * c_out)?)
        } else {
            (&b[..0], &b[..0])
        };
        // Only the pool (weighted) or the projection (older blobs) may carry
        // the familiarity statistics.
        let familiarity = match (rec.familiarity, measured(kind, rec.projection)) {
            (0, _) => &b[..0],
            (at, Some(m)) => section(b, at, Statistics::len(self.classes, c_out, m))
                .filter(|s| Statistics::read(s, self.classes, c_out, m).is_some())?,
            (_, None) => return None,
        };
        let requant = if kind == LayerKind::Flatten {
            if rec.weights != 0 || rec.bias != 0 || rec.requant != 0 || rec.relu {
                return None;
            }
            &b[..0]
        } else {
            section(b, rec.requant, REQUANT_LEN * c_out)?
        };
        Some(Layer {
            kind,
            relu: rec.relu,
            projection: rec.projection,
            k,
            stride,
            c_in,
            c_out,
            zp_in: rec.zp_in as i32,
            zp_out: rec.zp_out as i32,
            scale_out: rec.scale_out,
            weights,
            packed: rec.packed,
            bias,
            requant,
            familiarity,
        })
    }

    /// The familiarity statistics, if the blob carries them (blobs made
    /// before they were, or without labelled calibration captures, do not:
    /// their captures' familiarity cannot be told).
    pub fn statistics(&self) -> Option<Statistics<'a>> {
        let layer = (0..self.layers).filter_map(|i| self.view(i)).find(|l| !l.familiarity.is_empty())?;
        Statistics::read(layer.familiarity, self.classes, layer.c_out, measured(layer.kind, layer.projection)?)
    }

    /// Layer `i` of the table (`None` past the end).
    pub fn layer(&self, i: usize) -> Option<Layer<'a>> {
        self.view(i)
    }

    /// The whole blob, CRC included.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
}

/// Bytes [`pack_blob`] writes for `model`.
pub fn packed_blob_len(model: &Model) -> usize {
    let mut at = HEADER_LEN + model.layers * LAYER_LEN;
    for l in (0..model.layers).filter_map(|i| model.view(i)) {
        at += packed_sections_len(&l);
    }
    at + CRC_LEN
}

/// A layer's sections as [`pack_blob`] lays them out: weights (packed for a
/// conv or shortcut), padded to 4, biases, multipliers.
fn packed_sections_len(l: &Layer) -> usize {
    let weights = match l.kind {
        LayerKind::Conv | LayerKind::Shortcut => packed::packed_len(l.k, l.c_in, l.c_out),
        _ => l.weights.len(),
    };
    weights.next_multiple_of(4) + l.bias.len() + l.requant.len() + l.familiarity.len().next_multiple_of(4)
}

/// Copy `bytes` to `out[*at..]`, move `*at` past them (to a multiple of 4);
/// returns their offset.
fn put(out: &mut [u8], bytes: &[u8], at: &mut usize) -> u32 {
    let offset = *at as u32;
    out[*at..*at + bytes.len()].copy_from_slice(bytes);
    *at += bytes.len().next_multiple_of(4);
    offset
}

/// `model` with every conv's and shortcut's weights in the packed layout,
/// into `out[..packed_blob_len(model)]`; returns that length. Everything else
/// is the blob's own: the same network, the same results on every kernel set,
/// its own CRC. Made once, ahead of a firmware image's link, where the SIMD
/// kernels would otherwise need a packed copy of the weights beside the blob.
pub fn pack_blob(model: &Model, out: &mut [u8]) -> Result<usize, BlobError> {
    let len = packed_blob_len(model);
    let out = out.get_mut(..len).ok_or(BlobError::Truncated)?;
    out.fill(0);
    out[..HEADER_LEN].copy_from_slice(&model.bytes[..HEADER_LEN]);
    let mut at = HEADER_LEN + model.layers * LAYER_LEN;
    for i in 0..model.layers {
        let bad = BlobError::BadLayer(i as u8);
        let record = &model.bytes[HEADER_LEN + i * LAYER_LEN..][..LAYER_LEN];
        let mut rec = LayerRecord::parse(record.try_into().map_err(|_| bad)?).ok_or(bad)?;
        let l = model.view(i).ok_or(bad)?;
        match l.kind {
            LayerKind::Conv | LayerKind::Shortcut => {
                rec.weights = at as u32;
                let n = packed::packed_len(l.k, l.c_in, l.c_out);
                if l.packed {
                    out[at..at + n].copy_from_slice(l.weights);
                } else {
                    packed::pack(l.weights, (l.k, l.c_in, l.c_out), &mut out[at..at + n]).map_err(|_| bad)?;
                }
                rec.packed = true;
                at += n.next_multiple_of(4);
            }
            LayerKind::Dense => rec.weights = put(out, l.weights, &mut at),
            _ => {}
        }
        if l.kind.has_weights() {
            rec.bias = put(out, l.bias, &mut at);
        }
        if l.kind != LayerKind::Flatten {
            rec.requant = put(out, l.requant, &mut at);
        }
        if !l.familiarity.is_empty() {
            rec.familiarity = put(out, l.familiarity, &mut at);
        }
        out[HEADER_LEN + i * LAYER_LEN..][..LAYER_LEN].copy_from_slice(&rec.emit());
    }
    seal(out)?;
    Ok(len)
}

/// Blobs for the core's own tests.
#[cfg(test)]
pub(crate) mod test_blob {
    use super::*;

    /// A tiny emitter for tests, on the layout's own writers: layers given
    /// as (kind code, flags, k, stride, c_in, c_out).
    pub fn emit(layers: &[(u8, u8, u8, u8, u16, u16)], side: u16, classes: u8) -> [u8; 8192] {
        let mut b = [0u8; 8192];
        let header = Header {
            view_side: side,
            classes,
            layers: layers.len() as u8,
            fourier_weight: 0.5,
            input_scale: 1.0 / 64.0,
            input_zero_point: 0,
            scores: Scores::AsTrained,
            shape: Shape::NotRecorded,
            classifier_input_scale: 1.0 / 127.0,
        };
        b[..HEADER_LEN].copy_from_slice(&header.emit());
        let mut at = HEADER_LEN + layers.len() * LAYER_LEN;
        for (i, &(kind, flags, k, stride, c_in, c_out)) in layers.iter().enumerate() {
            let kind = LayerKind::from_code(kind).expect("a known kind");
            let mut record = LayerRecord {
                kind,
                relu: flags & flag::RELU != 0,
                projection: flags & flag::PROJECTION != 0,
                packed: false,
                k,
                stride,
                c_in,
                c_out,
                zp_in: 0,
                zp_out: 0,
                scale_out: 0.1,
                weights: 0,
                bias: 0,
                requant: 0,
                familiarity: 0,
            };
            let (c_in, c_out, k) = (c_in as usize, c_out as usize, k as usize);
            if kind.has_weights() {
                record.weights = at as u32;
                for w in 0..c_out * k * k * c_in {
                    b[at + w] = (w % 7) as u8;
                }
                at = (at + c_out * k * k * c_in).next_multiple_of(4);
                record.bias = at as u32;
                at += 4 * c_out;
            }
            if kind != LayerKind::Flatten {
                record.requant = at as u32;
                for _ in 0..c_out {
                    b[at..at + REQUANT_LEN].copy_from_slice(&emit_requant(Requant { m: 1 << 30, n: 40 }));
                    at += REQUANT_LEN;
                }
            }
            b[HEADER_LEN + i * LAYER_LEN..][..LAYER_LEN].copy_from_slice(&record.emit());
        }
        seal(&mut b[..at + CRC_LEN]).expect("room for the header");
        b
    }

    pub const NET: [(u8, u8, u8, u8, u16, u16); 7] = [
        (1, 1, 3, 2, 3, 4),   // stem, ReLU
        (2, 0, 1, 2, 4, 6),   // shortcut
        (1, 1, 3, 2, 4, 6),   // conv1
        (1, 1, 3, 1, 6, 6),   // conv2 (+ shortcut)
        (3, 0, 1, 1, 6, 6),   // pool
        (4, 2, 1, 1, 6, 128), // projection
        (4, 0, 1, 1, 128, 3), // logits
    ];

    /// [`NET`] with the spatial head: a 1x1 narrowing and the flatten (16 px
    /// views: an 8 x 8 last map of 2 channels, 128 values).
    pub const SPATIAL: [(u8, u8, u8, u8, u16, u16); 9] = [
        (1, 1, 3, 2, 3, 4),   // stem, ReLU
        (2, 0, 1, 2, 4, 6),   // shortcut
        (1, 1, 3, 2, 4, 6),   // conv1
        (1, 1, 3, 1, 6, 6),   // conv2 (+ shortcut)
        (1, 1, 1, 1, 6, 2),   // the narrowing, ReLU
        (5, 0, 1, 1, 2, 128), // flatten
        (4, 1, 1, 1, 128, 8), // head, ReLU
        (4, 2, 1, 1, 8, 128), // projection
        (4, 0, 1, 1, 128, 3), // logits
    ];
}

#[cfg(test)]
mod tests {
    use super::test_blob::{NET, emit};
    use super::*;

    fn total(b: &[u8]) -> usize {
        u32_at(b, 8) as usize
    }

    fn recrc(b: &mut [u8]) {
        let body = total(b) - 4;
        let crc = crc32fast::hash(&b[..body]);
        b[body..body + 4].copy_from_slice(&crc.to_le_bytes());
    }

    #[test]
    fn a_shortcut_adds_into_the_convolution_two_layers_on() {
        use LayerKind::*;
        let chain = [Conv, Shortcut, Conv, Conv, GlobalAveragePool, Dense];
        let w = |i| wiring(|j| chain.get(j).copied(), i);
        assert_eq!(w(1), Wiring { adds: None, added_by: Some(3) });
        assert_eq!(w(3), Wiring { adds: Some(1), added_by: None });
        assert_eq!(w(2), Wiring { adds: None, added_by: None }, "the block's first conv adds nothing");
        assert_eq!(w(0), Wiring { adds: None, added_by: None });
        // A shortcut with no convolution two layers on is wired to nothing.
        let short = [Shortcut, Conv, GlobalAveragePool];
        assert_eq!(wiring(|j| short.get(j).copied(), 0).added_by, None);
    }

    #[test]
    fn a_well_formed_blob_parses_and_reads_back() {
        let b = emit(&NET, 16, 3);
        let m = Model::parse(&b[..total(&b)], 64, 8).expect("parses");
        assert_eq!((m.view_side, m.classes, m.layers, m.fourier_weight), (16, 3, 7, 0.5));
        let l = m.layer(1).unwrap();
        assert_eq!((l.kind, l.k, l.stride, l.c_in, l.c_out), (LayerKind::Shortcut, 1, 2, 4, 6));
        assert_eq!(l.requant(5), Requant { m: 1 << 30, n: 40 });
        assert!(m.layer(5).unwrap().projection && m.layer(7).is_none());
        assert_eq!(m.bytes().len(), total(&b));
    }

    #[test]
    fn a_flatten_has_no_sections_and_must_hold_the_whole_map() {
        use super::test_blob::SPATIAL;
        let b = emit(&SPATIAL, 16, 3);
        let m = Model::parse(&b[..total(&b)], 64, 8).expect("parses");
        let f = m.layer(5).unwrap();
        assert_eq!((f.kind, f.c_in, f.c_out, f.weights.len()), (LayerKind::Flatten, 2, 128, 0));
        assert_eq!(m.layer(6).unwrap().c_in, 128);
        // Fewer values than the map's cells times channels, or a section: refused.
        let mut short = SPATIAL;
        short[5].5 = 64;
        short[6].4 = 64;
        let c = emit(&short, 16, 3);
        assert_eq!(Model::parse(&c[..total(&c)], 64, 8).unwrap_err(), BlobError::Unsupported(5));
        let mut c = b;
        let requant = HEADER_LEN + 5 * LAYER_LEN + field::layer::REQUANT.start;
        c[requant] = 64;
        recrc(&mut c);
        assert_eq!(Model::parse(&c[..total(&c)], 64, 8).unwrap_err(), BlobError::BadLayer(5));
        // The network input is not a map to flatten (2 px views: 4 x 4 x 3 = 48 values).
        let first = [(5, 0, 1, 1, 3, 48), (4, 1, 1, 1, 48, 8), (4, 2, 1, 1, 8, 128), (4, 0, 1, 1, 128, 3)];
        let c = emit(&first, 2, 3);
        assert_eq!(Model::parse(&c[..total(&c)], 64, 8).unwrap_err(), BlobError::Unsupported(0));
        // A flatten after the pool (a vector) is not a map to flatten.
        let late = [NET[0], NET[1], NET[2], NET[3], NET[4], (5, 0, 1, 1, 6, 6), NET[5], NET[6]];
        let c = emit(&late, 16, 3);
        assert!(Model::parse(&c[..total(&c)], 64, 8).is_err());
    }

    #[test]
    fn every_truncation_and_every_flipped_byte_is_an_error() {
        let b = emit(&NET, 16, 3);
        let n = total(&b);
        for len in 0..n {
            assert!(Model::parse(&b[..len], 64, 8).is_err(), "truncated to {len}");
        }
        for at in 0..n {
            for bit in [0x01u8, 0x80] {
                let mut c = b;
                c[at] ^= bit;
                assert!(Model::parse(&c[..n], 64, 8).is_err(), "byte {at} bit {bit:#x}");
            }
        }
    }

    #[test]
    fn fields_out_of_range_are_named_even_with_a_good_crc() {
        let check = |edit: &dyn Fn(&mut [u8]), want: BlobError| {
            let mut b = emit(&NET, 16, 3);
            edit(&mut b);
            recrc(&mut b);
            assert_eq!(Model::parse(&b[..total(&b)], 64, 8).unwrap_err(), want);
        };
        check(&|b| b[0] = b'X', BlobError::BadMagic);
        check(&|b| b[4] = 9, BlobError::UnsupportedVersion(9));
        check(&|b| b[12] = 200, BlobError::BadHeader(12)); // wider than the compiled buffers
        check(&|b| b[14] = 1, BlobError::BadHeader(14));
        check(&|b| b[20..24].copy_from_slice(&f32::NAN.to_le_bytes()), BlobError::BadHeader(20));
        check(&|b| b[field::SCORES] = 3, BlobError::BadHeader(25)); // no such count prior
        check(&|b| b[field::SHAPE] = 4, BlobError::BadHeader(26)); // no such shape
        check(&|b| b[field::RESERVED] = 1, BlobError::BadHeader(27));
        let layer = |i: usize, field: usize| HEADER_LEN + i * LAYER_LEN + field;
        check(&|b| b[layer(2, 0)] = 7, BlobError::BadLayer(2)); // unknown kind
        check(&|b| b[layer(0, 2)] = 5, BlobError::BadLayer(0)); // 5x5 kernel
        check(&|b| b[layer(0, 16)] = 0xff, BlobError::BadLayer(0)); // weights out of bounds
        check(&|b| b[layer(3, 4)] = 5, BlobError::Unsupported(3)); // channels do not chain
        check(&|b| b[layer(2, 3)] = 1, BlobError::Unsupported(1)); // shortcut stride != conv1 stride
        check(&|b| b[layer(5, 1)] = 0, BlobError::Unsupported(6)); // no projection layer
        check(&|b| b[layer(4, 1)] = 2, BlobError::BadLayer(4)); // a pool cannot be the projection
        check(&|b| b[layer(2, 8)] = 3, BlobError::Unsupported(2)); // zero point does not follow
        check(
            &|b| {
                let w = u32_at(b, layer(0, 16)) as usize;
                b[w] = 0x80; // -128 in a symmetric weight
            },
            BlobError::BadLayer(0),
        );
        check(
            &|b| {
                let q = u32_at(b, layer(6, 24)) as usize;
                b[q + 4] = 0; // shift 0
            },
            BlobError::BadLayer(6),
        );
        check(&|b| b[layer(5, 1)] |= flag::PACKED, BlobError::BadLayer(5)); // a dense layer stored packed
    }

    #[test]
    fn a_blob_stored_packed_keeps_its_padding_zero() {
        let b = emit(&NET, 16, 3);
        let model = Model::parse(&b[..total(&b)], 64, 8).unwrap();
        let mut p = [0u8; 8192];
        let len = pack_blob(&model, &mut p).unwrap();
        let packed = Model::parse(&p[..len], 64, 8).unwrap();
        for i in 0..model.layers {
            let (a, b) = (model.layer(i).unwrap(), packed.layer(i).unwrap());
            assert_eq!(b.packed, matches!(a.kind, LayerKind::Conv | LayerKind::Shortcut), "layer {i}");
            assert_eq!((a.bias(0), a.requant(0), a.c_out), (b.bias(0), b.requant(0), b.c_out), "layer {i}");
        }
        // The stem: 27 taps in 7 groups, so tap 27 of channel 0 is padding.
        let w = u32_at(&p, HEADER_LEN + 16) as usize;
        p[w + 6 * 64 + 3] = 1;
        recrc(&mut p[..len]);
        assert_eq!(Model::parse(&p[..len], 64, 8).unwrap_err(), BlobError::BadLayer(0));
        assert_eq!(pack_blob(&model, &mut p[..len - 1]), Err(BlobError::Truncated));
    }

    /// `emit(&NET, 16, 3)` with familiarity statistics for a vector of
    /// `dim` values (threshold, three centroids, then `weights` of each count
    /// and value if any) appended and pointed to from layer `layer`'s record.
    fn with_statistics(layer: usize, threshold: i32, dim: usize, weights: Option<u16>) -> ([u8; 8192], usize) {
        let mut b = emit(&NET, 16, 3);
        let at = total(&b) - CRC_LEN;
        b[at..at + 4].copy_from_slice(&threshold.to_le_bytes());
        for (i, v) in b[at + 4..at + 4 + 3 * dim].iter_mut().enumerate() {
            *v = (i % 7) as u8;
        }
        let mut end = at + 4 + 3 * dim;
        if let Some(w) = weights {
            for k in 0..3 * dim {
                b[end + 2 * k..end + 2 * k + 2].copy_from_slice(&w.to_le_bytes());
            }
            end += 6 * dim;
        }
        let tail = HEADER_LEN + layer * LAYER_LEN + field::layer::FAMILIARITY.start;
        b[tail..tail + 4].copy_from_slice(&(at as u32).to_le_bytes());
        end += CRC_LEN;
        seal(&mut b[..end]).unwrap();
        (b, end)
    }

    #[test]
    fn familiarity_statistics_hang_off_the_pool_or_the_projection_and_survive_packing() {
        let projection = (0..NET.len()).find(|&i| NET[i].1 & flag::PROJECTION != 0).unwrap();
        let pool = (0..NET.len()).find(|&i| NET[i].0 == 3).unwrap();
        // On the projection (older blobs): z' centroids, every weight the unit.
        let (b, len) = with_statistics(projection, 300, 128, None);
        let model = Model::parse(&b[..len], 64, 8).unwrap();
        let stats = model.statistics().expect("statistics");
        assert_eq!((stats.threshold, stats.measured, stats.dim), (300, Measured::ClassifierInput, 128));
        assert_eq!(&stats.centroid(1)[..3], &[2, 3, 4]);
        assert!(stats.centroid(3).is_empty());
        // The least squared distance, exactly: the zero vector to centroid 0.
        let sq = |c: usize| stats.centroid(c).iter().map(|&v| (v as i8 as i32).pow(2)).sum::<i32>();
        assert_eq!(stats.distance(&[0; 128]), (0..3).map(sq).min().unwrap());
        let mut p = [0u8; 8192];
        let n = pack_blob(&model, &mut p).unwrap();
        assert_eq!(Model::parse(&p[..n], 64, 8).unwrap().statistics(), Some(stats));
        // On the pool: six pooled features, weighted (here all 3/4 of the unit).
        let (b, len) = with_statistics(pool, 20, 6, Some(3 << 12));
        let model = Model::parse(&b[..len], 64, 8).unwrap();
        let stats = model.statistics().expect("statistics");
        assert_eq!((stats.threshold, stats.measured, stats.dim), (20, Measured::PooledFeatures, 6));
        assert_eq!(stats.centroid(1), &[6, 0, 1, 2, 3, 4]);
        assert_eq!(stats.weight(2, 5), 3 << 12);
        let weighted = |c: usize| {
            let sum: i64 = stats.centroid(c).iter().map(|&v| (v as i8 as i64 - 1).pow(2) * (3 << 12)).sum();
            (sum >> 14) as i32
        };
        assert_eq!(stats.distance(&[1; 6]), (0..3).map(weighted).min().unwrap());
        let n = pack_blob(&model, &mut p).unwrap();
        assert_eq!(Model::parse(&p[..n], 64, 8).unwrap().statistics(), Some(stats));
        // Blobs without them say so; on another layer, with a negative
        // threshold, or with a weight above twice the unit, they are refused.
        let plain = emit(&NET, 16, 3);
        assert_eq!(Model::parse(&plain[..total(&plain)], 64, 8).map(|m| m.statistics()), Ok(None));
        let (b, len) = with_statistics(0, 300, 4, None);
        assert_eq!(Model::parse(&b[..len], 64, 8).unwrap_err(), BlobError::BadLayer(0));
        let (b, len) = with_statistics(projection, -1, 128, None);
        assert_eq!(Model::parse(&b[..len], 64, 8).unwrap_err(), BlobError::BadLayer(projection as u8));
        let (b, len) = with_statistics(pool, 20, 6, Some((2 << 14) + 1));
        assert_eq!(Model::parse(&b[..len], 64, 8).unwrap_err(), BlobError::BadLayer(pool as u8));
        // The pool's statistics without their weights are too short: refused.
        let (b, len) = with_statistics(pool, 20, 6, None);
        assert!(Model::parse(&b[..len], 64, 8).is_err());
    }

    #[test]
    fn a_layer_record_reads_back_what_it_wrote_and_refuses_reserved_bits() {
        let rec = LayerRecord {
            kind: LayerKind::Dense,
            relu: false,
            projection: true,
            packed: false,
            k: 1,
            stride: 1,
            c_in: 40,
            c_out: 128,
            zp_in: -7,
            zp_out: 12,
            scale_out: 0.25,
            weights: 1024,
            bias: 6144,
            requant: 6656,
            familiarity: 7680,
        };
        let bytes = rec.emit();
        assert_eq!(LayerRecord::parse(&bytes), Some(rec));
        for (at, bits) in [(field::layer::FLAGS, 8u8), (field::layer::RESERVED.start, 1)] {
            let mut bad = bytes;
            bad[at] |= bits;
            assert_eq!(LayerRecord::parse(&bad), None, "byte {at}");
        }
        let mut unknown = bytes;
        unknown[field::layer::KIND] = 9;
        assert_eq!(LayerRecord::parse(&unknown), None);
    }

    #[test]
    fn a_blob_too_big_for_the_compiled_buffers_is_refused() {
        let b = emit(&NET, 16, 3);
        let b = &b[..total(&b)];
        assert_eq!(Model::parse(b, 8, 8).unwrap_err(), BlobError::BadHeader(12));
        assert_eq!(Model::parse(b, 64, 2).unwrap_err(), BlobError::BadHeader(14));
    }

    #[test]
    fn bytes_after_the_stated_length_are_refused() {
        let b = emit(&NET, 16, 3);
        let n = total(&b);
        assert!(Model::parse(&b[..n], 64, 8).is_ok());
        assert_eq!(Model::parse(&b[..n + 1], 64, 8).unwrap_err(), BlobError::TrailingBytes);
        // Two blobs back to back are not read as the first.
        let mut two = [0u8; 8192];
        two[..n].copy_from_slice(&b[..n]);
        two[n..2 * n].copy_from_slice(&b[..n]);
        assert_eq!(Model::parse(&two[..2 * n], 64, 8).unwrap_err(), BlobError::TrailingBytes);
    }
}
