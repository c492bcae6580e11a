//! A model file: a [`CountModel`]'s weights as a burnpack whose metadata
//! holds its [`NetConfig`] (as JSON, under [`NET_CONFIG_KEY`]), so the file
//! alone says which network it is. The host saves and loads through here;
//! the float edge image's build script reads the same key from the file it
//! embeds.

use crate::{CountModel, NET_CONFIG_KEY, NetConfig};
use alloc::format;
use alloc::string::{String, ToString};
use burn::config::Config;
use burn::module::Module;
use burn::prelude::*;
use std::path::Path;

/// Why a model file could not be written or read (the path and the cause).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelFileError(pub String);

impl core::fmt::Display for ModelFileError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ModelFileError {}

fn error(e: String) -> ModelFileError {
    ModelFileError(e)
}

/// Write `model` to `path` as a burnpack with its [`NetConfig`] in the
/// metadata, so [`load`] needs nothing beside the file.
pub fn save(model: &CountModel, path: &Path) -> Result<(), ModelFileError> {
    let bytes = model.clone().into_record().into_bytes().map_err(|e| error(format!("{e:?}")))?;
    let tensors =
        burn_pack::Reader::from_bytes(bytes).and_then(|r| r.into_tensors()).map_err(|e| error(format!("{e:?}")))?;
    burn_pack::Writer::new(tensors)
        .with_metadata(NET_CONFIG_KEY, &model.config.to_string())
        .auto_extension(false)
        .write_to_file(path)
        .map_err(|e| error(format!("{}: {e:?}", path.display())))
}

/// The [`NetConfig`] a model file was saved with; `None` for a file written
/// before models described themselves (the host then reads its run's
/// `train.json`).
pub fn saved_config(path: &Path) -> Result<Option<NetConfig>, ModelFileError> {
    let reader = burn_pack::Reader::from_file(path).map_err(|e| error(format!("{}: {e:?}", path.display())))?;
    let Some(text) = reader.metadata().get(NET_CONFIG_KEY) else { return Ok(None) };
    let config = NetConfig::load_binary(text.as_bytes())
        .map_err(|e| error(format!("{}: its network settings ({NET_CONFIG_KEY}) do not read: {e}", path.display())))?;
    Ok(Some(config))
}

/// The weights of `path` in a model built from `config`.
pub fn load_as(path: &Path, config: &NetConfig, device: &Device) -> Result<CountModel, ModelFileError> {
    let record = burn::store::ModuleRecord::load(path).map_err(|e| error(format!("{}: {e:?}", path.display())))?;
    config.init(device).try_load_record(record).map_err(|e| error(format!("{}: {e:?}", path.display())))
}

/// [`saved_config`] then [`load_as`]: a model file that describes itself.
pub fn load(path: &Path, device: &Device) -> Result<CountModel, ModelFileError> {
    let config = saved_config(path)?
        .ok_or_else(|| error(format!("{}: names no network settings ({NET_CONFIG_KEY})", path.display())))?;
    load_as(path, &config, device)
}
