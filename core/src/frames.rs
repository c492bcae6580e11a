//! The capture stream: how one capture's four views travel to the image at
//! the wrist (`handcount frames CAPTURE | handcount-firmware`), in the manner
//! of smoltcp's wire layer: [`Header::parse`] checks every field once,
//! [`Header::emit`] writes them, both from the one [`field`] table.
//!
//! All integers little-endian.
//!
//! ```text
//! header, 16 bytes
//!    0  4  magic "HCFR"
//!    4  1  version (VERSION)
//!    5  1  header length (16)
//!    6  2  view side (pixels); must equal the model's
//!    8  4  view order: the `View::index` of each frame in turn (a
//!          permutation of 0..4; 0 1 2 3 is back, front, left, right)
//!   12  4  CRC-32 (IEEE, as zlib) of header bytes 0..12
//! four frames, side * side * 3 bytes each: RGB8, rows top to bottom
//! trailer, 8 bytes
//!    0  4  "HCEN"
//!    4  4  CRC-32 of the four frames' bytes
//! then the end of the stream: nothing follows a capture
//! ```
//!
//! The header lets the image refuse frames of another size than its model's
//! before it counts them, and a mislabelled view order; the trailer's CRC
//! catches a corrupted or misaligned stream; a byte after the trailer is an
//! error, not a second capture read silently as part of the first.

use crate::View;

pub const MAGIC: [u8; 4] = *b"HCFR";
pub const END: [u8; 4] = *b"HCEN";
pub const VERSION: u8 = 1;
pub const HEADER_LEN: usize = 16;
pub const TRAILER_LEN: usize = 8;

/// Byte ranges of the header and the trailer.
pub mod field {
    use core::ops::Range;
    pub const MAGIC: Range<usize> = 0..4;
    pub const VERSION: usize = 4;
    pub const HEADER_LEN: usize = 5;
    pub const SIDE: Range<usize> = 6..8;
    pub const ORDER: Range<usize> = 8..12;
    pub const HEADER_CRC: Range<usize> = 12..16;
    pub const END: Range<usize> = 0..4;
    pub const FRAMES_CRC: Range<usize> = 4..8;
}

/// Why a capture stream was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FrameError {
    BadMagic,
    UnsupportedVersion(u8),
    /// The header's CRC does not match its bytes.
    BadHeaderCrc,
    /// The header length field is not [`HEADER_LEN`].
    BadHeaderLength(u8),
    /// The view order is not a permutation of the four views.
    BadViewOrder,
    /// The frames are `frames` pixels a side; the model reads `model`.
    WrongSide {
        frames: u16,
        model: u16,
    },
    /// The trailer does not start with [`END`].
    BadEnd,
    /// The frames' bytes do not match the trailer's CRC.
    BadFramesCrc,
}

impl FrameError {
    pub const fn message(self) -> &'static str {
        match self {
            FrameError::BadMagic => "not a capture stream (no HCFR header)",
            FrameError::UnsupportedVersion(_) => "capture stream version not supported",
            FrameError::BadHeaderCrc => "capture header corrupted (CRC)",
            FrameError::BadHeaderLength(_) => "capture header length is not 16",
            FrameError::BadViewOrder => "view order is not a permutation of back, front, left, right",
            FrameError::WrongSide { .. } => "frames are not the model's view size",
            FrameError::BadEnd => "no HCEN trailer after the fourth frame",
            FrameError::BadFramesCrc => "frames corrupted (CRC)",
        }
    }
}

/// A checked header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Header {
    pub side: u16,
    /// The view each frame holds, in the order they arrive.
    pub order: [View; 4],
}

use crc32fast::hash as crc;

fn u32_at(b: &[u8], r: core::ops::Range<usize>) -> u32 {
    let mut w = [0u8; 4];
    w.copy_from_slice(&b[r]);
    u32::from_le_bytes(w)
}

impl Header {
    /// Back, front, left, right: the order of a capture folder.
    pub const fn new(side: u16) -> Header {
        Header { side, order: View::ALL }
    }

    /// Check every field of `bytes`.
    pub fn parse(bytes: &[u8; HEADER_LEN]) -> Result<Header, FrameError> {
        if bytes[field::MAGIC] != MAGIC {
            return Err(FrameError::BadMagic);
        }
        if bytes[field::VERSION] != VERSION {
            return Err(FrameError::UnsupportedVersion(bytes[field::VERSION]));
        }
        if u32_at(bytes, field::HEADER_CRC) != crc(&bytes[..field::HEADER_CRC.start]) {
            return Err(FrameError::BadHeaderCrc);
        }
        if bytes[field::HEADER_LEN] as usize != HEADER_LEN {
            return Err(FrameError::BadHeaderLength(bytes[field::HEADER_LEN]));
        }
        let mut order = View::ALL;
        let mut seen = [false; 4];
        for (slot, &b) in order.iter_mut().zip(&bytes[field::ORDER]) {
            let i = b as usize;
            if i >= 4 || seen[i] {
                return Err(FrameError::BadViewOrder);
            }
            seen[i] = true;
            *slot = View::ALL[i];
        }
        let side = u16::from_le_bytes([bytes[field::SIDE.start], bytes[field::SIDE.start + 1]]);
        Ok(Header { side, order })
    }

