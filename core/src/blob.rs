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
//!   25  3  reserved, zero
//!   28  4  f32 classifier input scale s' (of z', see the contract; <= 1)
//! layer table, 32 bytes per layer, in execution order
//!    0  1  kind: 1 conv, 2 shortcut conv (reads the same input as the next
//!          conv; its accumulator adds into the conv after that, the block's
//!          second), 3 global average pool, 4 dense
//!    1  1  flags: bit 0 ReLU; bit 1 projection (a dense layer of 128
//!          outputs after which the f32 Fourier stage runs; exactly one)
//!    2  1  kernel side (1 or 3; 1 for pool and dense)
//!    3  1  stride (1 or 2; 1 for pool and dense)
//!    4  2  input channels
//!    6  2  output channels
//!    8  1  i8 input zero point
//!    9  1  i8 output zero point
//!   10  2  reserved, zero
//!   12  4  f32 output scale
//!   16  4  offset of the weights: i8, [c_out][k][k][c_in] (none for pool)
//!   20  4  offset of the biases: i32 per output channel (none for pool)
//!   24  4  offset of the requantization: per output channel i32 m, u8 n,
//!          3 zero bytes (for a shortcut conv: its accumulator to the next
//!          conv's accumulator scale)
//!   28  4  reserved, zero
//! data sections (each starts 4-aligned)
//! CRC-32 (IEEE 802.3, as zlib) of every byte before it, 4 bytes
//! ```

use crate::kernels::MAX_CHANNELS;
use crate::quant::Requant;

pub const MAGIC: [u8; 4] = *b"HCM1";
pub const FORMAT_VERSION: u16 = 1;
pub const HEADER_LEN: usize = 32;
pub const LAYER_LEN: usize = 32;
/// Most layers a blob may list.
pub const MAX_LAYERS: usize = 32;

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
    /// `c_out * k * k * c_in` bytes, to be read as i8 (empty for pool).
    pub weights: &'a [u8],
    bias: &'a [u8],
    requant: &'a [u8],
}

impl Layer<'_> {
    /// Bias of output channel `c` (0 past the end; the parser sized them).
    pub fn bias(&self, c: usize) -> i32 {
        if (c + 1) * 4 <= self.bias.len() { u32_at(self.bias, c * 4) as i32 } else { 0 }
    }

    /// Requantization of output channel `c`.
    pub fn requant(&self, c: usize) -> Requant {
        if (c + 1) * 8 <= self.requant.len() {
            Requant { m: u32_at(self.requant, c * 8) as i32, n: self.requant[c * 8 + 4] }
        } else {
            Requant::ZERO
        }
    }
}

