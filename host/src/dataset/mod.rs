//! Four-view capture datasets in the on-disk form of `docs/CAPTURE_FORMAT.md`:
//! writing simulated sets ([`write`]) and loading any set, simulated or
//! recorded, into memory once ([`read`]).

pub mod crop;
pub mod read;
pub mod write;

pub use read::{
    Dataset, DatasetError, LabelRow, LoadOptions, Zoom, decode_view_bytes, load, parse_labels, read_labels,
};
pub use write::{OutputError, SimulationReport, prepare_output, simulate_to_dir};

/// The labels file every dataset has.
pub const LABELS: &str = "labels.csv";
/// Optional metadata written by the simulator.
pub const METADATA: &str = "dataset.json";
pub use crate::codec::VIEW_SIDES;

/// Extensions a view file may have, in the order they are looked for.
pub const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// Where one held object appears in one view, for training targets that need
/// more than the count (the density loss of `handcount train
/// --density-weight`, the density and detector baselines): its projected
/// centre in the view's pixels (NaN when behind the camera), the share of its
/// unoccluded footprint that is visible, and the box of its visible pixels
/// (`[x0, y0, x1, y1]`, inclusive; `None` when none shows).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectMark {
    pub centre: [f32; 2],
    pub visible: f32,
    pub bbox: Option<[f32; 4]>,
}

/// Whether `name` is a valid capture name: letters, digits, `-`, `_`, `.`,
/// and not `.` or `..`.
pub fn valid_capture_name(name: &str) -> bool {
    !name.is_empty()
        && name != "."
        && name != ".."
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}
