//! From a trained float model to the int8 blob the core runs: batch norm
//! folded ([`float`]), calibration and quantization ([`int8`]), the blob
//! writer ([`blob`]) and the slow reference forward pass the core is checked
//! against ([`reference`]).

pub mod blob;
pub mod float;
pub mod int8;
pub mod reference;
