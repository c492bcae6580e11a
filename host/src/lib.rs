//! handcount on the host: the data path from simulation to a deployable model.
//!
//! ```text
//! sim (scene, render, tactile) -> dataset (capture format) -> preview
//! ```
//! Training, quantization and evaluation join this path in later issues.

pub mod dataset;
pub mod eval;
pub mod plot;
pub mod preview;
pub mod quantize;
pub mod sim;
pub mod train;

/// The geometry library the simulator's types are built on, re-exported so
/// that callers use the same version.
pub use parry3d;