    pub fn emit(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[field::MAGIC].copy_from_slice(&MAGIC);
        b[field::VERSION] = VERSION;
        b[field::HEADER_LEN] = HEADER_LEN as u8;
        b[field::SIDE].copy_from_slice(&self.side.to_le_bytes());
        for (slot, v) in b[field::ORDER].iter_mut().zip(self.order) {
            *slot = v.index() as u8;
        }
        let c = crc(&b[..field::HEADER_CRC.start]);
        b[field::HEADER_CRC].copy_from_slice(&c.to_le_bytes());
        b
    }

    /// Bytes of one frame.
    pub const fn frame_len(&self) -> usize {
        self.side as usize * self.side as usize * 3
    }

    /// The frames fit a model of `model_side` pixel views.
    pub fn check_side(&self, model_side: usize) -> Result<(), FrameError> {
        if self.side as usize == model_side {
            Ok(())
        } else {
            Err(FrameError::WrongSide { frames: self.side, model: model_side.min(u16::MAX as usize) as u16 })
        }
    }
}

/// The CRC of the frames, fed as they arrive.
pub struct FramesCrc(crc32fast::Hasher);

impl Default for FramesCrc {
    fn default() -> Self {
        FramesCrc(crc32fast::Hasher::new())
    }
}

impl FramesCrc {
    pub fn update(&mut self, frame: &[u8]) {
        self.0.update(frame);
    }

    pub fn trailer(self) -> [u8; TRAILER_LEN] {
        let mut b = [0u8; TRAILER_LEN];
        b[field::END].copy_from_slice(&END);
        b[field::FRAMES_CRC].copy_from_slice(&self.0.finalize().to_le_bytes());
        b
    }

    /// `trailer` ends the frames fed so far.
    pub fn check(self, trailer: &[u8; TRAILER_LEN]) -> Result<(), FrameError> {
        if trailer[field::END] != END {
            return Err(FrameError::BadEnd);
        }
        if u32_at(trailer, field::FRAMES_CRC) != self.0.finalize() {
            return Err(FrameError::BadFramesCrc);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_round_trips_and_every_field_is_checked() {
        let h = Header { side: 64, order: [View::Left, View::Back, View::Right, View::Front] };
        let b = h.emit();
        assert_eq!(Header::parse(&b), Ok(h));
        assert_eq!(h.frame_len(), 64 * 64 * 3);
        assert_eq!(h.check_side(64), Ok(()));
        assert_eq!(h.check_side(32), Err(FrameError::WrongSide { frames: 64, model: 32 }));

        let mut bad = b;
        bad[0] = b'X';
        assert_eq!(Header::parse(&bad), Err(FrameError::BadMagic));
        let mut bad = b;
        bad[field::VERSION] = 9;
        assert_eq!(Header::parse(&bad), Err(FrameError::UnsupportedVersion(9)));
        // Any flipped bit of the checked bytes is caught by the CRC.
        for i in 5..12 {
            let mut bad = b;
            bad[i] ^= 1;
            assert_eq!(Header::parse(&bad), Err(FrameError::BadHeaderCrc), "byte {i}");
        }
        // A repeated view, with a valid CRC.
        let mut bad = b;
        bad[field::ORDER].copy_from_slice(&[0, 1, 1, 3]);
        let c = crc(&bad[..12]);
        bad[field::HEADER_CRC].copy_from_slice(&c.to_le_bytes());
        assert_eq!(Header::parse(&bad), Err(FrameError::BadViewOrder));
    }

    #[test]
    fn the_trailer_checks_the_frames() {
        let frames = [[1u8; 12], [2u8; 12]];
        let mut sent = FramesCrc::default();
        frames.iter().for_each(|f| sent.update(f));
        let trailer = sent.trailer();
        let mut got = FramesCrc::default();
        frames.iter().for_each(|f| got.update(f));
        assert_eq!(got.check(&trailer), Ok(()));
        let mut corrupted = FramesCrc::default();
        corrupted.update(&frames[0]);
        corrupted.update(&[2u8; 11]);
        assert_eq!(corrupted.check(&trailer), Err(FrameError::BadFramesCrc));
        let mut bad = trailer;
        bad[0] = 0;
        assert_eq!(FramesCrc::default().check(&bad), Err(FrameError::BadEnd));
    }
}
