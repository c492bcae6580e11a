//! handcount on the host: the data path from simulation to a deployable model.
//!
//! ```text
//! sim (scene, render, tactile) -> dataset (capture format) -> train (Burn)
//!     -> quantize (fold, calibrate, int8, blob, ONNX) -> the core (handcount-core)
//! eval (metrics, confusion, the decision helper), preview and plot beside it;
//! baselines (the paper's other methods, float only) train and score beside train;
//! codec (JPEG, the view sides) under both sim and dataset
//! ```
//! The CLI (`src/main.rs`, `cli/`) has one command per step.

pub mod baselines;
pub mod codec;
pub mod dataset;
pub mod eval;
pub mod plot;
pub mod preview;
pub mod quantize;
pub mod research;
pub mod second_look;
pub mod sim;
pub mod tables;
pub mod text;
pub mod train;

/// The geometry library the simulator's types are built on, re-exported so
/// that callers use the same version.
pub use parry3d;
