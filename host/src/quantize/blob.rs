//! The blob writer, from the byte layout documented in `handcount_core::blob`
//! (written there once): header, layer table, 4-aligned sections, CRC-32.

use super::int8::{Kind, QuantNet};

const HEADER_LEN: usize = 32;
const LAYER_LEN: usize = 32;
/// The blob format version this writer emits.
pub const FORMAT_VERSION: u16 = 1;

fn align4(v: &mut Vec<u8>) {
    while !v.len().is_multiple_of(4) {
        v.push(0);
    }
}

/// The `.hcm` bytes of `net`.
pub fn to_blob(net: &QuantNet) -> Result<Vec<u8>, String> {
    let n = net.layers.len();
    if n == 0 || n > 32 {
        return Err(format!("{n} layers: a blob holds 1 to 32"));
    }
    let mut b = vec![0u8; HEADER_LEN + n * LAYER_LEN];
    b[..4].copy_from_slice(b"HCM1");
    b[4..6].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    b[6..8].copy_from_slice(&(HEADER_LEN as u16).to_le_bytes());
    b[12..14].copy_from_slice(&u16::try_from(net.view_side).map_err(|_| "view side over 65535")?.to_le_bytes());
    b[14] = u8::try_from(net.classes).map_err(|_| "over 255 classes")?;
    b[15] = n as u8;
    b[16..20].copy_from_slice(&net.fourier_weight.to_le_bytes());
    b[20..24].copy_from_slice(&net.input_scale.to_le_bytes());
    b[24] = net.input_zero_point as i8 as u8;
    b[28..32].copy_from_slice(&net.classifier_input_scale.to_le_bytes());
    for (i, l) in net.layers.iter().enumerate() {
        let r = HEADER_LEN + i * LAYER_LEN;
        b[r] = match l.kind {
            Kind::Conv => 1,
            Kind::Shortcut => 2,
            Kind::Pool => 3,
            Kind::Dense => 4,
        };
        b[r + 1] = l.relu as u8 | (l.projection as u8) << 1;
        b[r + 2] = l.k as u8;
        b[r + 3] = l.stride as u8;
        b[r + 4..r + 6].copy_from_slice(&(l.c_in as u16).to_le_bytes());
        b[r + 6..r + 8].copy_from_slice(&(l.c_out as u16).to_le_bytes());
        b[r + 8] = l.zp_in as i8 as u8;
        b[r + 9] = l.zp_out as i8 as u8;
        b[r + 12..r + 16].copy_from_slice(&l.scale_out.to_le_bytes());
        if l.kind != Kind::Pool {
            align4(&mut b);
            let at = b.len() as u32;
            b[r + 16..r + 20].copy_from_slice(&at.to_le_bytes());
            b.extend(l.weights.iter().map(|&w| w as u8));
            align4(&mut b);
            let at = b.len() as u32;
            b[r + 20..r + 24].copy_from_slice(&at.to_le_bytes());
            for v in &l.bias {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        align4(&mut b);
        let at = b.len() as u32;
        b[r + 24..r + 28].copy_from_slice(&at.to_le_bytes());
        for &(m, n) in &l.requant {
            b.extend_from_slice(&m.to_le_bytes());
            b.extend_from_slice(&[n, 0, 0, 0]);
        }
    }
    align4(&mut b);
    let total = b.len() + 4;
    b[8..12].copy_from_slice(&(total as u32).to_le_bytes());
    let crc = crc32fast::hash(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    Ok(b)
}

fn u16_at(b: &[u8], at: usize) -> Result<u16, String> {
    b.get(at..at + 2).map(|s| u16::from_le_bytes([s[0], s[1]])).ok_or_else(|| format!("truncated at byte {at}"))
}
fn u32_at(b: &[u8], at: usize) -> Result<u32, String> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        .ok_or_else(|| format!("truncated at byte {at}"))
}

/// Read a blob back into a [`QuantNet`] (the host's own reading of the
/// layout, for the reference forward pass; the core has its own parser).
pub fn from_blob(b: &[u8]) -> Result<QuantNet, String> {
    if b.get(..4) != Some(b"HCM1") {
        return Err("not an HCM1 blob".into());
    }
    if u16_at(b, 4)? != FORMAT_VERSION {
        return Err(format!("format version {}", u16_at(b, 4)?));
    }
    let total = u32_at(b, 8)? as usize;
    if total > b.len() || total < HEADER_LEN + 4 {
        return Err("length field out of range".into());
    }
    if crc32fast::hash(&b[..total - 4]) != u32_at(b, total - 4)? {
        return Err("CRC mismatch".into());
    }
    let n = b[15] as usize;
    let mut layers = Vec::with_capacity(n);
    for i in 0..n {
        let r = HEADER_LEN + i * LAYER_LEN;
        let kind = match b.get(r).copied() {
            Some(1) => Kind::Conv,
            Some(2) => Kind::Shortcut,
            Some(3) => Kind::Pool,
            Some(4) => Kind::Dense,
            k => return Err(format!("layer {i}: kind {k:?}")),
        };
        let (k, stride) = (b[r + 2] as usize, b[r + 3] as usize);
        let (c_in, c_out) = (u16_at(b, r + 4)? as usize, u16_at(b, r + 6)? as usize);
        let section = |field: usize, len: usize| -> Result<&[u8], String> {
            let at = u32_at(b, r + field)? as usize;
            b.get(at..at + len).ok_or_else(|| format!("layer {i}: section at {at} out of bounds"))
        };
        let (weights, bias) = if kind == Kind::Pool {
            (vec![], vec![])
        } else {
            let w = section(16, c_out * k * k * c_in)?.iter().map(|&v| v as i8).collect();
            let bias =
                section(20, 4 * c_out)?.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            (w, bias)
        };
        let requant = section(24, 8 * c_out)?
            .chunks_exact(8)
            .map(|c| (i32::from_le_bytes([c[0], c[1], c[2], c[3]]), c[4]))
            .collect();
        layers.push(super::int8::QuantLayer {
            kind,
            relu: b[r + 1] & 1 != 0,
            projection: b[r + 1] & 2 != 0,
            k,
            stride,
            c_in,
            c_out,
            zp_in: b[r + 8] as i8 as i32,
            zp_out: b[r + 9] as i8 as i32,
            scale_out: f32::from_bits(u32_at(b, r + 12)?),
            weights,
            bias,
            requant,
        });
    }
    Ok(QuantNet {
        view_side: u16_at(b, 12)? as usize,
        classes: b[14] as usize,
        fourier_weight: f32::from_bits(u32_at(b, 16)?),
        input_scale: f32::from_bits(u32_at(b, 20)?),
        input_zero_point: b[24] as i8 as i32,
        classifier_input_scale: f32::from_bits(u32_at(b, 28)?),
        layers,
    })
}
