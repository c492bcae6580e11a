//! A baseline's model file: written with its settings in the burnpack's
//! metadata, read back as whichever network it holds, and scored.

use super::density::Combine;
use super::density::DensityNet;
use super::detector::{self, Detector};
use super::inputs::for_batches;
use super::nets::BaselineNet;
use super::tactile::{FusedNet, TactileNet};
use super::transformer::PatchTransformer;
use crate::dataset::Dataset;
use burn::module::Module;
use burn::prelude::*;
use std::path::Path;

/// A baseline's model file, read back: which network, with its weights.
#[derive(Debug)]
pub enum SavedBaseline {
    Transformer(Box<PatchTransformer>),
    Density(Box<DensityNet>),
    Detector(Box<Detector>),
    Tactile(Box<TactileNet>),
    TactileImages(Box<FusedNet>),
}

impl SavedBaseline {
    /// The baseline in `path`, or `None` for a file that is not one (the
    /// contrastive model's).
    pub fn load(path: &Path, device: &Device) -> anyhow::Result<Option<SavedBaseline>> {
        let reader = burn_pack::Reader::from_file(path).map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
        let meta = reader.metadata();
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::Transformer(Box::new(m))));
        }
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::Density(Box::new(m))));
        }
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::Detector(Box::new(m))));
        }
        if let Some(m) = read(meta, path, device)? {
            return Ok(Some(SavedBaseline::TactileImages(Box::new(m))));
        }
        Ok(read(meta, path, device)?.map(|m| SavedBaseline::Tactile(Box::new(m))))
    }

    /// Side of each view it reads.
    pub fn view_size(&self) -> usize {
        match self {
            SavedBaseline::Transformer(m) => m.config.view_size,
            SavedBaseline::Density(m) => m.config.view_size,
            SavedBaseline::Detector(m) => m.config.view_size,
            SavedBaseline::TactileImages(m) => m.config.net.view_size,
            // It reads no views; captures load at the training size.
            SavedBaseline::Tactile(_) => crate::train::TrainConfig::default().net.view_size,
        }
    }

    /// Counts it can say: 0..classes.
    pub fn classes(&self) -> usize {
        match self {
            SavedBaseline::Transformer(m) => m.config.classes,
            SavedBaseline::Density(m) => m.config.max_count + 1,
            SavedBaseline::Detector(m) => m.config.max_count + 1,
            SavedBaseline::Tactile(m) => m.config.classes,
            SavedBaseline::TactileImages(m) => m.config.net.classes,
        }
    }

    /// The transformer's head biases shifted by `shift`
    /// ([`crate::train::prior_shift`]): the contrastive classifier's prior
    /// correction. A density map has no class prior to correct.
    pub fn adjust_prior(self, shift: &[f32]) -> anyhow::Result<SavedBaseline> {
        match self {
            SavedBaseline::Transformer(mut m) => {
                m.head = crate::train::shift_bias(m.head, shift);
                Ok(SavedBaseline::Transformer(m))
            }
            SavedBaseline::Tactile(mut m) => {
                m.head = crate::train::shift_bias(m.head, shift);
                Ok(SavedBaseline::Tactile(m))
            }
            SavedBaseline::TactileImages(mut m) => {
                m.fc2 = crate::train::shift_bias(m.fc2, shift);
                Ok(SavedBaseline::TactileImages(m))
            }
            SavedBaseline::Density(_) | SavedBaseline::Detector(_) => {
                anyhow::bail!("--prior: a density map or a detector has no class prior to correct")
            }
        }
    }

    /// Predicted counts for the captures `captures` of `set`; a density map's
    /// views combined by `combine` (default: the views' maximum).
    pub fn predict(
        &self,
        set: &Dataset,
        captures: &[usize],
        combine: Option<Combine>,
        device: &Device,
    ) -> anyhow::Result<Vec<u32>> {
        let combine = combine.unwrap_or_default();
        match self {
            SavedBaseline::Transformer(m) => predict(&**m, set, captures, combine, device),
            SavedBaseline::Tactile(m) => predict(&**m, set, captures, combine, device),
            SavedBaseline::TactileImages(m) => predict(&**m, set, captures, combine, device),
            SavedBaseline::Density(m) => predict(&**m, set, captures, combine, device),
            SavedBaseline::Detector(m) => predict(&**m, set, captures, combine, device),
        }
    }

    /// A detector's average precision at IoU 0.5 on `captures` of `set`
    /// against the boxes of the objects seen in each view; `None` for the
    /// other baselines, or when the set has no object marks (`objects.csv`).
    pub fn box_ap(&self, set: &Dataset, captures: &[usize], device: &Device) -> anyhow::Result<Option<f64>> {
        let SavedBaseline::Detector(m) = self else { return Ok(None) };
        let Some(truth) = detector::ground_truth(set, captures) else { return Ok(None) };
        let model = m.valid();
        let mut found = Vec::with_capacity(captures.len());
        for_batches(set, captures, Detector::NEEDS, device, |inputs| {
            found.extend(model.detect(model.forward(inputs.images())))
        })?;
        let mut scored = Vec::new();
        let mut truths = 0;
        for (detections, views) in found.iter().zip(&truth) {
            for v in handcount_core::View::ALL {
                let here: Vec<_> = detections.iter().filter(|d| d.view == v).copied().collect();
                scored.extend(detector::match_detections(&here, &views[v.index()]));
                truths += views[v.index()].len();
            }
        }
        Ok(Some(detector::average_precision(&mut scored, truths)))
    }
}

/// The `M` saved in `path` (whose burnpack metadata is `meta`), or `None`
/// when the file is not an `M`.
fn read<M: BaselineNet>(
    meta: &std::collections::BTreeMap<String, String>,
    path: &Path,
    device: &Device,
) -> anyhow::Result<Option<M>> {
    let Some(text) = meta.get(M::KEY) else { return Ok(None) };
    let settings: M::Settings = serde_json::from_str(text)
        .map_err(|e| anyhow::anyhow!("{}: its {} settings do not read: {e}", path.display(), M::KEY))?;
    let record = burn::store::ModuleRecord::load(path).map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
    let model = M::from_settings(&settings, device).try_load_record(record);
    Ok(Some(model.map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?))
}

pub(crate) fn save<M: BaselineNet>(model: &M, path: &Path) -> anyhow::Result<()> {
    let bytes = model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let tensors =
        burn_pack::Reader::from_bytes(bytes).and_then(|r| r.into_tensors()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    burn_pack::Writer::new(tensors)
        .with_metadata(M::KEY, &serde_json::to_string(model.settings())?)
        .auto_extension(false)
        .write_to_file(path)
        .map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))
}

/// Predicted counts (inference mode) for the captures `captures` of `set`,
/// four views made one by `combine` where the network counts per view.
pub(crate) fn predict<M: BaselineNet>(
    model: &M,
    set: &Dataset,
    captures: &[usize],
    combine: Combine,
    device: &Device,
) -> anyhow::Result<Vec<u32>> {
    let model = model.valid();
    let mut out = Vec::with_capacity(captures.len());
    for_batches(set, captures, M::NEEDS, device, |inputs| out.extend(model.counts(&inputs, combine)))?;
    Ok(out)
}
