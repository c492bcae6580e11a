//! Skeleton of the firmware image. The freestanding entry point, the defmt
//! logging and the footprint report come with the firmware issue; until then
//! this crate only proves that `handcount-core` links into a `no_std` crate.
#![no_std]

pub use handcount_core::View;
