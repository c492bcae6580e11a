//! Measurement code for experiments, not on the product's path: what the
//! examples (`host/examples/`) and the lab notes (docs/lab/)
//! run. `profile`: where a training step's time goes, op by op; `budget`:
//! which rounding of the int8 chain costs the logits most.

pub mod budget;
pub mod profile;
