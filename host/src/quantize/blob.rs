//! The `.hcm` blob on the host. The writer is built on the core's layout
//! (`handcount_core::blob`: its field ranges, header and record emitters and
//! `seal`), the one owner of the byte layout. The reader is the independent
//! check: written from the layout's documentation, not from the core's
//! parser, it reads a blob back into a [`QuantNet`] for the reference forward
//! pass, checking every length and offset and saying what is wrong in a
//! [`ReadError`] instead of indexing blindly.

use super::QuantizeError;
use super::net::{Kind, QuantLayer, QuantNet, Statistics};
use handcount_core::blob::{
    self as layout, CRC_LEN, HEADER_LEN, LAYER_LEN, LayerRecord, MAX_LAYERS, Measured, REQUANT_LEN,
};
use handcount_core::quant::Requant;

/// The blob format version this writer emits (the core's).
pub const FORMAT_VERSION: u16 = layout::FORMAT_VERSION;

fn align4(v: &mut Vec<u8>) {
    while !v.len().is_multiple_of(4) {
        v.push(0);
    }
}

/// The `.hcm` bytes of `net`.
pub fn to_blob(net: &QuantNet) -> Result<Vec<u8>, QuantizeError> {
    let n = net.layers.len();
    if n == 0 || n > MAX_LAYERS {
        return Err(QuantizeError::LayerCount(n));
    }
    let header = layout::Header {
        view_side: fit(net.view_side as i64, "the view side")?,
        classes: fit(net.classes as i64, "the class count")?,
        layers: n as u8,
        fourier_weight: net.fourier_weight,
        input_scale: net.input_scale,
        input_zero_point: fit(net.input_zero_point as i64, "the input zero point")?,
        scores: net.scores,
        shape: net.shape,
        classifier_input_scale: net.classifier_input_scale,
    };
    let mut b = header.emit().to_vec();
    b.resize(HEADER_LEN + n * LAYER_LEN, 0);
    let offset = |b: &Vec<u8>| fit::<u32>(b.len() as i64, "the blob's length");
    for (i, l) in net.layers.iter().enumerate() {
        let mut record = LayerRecord {
            kind: l.kind,
            relu: l.relu,
            projection: l.projection,
            packed: false,
            k: fit(l.k as i64, &format!("layer {i}: kernel"))?,
            stride: fit(l.stride as i64, &format!("layer {i}: stride"))?,
            c_in: fit(l.c_in as i64, &format!("layer {i}: input channels"))?,
            c_out: fit(l.c_out as i64, &format!("layer {i}: output channels"))?,
            zp_in: fit(l.zp_in as i64, &format!("layer {i}: input zero point"))?,
            zp_out: fit(l.zp_out as i64, &format!("layer {i}: output zero point"))?,
            scale_out: l.scale_out,
            weights: 0,
            bias: 0,
            requant: 0,
            familiarity: 0,
        };
        if l.kind.has_weights() {
            align4(&mut b);
            record.weights = offset(&b)?;
            b.extend(l.weights.iter().map(|&w| w as u8));
            align4(&mut b);
            record.bias = offset(&b)?;
            for v in &l.bias {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        if l.kind != Kind::Flatten {
            align4(&mut b);
            record.requant = offset(&b)?;
            for &(m, n) in &l.requant {
                b.extend_from_slice(&layout::emit_requant(Requant { m, n }));
            }
        }
        let carries = |m: Measured| match m {
            Measured::PooledFeatures => l.kind == Kind::GlobalAveragePool,
            Measured::ClassifierInput => l.projection,
        };
        if let Some(stats) = net.familiarity.as_ref().filter(|s| carries(s.measured)) {
            let weighted = stats.measured == Measured::PooledFeatures;
            let fits = |v: usize| v == l.c_out;
            if stats.centroids.len() != net.classes
                || !stats.centroids.iter().all(|c| fits(c.len()))
                || (weighted && (stats.weights.len() != net.classes || !stats.weights.iter().all(|w| fits(w.len()))))
                || (!weighted && !stats.weights.is_empty())
            {
                return Err(QuantizeError::DoesNotFit {
                    field: format!("the familiarity statistics, one centroid (and weights) of {} per count", l.c_out),
                    value: stats.centroids.len() as i64,
                });
            }
            align4(&mut b);
            record.familiarity = offset(&b)?;
            b.extend_from_slice(&stats.threshold.to_le_bytes());
            for c in &stats.centroids {
                b.extend(c.iter().map(|&v| v as u8));
            }
            for w in stats.weights.iter().flatten() {
                b.extend_from_slice(&w.to_le_bytes());
            }
        }
        b[HEADER_LEN + i * LAYER_LEN..][..LAYER_LEN].copy_from_slice(&record.emit());
    }
    align4(&mut b);
    b.resize(b.len() + CRC_LEN, 0);
    layout::seal(&mut b).map_err(QuantizeError::Seal)?;
    Ok(b)
}

/// `value` in the blob field's integer type, or which field it overflows.
fn fit<T: TryFrom<i64>>(value: i64, field: &str) -> Result<T, QuantizeError> {
    T::try_from(value).map_err(|_| QuantizeError::DoesNotFit { field: field.to_string(), value })
}

/// Why [`from_blob`] refused a blob.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ReadError {
    #[error("not an HCM1 blob (magic {0:02x?})")]
    BadMagic(Vec<u8>),
    #[error("blob format version {0}, this reader knows 1")]
    UnsupportedVersion(u16),
    #[error("{what} needs bytes {at}..{end}, the blob has {len}")]
    Truncated { what: String, at: usize, end: usize, len: usize },
    #[error("header length field {0}, the layout's is 32")]
    BadHeaderLength(u16),
    #[error("stated length {stated} for a {len}-byte blob")]
    BadLength { stated: usize, len: usize },
    #[error("CRC mismatch: stored {stored:08x}, computed {computed:08x}")]
    BadCrc { stored: u32, computed: u32 },
    #[error("{0} layers: a blob holds 1 to 32")]
    BadLayerCount(usize),
    #[error("unknown {what} code {code}")]
    BadCode { what: &'static str, code: u8 },
    #[error("layer {layer}: unknown kind {kind}")]
    BadKind { layer: usize, kind: u8 },
    #[error("layer {layer}: {what} at {at} (length {len}) is not inside the blob's {body} data bytes")]
    BadSection { layer: usize, what: &'static str, at: usize, len: usize, body: usize },
}

/// Little-endian reads that say what was cut off.
struct Reader<'a> {
    b: &'a [u8],
}

impl Reader<'_> {
    fn bytes<const N: usize>(&self, at: usize, what: &str) -> Result<[u8; N], ReadError> {
        let end = at.saturating_add(N);
        self.b.get(at..end).and_then(|s| s.try_into().ok()).ok_or_else(|| ReadError::Truncated {
            what: what.to_string(),
            at,
            end,
            len: self.b.len(),
        })
    }
    fn u8(&self, at: usize, what: &str) -> Result<u8, ReadError> {
        Ok(self.bytes::<1>(at, what)?[0])
    }
    fn u16(&self, at: usize, what: &str) -> Result<u16, ReadError> {
        self.bytes(at, what).map(u16::from_le_bytes)
    }
    fn u32(&self, at: usize, what: &str) -> Result<u32, ReadError> {
        self.bytes(at, what).map(u32::from_le_bytes)
    }
    fn f32(&self, at: usize, what: &str) -> Result<f32, ReadError> {
        self.bytes(at, what).map(f32::from_le_bytes)
    }
}

/// Read a blob back into a [`QuantNet`] (the host's own reading of the
/// documented layout, for the reference forward pass; the core has its own
/// parser). Checks the framing (magic, version, header length, stated
/// length = the slice's, CRC) and that every record and section lies in the
/// data before the CRC; the values' ranges are the core parser's to judge.
pub fn from_blob(b: &[u8]) -> Result<QuantNet, ReadError> {
    let r = Reader { b };
    let magic: [u8; 4] = r.bytes(0, "the magic")?;
    if &magic != b"HCM1" {
        return Err(ReadError::BadMagic(magic.to_vec()));
    }
    let version = r.u16(4, "the format version")?;
    if version != 1 {
        return Err(ReadError::UnsupportedVersion(version));
    }
    let header_len = r.u16(6, "the header length")?;
    if header_len != 32 {
        return Err(ReadError::BadHeaderLength(header_len));
    }
    let total = r.u32(8, "the total length")? as usize;
    if total != b.len() || total < 32 + 4 {
        return Err(ReadError::BadLength { stated: total, len: b.len() });
    }
    let body = total - 4;
    let stored = r.u32(body, "the CRC")?;
    let computed = crc32fast::hash(&b[..body]);
    if stored != computed {
        return Err(ReadError::BadCrc { stored, computed });
    }
    // From here every read lies in the data before the CRC.
    let r = Reader { b: &b[..body] };
    let n = r.u8(15, "the layer count")? as usize;
    if n == 0 || n > 32 {
        return Err(ReadError::BadLayerCount(n));
    }
    let mut layers = Vec::with_capacity(n);
    let classes = r.u8(14, "the class count")? as usize;
    let mut familiarity = None;
    for i in 0..n {
        let at = 32 + i * 32;
        let what = format!("layer {i}'s record");
        let rec: [u8; 32] = r.bytes(at, &what)?;
        let kind = match rec[0] {
            1 => Kind::Conv,
            2 => Kind::Shortcut,
            3 => Kind::GlobalAveragePool,
            4 => Kind::Dense,
            5 => Kind::Flatten,
            kind => return Err(ReadError::BadKind { layer: i, kind }),
        };
        let field = |lo: usize| u32::from_le_bytes([rec[lo], rec[lo + 1], rec[lo + 2], rec[lo + 3]]);
        let (k, stride) = (rec[2] as usize, rec[3] as usize);
        let (c_in, c_out) =
            (u16::from_le_bytes([rec[4], rec[5]]) as usize, u16::from_le_bytes([rec[6], rec[7]]) as usize);
        let section = |offset_at: usize, what: &'static str, len: usize| -> Result<&[u8], ReadError> {
            let at = field(offset_at) as usize;
            at.checked_add(len).and_then(|end| b[..body].get(at..end)).ok_or(ReadError::BadSection {
                layer: i,
                what,
                at,
                len,
                body,
            })
        };
        // A pool has no weights or biases, a flatten not even multipliers.
        let (weights, bias) = if !kind.has_weights() {
            (vec![], vec![])
        } else {
            let taps = k * k * c_in;
            let w = if rec[1] & 4 != 0 {
                // Stored packed (the layout's blocks of 16 channels, groups of
                // 4 taps): back to [c_out][k][k][c_in].
                let groups = taps.div_ceil(4);
                let p = section(16, "weights (packed)", c_out.div_ceil(16) * groups * 64)?;
                (0..c_out * taps)
                    .map(|i| {
                        let (co, t) = (i / taps, i % taps);
                        p[(co / 16) * groups * 64 + (t / 4) * 64 + (co % 16) * 4 + t % 4] as i8
                    })
                    .collect()
            } else {
                section(16, "weights", c_out * taps)?.iter().map(|&v| v as i8).collect()
            };
            let bias = section(20, "biases", 4 * c_out)?
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (w, bias)
        };
        // Bytes 28..32: the familiarity statistics (0: none), the pool's
        // (centroids of its channels, then u16 weights) or the projection's
        // (z' centroids).
        if field(28) != 0 {
            let (measured, dim) = if kind == Kind::GlobalAveragePool {
                (Measured::PooledFeatures, c_out)
            } else {
                (Measured::ClassifierInput, 128)
            };
            let weights_len = if measured == Measured::PooledFeatures { 2 * classes * dim } else { 0 };
            let s = section(28, "familiarity statistics", 4 + classes * dim + weights_len)?;
            let (centroids, weights) = s[4..].split_at(classes * dim);
            familiarity = Some(Statistics {
                threshold: i32::from_le_bytes([s[0], s[1], s[2], s[3]]),
                measured,
                centroids: centroids.chunks_exact(dim).map(|c| c.iter().map(|&v| v as i8).collect()).collect(),
                weights: weights
                    .chunks_exact(2 * dim)
                    .map(|w| w.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect())
                    .collect(),
            });
        }
        let multipliers = if kind == Kind::Flatten { 0 } else { c_out };
        let requant = section(24, "requantization", REQUANT_LEN * multipliers)?
            .chunks_exact(REQUANT_LEN)
            .map(|c| (i32::from_le_bytes([c[0], c[1], c[2], c[3]]), c[4]))
            .collect();
        layers.push(QuantLayer {
            kind,
            relu: rec[1] & 1 != 0,
            projection: rec[1] & 2 != 0,
            k,
            stride,
            c_in,
            c_out,
            zp_in: rec[8] as i8 as i32,
            zp_out: rec[9] as i8 as i32,
            scale_out: f32::from_le_bytes([rec[12], rec[13], rec[14], rec[15]]),
            weights,
            bias,
            requant,
        });
    }
    Ok(QuantNet {
        view_side: r.u16(12, "the view side")? as usize,
        classes: r.u8(14, "the class count")? as usize,
        fourier_weight: r.f32(16, "the Fourier weight")?,
        input_scale: r.f32(20, "the input scale")?,
        input_zero_point: r.u8(24, "the input zero point")? as i8 as i32,
        classifier_input_scale: r.f32(28, "the classifier input scale")?,
        familiarity,
        scores: {
            let code = r.u8(25, "the scores' prior")?;
            layout::Scores::from_code(code).ok_or(ReadError::BadCode { what: "scores' count prior", code })?
        },
        shape: {
            let code = r.u8(26, "the objects")?;
            layout::Shape::from_code(code).ok_or(ReadError::BadCode { what: "objects", code })?
        },
        layers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small network in the shipped one's shape (stem, one block, pool,
    /// projection, logits), with values that differ from field to field.
    fn net() -> QuantNet {
        let layer = |kind, relu, projection, k, stride, c_in, c_out| QuantLayer {
            kind,
            relu,
            projection,
            k,
            stride,
            c_in,
            c_out,
            zp_in: 5,
            zp_out: 5,
            scale_out: 0.25,
            weights: if kind == Kind::GlobalAveragePool {
                vec![]
            } else {
                (0..c_out * k * k * c_in).map(|v| (v % 17) as i8 - 8).collect()
            },
            bias: if kind == Kind::GlobalAveragePool {
                vec![]
            } else {
                (0..c_out as i32).map(|v| v * 1000 - 7).collect()
            },
            requant: (0..c_out).map(|c| ((1 << 30) + c as i32, 31 + (c % 3) as u8)).collect(),
        };
        QuantNet {
            view_side: 16,
            classes: 6,
            fourier_weight: 0.5,
            input_scale: 1.0 / 63.75,
            input_zero_point: 5,
            classifier_input_scale: 1.0 / 127.0,
            familiarity: Some(Statistics {
                threshold: 77,
                measured: Measured::PooledFeatures,
                centroids: (0..6).map(|c| vec![c as i8 - 3; 6]).collect(),
                weights: (0..6).map(|c| vec![1000 * c as u16 + 1; 6]).collect(),
            }),
            scores: layout::Scores::AsTrained,
            shape: layout::Shape::Cube,
            layers: vec![
                layer(Kind::Conv, true, false, 3, 2, 3, 5), // 135 weight bytes: not 4-aligned
                layer(Kind::Shortcut, false, false, 1, 2, 5, 6),
                layer(Kind::Conv, true, false, 3, 2, 5, 6),
                layer(Kind::Conv, true, false, 3, 1, 6, 6),
                layer(Kind::GlobalAveragePool, false, false, 1, 1, 6, 6),
                layer(Kind::Dense, false, true, 1, 1, 6, 128),
                QuantLayer { zp_in: 0, ..layer(Kind::Dense, false, false, 1, 1, 128, 6) }, // z' at zero point 0
            ],
        }
    }

    #[test]
    fn a_written_blob_reads_back_and_the_core_parses_it() {
        let net = net();
        let b = to_blob(&net).unwrap();
        assert_eq!(from_blob(&b).unwrap(), net);
        let m = handcount_core::blob::Model::parse(&b, 64, 8).expect("the core parses the host's blob");
        assert_eq!((m.view_side, m.classes, m.layers), (16, 6, 7));
        let l = m.layer(0).unwrap();
        assert_eq!((l.k, l.stride, l.c_in, l.c_out, l.zp_in, l.zp_out), (3, 2, 3, 5, 5, 5));
        assert_eq!(l.requant(4), Requant { m: (1 << 30) + 4, n: 32 });
        assert_eq!(l.bias(2), 1993);
        // The core's packed form of it (an x86 firmware image's) reads back
        // to the same network, from the layout's text.
        let mut packed = vec![0u8; handcount_core::blob::packed_blob_len(&m)];
        handcount_core::blob::pack_blob(&m, &mut packed).unwrap();
        assert_ne!(packed, b);
        assert_eq!(from_blob(&packed).unwrap(), net);
    }

    #[test]
    fn every_truncation_and_every_bad_offset_is_an_error_not_a_panic() {
        let b = to_blob(&net()).unwrap();
        for len in 0..b.len() {
            assert!(from_blob(&b[..len]).is_err(), "truncated to {len}");
        }
        let mut longer = b.clone();
        longer.push(0);
        assert!(matches!(from_blob(&longer), Err(ReadError::BadLength { .. })));
        // Any record field, even with the CRC made right again: a section
        // out of bounds is named, never indexed.
        let reseal = |c: &mut Vec<u8>| layout::seal(c).unwrap();
        for layer in 0..7 {
            for (field, v) in [(16, 0xffff_fff0u32), (20, u32::MAX), (24, b.len() as u32 - 6)] {
                let mut c = b.clone();
                c[32 + layer * 32 + field..][..4].copy_from_slice(&v.to_le_bytes());
                reseal(&mut c);
                if layer == 4 && field != 24 {
                    assert!(from_blob(&c).is_ok(), "a pool has no weights or biases to point at");
                } else {
                    assert!(matches!(from_blob(&c), Err(ReadError::BadSection { .. })), "layer {layer} field {field}");
                }
            }
            let mut c = b.clone();
            c[32 + layer * 32 + 6..][..2].copy_from_slice(&u16::MAX.to_le_bytes()); // c_out
            reseal(&mut c);
            assert!(matches!(from_blob(&c), Err(ReadError::BadSection { .. })), "layer {layer} channels");
        }
        let mut c = b.clone();
        c[15] = 40;
        reseal(&mut c);
        assert_eq!(from_blob(&c), Err(ReadError::BadLayerCount(40)));
        let mut c = b.clone();
        c[100] ^= 1;
        assert!(matches!(from_blob(&c), Err(ReadError::BadCrc { .. })));
    }
}
