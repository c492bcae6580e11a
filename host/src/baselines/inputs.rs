//! What a baseline reads of a batch of captures: the views, the tactile
//! readings and the training targets its network [`Needs`], assembled on
//! the batch thread and sliced per shard.

use super::{detector, tactile};
use crate::dataset::Dataset;
use crate::train::data::{self, Augment, Views};
use burn::prelude::*;

/// What a baseline's network reads of a capture.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Needs {
    /// The tiled views.
    pub images: bool,
    /// The tactile readings.
    pub tactile: bool,
    /// Training targets made from the objects' marks.
    pub targets: Option<Targets>,
}

/// Training targets made from the objects' marks (simulated captures, or a
/// folder's `objects.csv`), moved with each view's augmentation shift.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Targets {
    /// A density map at this stride ([`data::density_targets_at`]).
    Density { stride: usize },
    /// The detector's grid of boxes ([`detector::grid_targets`]).
    Boxes,
}

/// A batch as a baseline reads it (what its [`Needs`] ask for).
#[derive(Clone, Debug)]
pub struct Inputs {
    /// Tiled views `[B, 3, 2S, 2S]`.
    pub images: Option<Tensor<4>>,
    /// Tactile readings `[B, taxels]`.
    pub tactile: Option<Tensor<2>>,
    /// Density targets `[B, 1, G, G]`.
    pub targets: Option<Tensor<4>>,
}

/// [`Inputs`]' values, made on the batch thread.
pub(crate) struct InputsData {
    images: Option<TensorData>,
    tactile: Option<TensorData>,
    targets: Option<TensorData>,
}

impl InputsData {
    /// The `samples` of `set` as `needs` asks, augmented by `aug`.
    pub(crate) fn new<R: rand::Rng>(set: &Dataset, samples: &[usize], needs: Needs, aug: Augment, rng: &mut R) -> Self {
        let (images, targets) = if needs.images {
            let (x, shifts) = data::batch_data_and_shifts(set, Views::Tiled, samples, aug, rng);
            let targets = match needs.targets {
                Some(Targets::Density { stride }) => {
                    data::density_targets_at(set, samples, &shifts, stride, data::DensityMass::View)
                }
                Some(Targets::Boxes) => detector::grid_targets(set, samples, &shifts),
                None => None,
            };
            (Some(x), targets)
        } else {
            (None, None)
        };
        let tactile = if needs.tactile { tactile::batch_data(set, samples) } else { None };
        InputsData { images, tactile, targets }
    }

    /// Whether every input `needs` asks for is there.
    pub(crate) fn complete(&self, needs: Needs) -> bool {
        (!needs.images || self.images.is_some())
            && (!needs.tactile || self.tactile.is_some())
            && (needs.targets.is_none() || self.targets.is_some())
    }

    pub(crate) fn tensors(self, device: &Device) -> Inputs {
        Inputs {
            images: self.images.map(|d| Tensor::from_data(d, device)),
            tactile: self.tactile.map(|d| Tensor::from_data(d, device)),
            targets: self.targets.map(|d| Tensor::from_data(d, device)),
        }
    }
}

impl Inputs {
    /// Rows `r` of every input.
    pub(crate) fn slice(&self, r: std::ops::Range<usize>) -> Inputs {
        Inputs {
            images: self.images.clone().map(|t| t.slice(r.clone())),
            tactile: self.tactile.clone().map(|t| t.slice(r.clone())),
            targets: self.targets.clone().map(|t| t.slice(r)),
        }
    }

    pub(crate) fn images(&self) -> Tensor<4> {
        self.images.clone().expect("the network's Needs ask for the views")
    }

    pub(crate) fn tactile(&self) -> Tensor<2> {
        self.tactile.clone().expect("the network's Needs ask for the tactile readings")
    }
}

/// `f` on the inputs of `captures` of `set` in batches of 64, unaugmented,
/// on the inference device. Refused when the set lacks what `needs` asks.
pub(crate) fn for_batches(
    set: &Dataset,
    captures: &[usize],
    needs: Needs,
    device: &Device,
    mut f: impl FnMut(Inputs),
) -> anyhow::Result<()> {
    let device = device.clone().inner();
    let mut rng = crate::sim::capture_rng(0, 0);
    // Targets are for training only.
    let needs = Needs { targets: None, ..needs };
    for chunk in captures.chunks(64) {
        let data = InputsData::new(set, chunk, needs, Augment::NONE, &mut rng);
        anyhow::ensure!(
            data.complete(needs),
            "{} has no tactile readings (a tactile.csv in every capture) for this model",
            set.root.display()
        );
        f(data.tensors(&device));
    }
    Ok(())
}
