//! The view images' encodings and sides, shared by the simulator (which
//! passes views through JPEG for the sensor's look) and the capture readers
//! and writers, so that neither reaches into the other.

use image::{ExtendedColorType, ImageEncoder};

/// View sides (pixels) the tools read, simulate and train at: beyond them a
/// model cannot train (too small for its strides) or a dataset would not fit
/// in memory. The core runs views of up to `handcount_core::forward::MAX_VIEW_SIDE`.
pub const VIEW_SIDES: std::ops::RangeInclusive<u32> = 16..=256;

/// Encode a square RGB8 image of `size` pixels a side as baseline JPEG at
/// `quality` (1..=100).
pub fn encode_jpeg(rgb: &[u8], size: u32, quality: u8) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len() / 4);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(rgb, size, size, ExtendedColorType::Rgb8)
        .expect("encoding to memory cannot fail");
    out
}
