//! The quantized network: what the blob holds, layer by layer in the blob's
//! execution order. [`super::int8`] makes it from a float network,
//! [`super::blob`] writes and reads it, [`super::reference`] runs it, and
//! [`super::onnx`] exports it; it depends on none of them.

/// What a layer does: the blob's layer kinds, the core's own type.
pub use handcount_core::blob::LayerKind as Kind;

/// One quantized layer, as the blob's layer record and sections hold it.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantLayer {
    pub kind: Kind,
    pub relu: bool,
    /// The f32 Fourier stage follows this layer.
    pub projection: bool,
    pub k: usize,
    pub stride: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub zp_in: i32,
    pub zp_out: i32,
    pub scale_out: f32,
    /// `[c_out][k][k][c_in]` (dense: `[c_out][c_in]`); empty for pool.
    pub weights: Vec<i8>,
    pub bias: Vec<i32>,
    /// Per output channel `(m, n)`: `M = m * 2^-n`.
    pub requant: Vec<(i32, u8)>,
}

/// The quantized network.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantNet {
    pub view_side: usize,
    pub classes: usize,
    pub fourier_weight: f32,
    pub input_scale: f32,
    pub input_zero_point: i32,
    /// Scale of `z'`, the classifier's int8 input.
    pub classifier_input_scale: f32,
    /// The count prior the scores carry (the host writes the model's own:
    /// `AsTrained`).
    pub scores: handcount_core::blob::Scores,
    /// The objects the model was trained on (the calibration set's).
    pub shape: handcount_core::blob::Shape,
    /// Where each count's z' lies on the calibration captures, and how far
    /// a familiar capture may be from the nearest (`None`: not measured).
    pub familiarity: Option<Statistics>,
    pub layers: Vec<QuantLayer>,
}

/// The familiarity statistics as the blob stores them (the contract's
/// "Familiarity"): one centroid of the measured vector per count, in its
/// int8 steps, a weight per count and value (the pooled features'; none for
/// z', whose weights are all the unit), and the threshold on the least
/// weighted squared distance to one.
#[derive(Clone, Debug, PartialEq)]
pub struct Statistics {
    pub threshold: i32,
    pub measured: handcount_core::blob::Measured,
    pub centroids: Vec<Vec<i8>>,
    /// Per count, per value (empty when [`Statistics::measured`] is z').
    pub weights: Vec<Vec<u16>>,
}
