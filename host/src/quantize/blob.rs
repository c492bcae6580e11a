//! The blob writer, from the byte layout documented in `handcount_core::blob`
//! (and docs/BLOB_FORMAT.md): header, layer table, 4-aligned sections, CRC-32.

use super::int8::{Kind, QuantNet};

const HEADER_LEN: usize = 32;
const LAYER_LEN: usize = 32;
/// The blob format version this writer emits.
pub const FORMAT_VERSION: u16 = 1;

fn align4(v: &mut Vec<u8>) {
    while v.len() % 4 != 0 {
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
