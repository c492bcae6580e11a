//! `handcount-core`: the part of handcount that runs at the wrist.
//!
//! `#![no_std]`, no allocator, never panics on any input. It holds the facts
//! that the host and the edge board must agree on (the four camera views and
//! the order in which they are tiled) and the int8 network, along the data path:
//! [`blob`] (the model as a checked view over bytes) -> [`forward`] (a plan
//! made once per model, then views into the arena and the planned layers in
//! order) -> [`kernels`] (int8 ops: portable, AVX2, AVX-512 VNNI) and [`fourier`]
//! (the f32 stage with microfft), all following the contract in [`quant`].
//! [`decide`] turns logits into the count to act on. The host (`handcount`)
//! exports the blobs and holds a slow reference of every op written from
//! [`quant`]; the workspace tests check the core against it bit for bit.
#![no_std]
// Unsafe code only in `kernels::avx2`, `kernels::avx512` and `kernels::dsp` (SIMD
// intrinsics) and `kernels::packed::as_u8`, each block with its SAFETY
// argument; everything else is safe Rust.
#![deny(unsafe_code)]

pub mod blob;
pub mod decide;
pub mod forward;
pub mod fourier;
pub mod frames;
pub mod kernels;
pub mod limits;
pub mod planner;
pub mod quant;

/// One of the four cameras around the hand.
///
/// The order of [`View::ALL`] is the order of the views in a capture and the
/// order in which they are tiled 2x2 into the model input:
/// `back` top-left, `front` top-right, `left` bottom-left, `right` bottom-right.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum View {
    Back,
    Front,
    Left,
    Right,
}

impl View {
    /// All views, in capture and tiling order.
    pub const ALL: [View; 4] = [View::Back, View::Front, View::Left, View::Right];

    /// The view's file stem in a capture folder (`back.png`, ...).
    pub const fn name(self) -> &'static str {
        match self {
            View::Back => "back",
            View::Front => "front",
            View::Left => "left",
            View::Right => "right",
        }
    }

    /// Position of this view in the 2x2 tiling, as (column, row).
    pub const fn tile(self) -> (usize, usize) {
        match self {
            View::Back => (0, 0),
            View::Front => (1, 0),
            View::Left => (0, 1),
            View::Right => (1, 1),
        }
    }

    /// Index of the view in [`View::ALL`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The view named `name`, if any.
    pub fn from_name(name: &str) -> Option<View> {
        View::ALL.into_iter().find(|v| v.name() == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_round_trip_and_tile_uniquely() {
        for (i, v) in View::ALL.into_iter().enumerate() {
            assert_eq!(v.index(), i);
            assert_eq!(View::from_name(v.name()), Some(v));
        }
        let tiles: [(usize, usize); 4] = View::ALL.map(View::tile);
        for a in 0..4 {
            for b in a + 1..4 {
                assert_ne!(tiles[a], tiles[b]);
            }
        }
        assert_eq!(View::from_name("top"), None);
    }
}