impl Layer<'_> {
    /// The section contents are in range: weights symmetric (never -128),
    /// multipliers valid, padding zero, biases under 2^30 (keeps the
    /// accumulator inside i32, see the contract).
    fn values_valid(&self) -> bool {
        !self.weights.contains(&0x80)
            && (0..self.c_out).all(|c| {
                self.requant(c).is_valid()
                    && self.requant[c * 8 + 5..c * 8 + 8].iter().all(|&z| z == 0)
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
        if bytes.len() < HEADER_LEN + 4 {
            return Err(BlobError::Truncated);
        }
        if bytes[..4] != MAGIC {
            return Err(BlobError::BadMagic);
        }
        let version = u16_at(bytes, 4);
        if version != FORMAT_VERSION {
            return Err(BlobError::UnsupportedVersion(version));
        }
        if u16_at(bytes, 6) as usize != HEADER_LEN {
            return Err(BlobError::BadHeader(6));
        }
        let total = u32_at(bytes, 8) as usize;
        if total > bytes.len() {
            return Err(BlobError::Truncated);
        }
        if total < bytes.len() && total >= HEADER_LEN + 4 {
            return Err(BlobError::TrailingBytes);
        }
        if total < HEADER_LEN + 4 {
            return Err(BlobError::BadHeader(8));
        }
        let bytes = &bytes[..total];
        let body = total - 4;
        if crc32fast::hash(&bytes[..body]) != u32_at(bytes, body) {
            return Err(BlobError::BadCrc);
        }
        let view_side = u16_at(bytes, 12) as usize;
        if view_side == 0 || view_side > max_side {
            return Err(BlobError::BadHeader(12));
        }
        let classes = bytes[14] as usize;
        if classes < 2 || classes > max_classes {
            return Err(BlobError::BadHeader(14));
        }
        let layers = bytes[15] as usize;
        if layers == 0 || layers > MAX_LAYERS {
            return Err(BlobError::BadHeader(15));
        }
        let fourier_weight = f32_at(bytes, 16);
        if !fourier_weight.is_finite() || fourier_weight < 0.0 {
            return Err(BlobError::BadHeader(16));
        }
        let input_scale = f32_at(bytes, 20);
        if !finite_positive(input_scale) {
            return Err(BlobError::BadHeader(20));
        }
        if bytes[25..28].iter().any(|&b| b != 0) {
            return Err(BlobError::BadHeader(25));
        }
        let classifier_input_scale = f32_at(bytes, 28);
        if !finite_positive(classifier_input_scale) || classifier_input_scale > 1.0 {
            return Err(BlobError::BadHeader(28));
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
            input_zero_point: bytes[24] as i8 as i32,
            classifier_input_scale,
        };
        for i in 0..layers {
            model.view(i).filter(Layer::values_valid).ok_or(BlobError::BadLayer(i as u8))?;
        }
        // The chain: channels, sides and zero points must follow from layer to
        // layer; after the pool only dense layers, flat vectors.
        let mut side = 2 * view_side;
        let mut channels = 3;
        let mut zero_point = model.input_zero_point;
        let mut flat = false;
        for i in 0..layers {
            let l = model.view(i).ok_or(BlobError::BadLayer(i as u8))?;
            let unsupported = BlobError::Unsupported(i as u8);
            // A shortcut reads the same input as the conv after it; the chain
            // continues from that conv.
            if l.c_in != channels || l.zp_in != zero_point || flat != (l.kind == LayerKind::Dense) {
                return Err(unsupported);
            }
            match l.kind {
                LayerKind::Conv => {
                    side = crate::kernels::out_side(side, l.k, l.stride);
                    // No output may be larger than the arena's largest slot.
                    if side * side * l.c_out > crate::forward::WIDE_LEN {
                        return Err(unsupported);
                    }
                    channels = l.c_out;
                    zero_point = l.zp_out;
                }
                LayerKind::Shortcut => {
                    // Then the block: conv1 on the same input, conv2 on conv1's
                    // output, both landing where the shortcut does.
                    let conv1 = model.view(i + 1).filter(|n| n.kind == LayerKind::Conv).ok_or(unsupported)?;
                    let conv2 = model.view(i + 2).filter(|n| n.kind == LayerKind::Conv).ok_or(unsupported)?;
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
                LayerKind::Dense => {
                    channels = l.c_out;
                    // The Fourier stage hands the next layer z' at zero point 0.
                    zero_point = if l.projection { 0 } else { l.zp_out };
                }
            }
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
        let kind = match r[0] {
            1 => LayerKind::Conv,
            2 => LayerKind::Shortcut,
            3 => LayerKind::GlobalAveragePool,
            4 => LayerKind::Dense,
            _ => return None,
        };
        if r[1] & !3 != 0 || u16_at(r, 10) != 0 || u32_at(r, 28) != 0 {
            return None;
        }
        let (k, stride) = (r[2] as usize, r[3] as usize);
        let (c_in, c_out) = (u16_at(r, 4) as usize, u16_at(r, 6) as usize);
        if c_in == 0 || c_out == 0 || c_in > MAX_CHANNELS || c_out > MAX_CHANNELS {
            return None;
        }
        let spatial = matches!(kind, LayerKind::Conv | LayerKind::Shortcut);
        if spatial && !((k == 1 || k == 3) && (stride == 1 || stride == 2)) {
            return None;
        }
        if !spatial && (k != 1 || stride != 1) {
            return None;
        }
        if kind == LayerKind::GlobalAveragePool && c_in != c_out {
            return None;
        }
        if r[1] & 2 != 0 && (kind != LayerKind::Dense || c_out != crate::fourier::N) {
            return None;
        }
        let scale_out = f32_at(r, 12);
        if !finite_positive(scale_out) {
            return None;
        }
        let (weights, bias) = if kind == LayerKind::GlobalAveragePool {
            (&b[..0], &b[..0])
        } else {
            (section(b, u32_at(r, 16), c_out * k * k * c_in)?, section(b, u32_at(r, 20), 4 * c_out)?)
        };
        let requant = section(b, u32_at(r, 24), 8 * c_out)?;
        Some(Layer {
            kind,
            relu: r[1] & 1 != 0,
            projection: r[1] & 2 != 0,
            k,
            stride,
            c_in,
            c_out,
            zp_in: r[8] as i8 as i32,
            zp_out: r[9] as i8 as i32,
            scale_out,
            weights,
            bias,
            requant,
        })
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

/// Blobs for the core's own tests.
#[cfg(test)]
pub(crate) mod test_blob {
    use super::*;

    /// A tiny emitter for tests: layers given as (kind, flags, k, stride, c_in, c_out).
    pub fn emit(layers: &[(u8, u8, u8, u8, u16, u16)], side: u16, classes: u8) -> [u8; 8192] {
        let mut b = [0u8; 8192];
        b[..4].copy_from_slice(&MAGIC);
        b[4..6].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
        b[6..8].copy_from_slice(&(HEADER_LEN as u16).to_le_bytes());
        b[12..14].copy_from_slice(&side.to_le_bytes());
        b[14] = classes;
        b[15] = layers.len() as u8;
        b[16..20].copy_from_slice(&0.5f32.to_le_bytes());
        b[20..24].copy_from_slice(&(1.0f32 / 64.0).to_le_bytes());
        b[28..32].copy_from_slice(&(1.0f32 / 127.0).to_le_bytes());
        let mut at = HEADER_LEN + layers.len() * LAYER_LEN;
        for (i, &(kind, flags, k, stride, c_in, c_out)) in layers.iter().enumerate() {
            let r = HEADER_LEN + i * LAYER_LEN;
            b[r] = kind;
            b[r + 1] = flags;
            b[r + 2] = k;
            b[r + 3] = stride;
            b[r + 4..r + 6].copy_from_slice(&c_in.to_le_bytes());
            b[r + 6..r + 8].copy_from_slice(&c_out.to_le_bytes());
            b[r + 12..r + 16].copy_from_slice(&0.1f32.to_le_bytes());
            let (c_in, c_out, k) = (c_in as usize, c_out as usize, k as usize);
            if kind != 3 {
                b[r + 16..r + 20].copy_from_slice(&(at as u32).to_le_bytes());
                for w in 0..c_out * k * k * c_in {
                    b[at + w] = (w % 7) as u8;
                }
                at = (at + c_out * k * k * c_in).next_multiple_of(4);
                b[r + 20..r + 24].copy_from_slice(&(at as u32).to_le_bytes());
                at += 4 * c_out;
            }
            b[r + 24..r + 28].copy_from_slice(&(at as u32).to_le_bytes());
            for c in 0..c_out {
                b[at + 8 * c..at + 8 * c + 4].copy_from_slice(&(1u32 << 30).to_le_bytes());
                b[at + 8 * c + 4] = 40;
            }
            at += 8 * c_out;
        }
        let total = at + 4;
        b[8..12].copy_from_slice(&(total as u32).to_le_bytes());
        let crc = crc32fast::hash(&b[..at]);
        b[at..total].copy_from_slice(&crc.to_le_bytes());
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
