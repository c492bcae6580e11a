//! A training run's folder: the checkpoint after every epoch (atomic
//! writes), the model, the report, and reading runs already trained (the
//! `--init` model's run, its settings and held-out split).

use super::*;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct CheckpointHeader {
    pub(super) config: TrainConfig,
    /// Stage and epoch the checkpoint follows (both 1-based for epochs done).
    pub(super) stage: u8,
    pub(super) epochs_done: usize,
    pub(super) history: Vec<EpochLog>,
    /// [`Dataset::fingerprint`] of a folder run's captures (a simulated run's
    /// are fixed by its options); absent in checkpoints made before it existed.
    #[serde(default)]
    pub(super) data: Option<String>,
    /// With model selection: the best epoch of the stage in progress (its
    /// weights in [`select::BEST_WEIGHTS`]) and the epochs earlier stages kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(super) best: Option<select::Best>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub(super) kept: Vec<select::Best>,
}

/// The files of a training run's folder: the checkpoint after every epoch,
/// then the model, its history and options, and the curves.
pub mod run_files {
    pub const CHECKPOINT: &str = "checkpoint.bin";
    pub const MODEL: &str = "model.bpk";
    pub const REPORT: &str = "train.json";
    pub const CURVES: &str = "curves.png";
    /// Every file a run writes (what `train --force` removes first).
    pub const ALL: [&str; 5] = [CHECKPOINT, MODEL, REPORT, CURVES, super::select::BEST_WEIGHTS];
}
use run_files::CHECKPOINT;

const MAGIC: &[u8; 8] = b"HCCKPT01";

/// A finished run.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub history: Vec<EpochLog>,
    pub test_indices: Vec<usize>,
    /// Names of the held-out captures (`handcount eval --held-out` reads them).
    pub test_captures: Vec<String>,
    pub model_path: PathBuf,
    pub seconds: f64,
    /// Every epoch done and the model written (see [`train_for`]).
    pub finished: bool,
    /// With `--init`: the starting model's and the trained model's accuracy
    /// on this run's held-out captures (training may have made it worse).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_comparison: Option<InitComparison>,
    /// With model selection: the epoch each stage kept, where it was not its last.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub kept_epochs: Vec<select::Best>,
    /// The run ended worse than its `--init` model on the held-out split,
    /// and its model file is that starting model ([`select::Selection::keep_better`]).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub kept_start: bool,
}

impl TrainReport {
    /// A finished run's report: its curve, its held-out captures (indices
    /// and names) and its model in `out`, nothing kept back.
    pub fn finished(
        history: Vec<EpochLog>,
        (test_indices, test_captures): (Vec<usize>, Vec<String>),
        out: &Path,
        start: Instant,
    ) -> TrainReport {
        TrainReport {
            history,
            test_indices,
            test_captures,
            model_path: out.join(run_files::MODEL),
            seconds: start.elapsed().as_secs_f64(),
            finished: true,
            init_comparison: None,
            kept_epochs: Vec::new(),
            kept_start: false,
        }
    }

    /// A run stopped after the epochs asked for (`--stop-after-epochs`):
    /// its curve so far and its checkpoint in `out`, no model yet.
    pub fn unfinished(history: Vec<EpochLog>, out: &Path, start: Instant) -> TrainReport {
        TrainReport {
            history,
            test_indices: Vec::new(),
            test_captures: Vec::new(),
            model_path: out.join(CHECKPOINT),
            seconds: start.elapsed().as_secs_f64(),
            finished: false,
            init_comparison: None,
            kept_epochs: Vec::new(),
            kept_start: false,
        }
    }
}

/// How a run that started from a trained model compares with that model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct InitComparison {
    pub before: f64,
    pub after: f64,
}

impl InitComparison {
    /// The trained model counts fewer held-out captures right than it started with.
    pub fn worse(&self) -> bool {
        self.after < self.before
    }
}

/// The model a `--init` run starts from and its run's epochs, refused when
/// it cannot be the start of `config`'s run (other classes, input or Fourier
/// weight: the weights would not mean what the run assumes).
impl Trainer<'_> {
    pub(super) fn initial_model(&self, path: &Path) -> anyhow::Result<(CountModel, Vec<EpochLog>)> {
        let Trainer { config, ref device, .. } = *self;
        let (was, _) = trained_run(path).with_context(|| format!("--init {}", path.display()))?;
        // The run's curve, when its train.json is there (a model file alone has none).
        let json = path.with_file_name(run_files::REPORT).exists().then(|| run_report(path)).transpose()?;
        let differs = |what: &str, a: String, b: String| {
            anyhow::anyhow!("--init {}: that model was trained with {what} {a}, this run has {b}", path.display())
        };
        if was.views != config.views {
            return Err(differs("--views", format!("{:?}", was.views), format!("{:?}", config.views)));
        }
        let model = load_model(path, device).with_context(|| format!("--init {}", path.display()))?;
        let (has, wants) = (&model.config, &config.net);
        if has.classes != wants.classes {
            return Err(differs("--max", (has.classes - 1).to_string(), config.max_count().to_string()));
        }
        if has.view_size != wants.view_size {
            return Err(differs("--size", has.view_size.to_string(), wants.view_size.to_string()));
        }
        if has.widths != wants.widths {
            return Err(differs("--widths", format!("{:?}", has.widths), format!("{:?}", wants.widths)));
        }
        if has.depth() != wants.depth() {
            return Err(differs("--depth", format!("{:?}", has.depth()), format!("{:?}", wants.depth())));
        }
        if (has.grid(), has.spatial(), has.attention()) != (wants.grid(), wants.spatial(), wants.attention()) {
            let name = |n| Pooling::of(n).map_or("another head".into(), |p| format!("{p:?}"));
            return Err(differs("--pooling", name(has), name(wants)));
        }
        if has.fourier_weight != wants.fourier_weight {
            return Err(differs("--fourier-weight", has.fourier_weight.to_string(), wants.fourier_weight.to_string()));
        }
        if (has.hidden, has.dropout) != (wants.hidden, wants.dropout) {
            let (a, b) = (format!("{} / {}", has.hidden, has.dropout), format!("{} / {}", wants.hidden, wants.dropout));
            return Err(differs("classifier units / dropout", a, b));
        }
        let mut history: Vec<EpochLog> =
            json.and_then(|j| serde_json::from_value(j["report"]["history"].clone()).ok()).unwrap_or_default();
        history.iter_mut().for_each(|e| e.inherited = true);
        Ok((model, history))
    }
}

/// Share of `held`'s captures `model` counts right.
impl Trainer<'_> {
    pub(super) fn held_out_accuracy(&self, model: &CountModel, held: &HeldOutSet) -> f64 {
        let pred = predict(model, &held.set, &held.captures, self.config, &self.device);
        let right = pred.iter().zip(&held.captures).filter(|(p, i)| **p == held.labels[**i]).count();
        right as f64 / held.captures.len().max(1) as f64
    }
}

pub fn write_atomically(path: &Path, parts: &[&[u8]]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        for p in parts {
            f.write_all(p)?;
        }
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

pub(super) fn save_checkpoint(
    dir: &Path,
    header: &CheckpointHeader,
    model: &CountModel,
    optim: &[u8],
) -> anyhow::Result<()> {
    write_checkpoint(dir, header, &weights_of(model)?, optim)
}

/// `model`'s weights in the checkpoint's form (burnpack).
pub(super) fn weights_of(model: &CountModel) -> anyhow::Result<Vec<u8>> {
    model.embedder.sync_running_stats();
    Ok(model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?.to_vec())
}

/// `model` with the weights `bytes` ([`weights_of`]) hold.
pub(super) fn with_weights(model: CountModel, bytes: Vec<u8>) -> anyhow::Result<CountModel> {
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    model.try_load_record(record).map_err(|e| anyhow::anyhow!("{e:?}"))
}

pub(super) fn write_checkpoint(
    dir: &Path,
    header: &CheckpointHeader,
    weights: &[u8],
    optim: &[u8],
) -> anyhow::Result<()> {
    write_checkpoint_file(dir, header, weights, optim)
}

pub(super) fn load_checkpoint(dir: &Path) -> anyhow::Result<(CheckpointHeader, Vec<u8>, Vec<u8>)> {
    load_checkpoint_file(dir)
}

/// The checkpoint layout: magic, then header (JSON; each method has its
/// own), weights (burnpack) and optimizer state, each behind its length as
/// a little-endian u64.
pub fn write_checkpoint_file<H: Serialize>(dir: &Path, header: &H, weights: &[u8], optim: &[u8]) -> anyhow::Result<()> {
    let head = serde_json::to_vec(header)?;
    let len = |b: &[u8]| (b.len() as u64).to_le_bytes();
    write_atomically(&dir.join(CHECKPOINT), &[MAGIC, &len(&head), &head, &len(weights), weights, &len(optim), optim])?;
    Ok(())
}

/// [`write_checkpoint_file`]'s header, weights and optimizer state.
pub fn load_checkpoint_file<H: serde::de::DeserializeOwned>(dir: &Path) -> anyhow::Result<(H, Vec<u8>, Vec<u8>)> {
    let path = dir.join(CHECKPOINT);
    let mut bytes = Vec::new();
    std::fs::File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .with_context(|| format!("--resume: cannot read the checkpoint {}", path.display()))?;
    let bad = || anyhow::anyhow!("{}: not a handcount checkpoint (truncated or corrupt)", path.display());
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(bad());
    }
    let mut at = 8;
    let mut take = |bytes: &[u8]| -> anyhow::Result<Vec<u8>> {
        let len = u64::from_le_bytes(bytes.get(at..at + 8).ok_or_else(bad)?.try_into()?) as usize;
        let out = bytes.get(at + 8..at + 8 + len).ok_or_else(bad)?.to_vec();
        at += 8 + len;
        Ok(out)
    };
    let head = take(&bytes)?;
    let weights = take(&bytes)?;
    let optim = take(&bytes)?;
    Ok((serde_json::from_slice(&head)?, weights, optim))
}

/// `model` with the training-only heads `config`'s density loss trains (and
/// the checkpoint holds).
pub(super) fn with_training_heads(model: CountModel, config: &TrainConfig, device: &Device) -> CountModel {
    match (config.density_weight > 0.0, config.density_mass) {
        (false, _) => model,
        (true, data::DensityMass::Scene) => model.with_density_head(device).with_scene_head(device),
        (true, _) => model.with_density_head(device),
    }
}

/// The options and model of the run `dir`'s checkpoint, its training-only
/// heads included (which `model.bpk` drops): for looking at what those heads
/// learnt (`examples/scene_count.rs`).
pub fn checkpoint_model(dir: &Path, device: &Device) -> anyhow::Result<(TrainConfig, CountModel)> {
    let (head, weights, _) = load_checkpoint(dir)?;
    let config = head.config;
    let model = with_training_heads(config.net.init(device), &config, device);
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(weights))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let model = model.try_load_record(record).map_err(|e| anyhow::anyhow!("{}: {e:?}", dir.display()))?;
    Ok((config, model))
}

/// Rewrite the options stored in `dir`'s checkpoint (tests use it to stand in
/// for a run killed part-way; the checkpoint's state is left as it was).
pub fn retag_checkpoint(dir: &Path, config: &TrainConfig) -> anyhow::Result<()> {
    let (mut head, weights, optim) = load_checkpoint(dir)?;
    head.config = config.clone();
    write_checkpoint(dir, &head, &weights, &optim)
}

/// Which captures a training run held out: by name, or (older runs) by index.
pub enum HeldOut {
    Names(Vec<String>),
    Indices(Vec<usize>),
}

/// The options a model was trained with and the captures its run held out,
/// from the `train.json` beside it; for a model file alone, what the file
/// says of itself (tiled views, the recipe's defaults otherwise, nothing
/// held out).
pub fn trained_run(model: &Path) -> anyhow::Result<(TrainConfig, HeldOut)> {
    if !model.with_file_name(run_files::REPORT).exists()
        && let Some(net) = model::saved_config(model)?
    {
        return Ok((TrainConfig::for_net(&net), HeldOut::Names(Vec::new())));
    }
    trained_run_of(&run_report(model)?, model)
}

/// The `train.json` beside `model`, parsed.
fn run_report(model: &Path) -> anyhow::Result<serde_json::Value> {
    let path = model.with_file_name(run_files::REPORT);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: needed beside the model for its options", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", path.display()))
}

/// [`trained_run`] from `model`'s parsed `train.json`.
fn trained_run_of(json: &serde_json::Value, model: &Path) -> anyhow::Result<(TrainConfig, HeldOut)> {
    let path = model.with_file_name(run_files::REPORT);
    if let Some(method) = json["method"].as_str().filter(|m| *m != "contrastive") {
        anyhow::bail!(
            "{} is a {method} baseline (float only): `handcount eval` scores it; export, verify and the core run \
             the contrastive model",
            model.display()
        );
    }
    let config = serde_json::from_value(json["config"].clone())
        .with_context(|| format!("{}: no training options", path.display()))?;
    Ok((config, held_out_in(json)))
}

/// The held-out captures a run's parsed `train.json` lists.
fn held_out_in(json: &serde_json::Value) -> HeldOut {
    let report = &json["report"];
    match serde_json::from_value(report["test_captures"].clone()) {
        Ok(names) => HeldOut::Names(names),
        Err(_) => HeldOut::Indices(serde_json::from_value(report["test_indices"].clone()).unwrap_or_default()),
    }
}

/// The held-out captures of the run beside `model` (any method's
/// `train.json`), and the shape its simulated captures had, if any.
pub fn run_held_out(model: &Path) -> anyhow::Result<(HeldOut, Option<crate::sim::ObjectShape>)> {
    let json = run_report(model)?;
    let shape = serde_json::from_value(json["config"]["simulate"]["shape"].clone()).ok();
    Ok((held_out_in(&json), shape))
}

/// Load a model saved by [`train`] (`model.bpk`): its settings come from the
/// file itself ([`model::saved_config`]); a file saved before models carried
/// them takes them from the `train.json` beside it.
pub fn load_model(path: &Path, device: &Device) -> anyhow::Result<CountModel> {
    let config = match model::saved_config(path)? {
        Some(config) => config,
        None => {
            trained_run(path)
                .with_context(|| {
                    format!("{}: the file names no network settings, so they come from its run", path.display())
                })?
                .0
                .net
        }
    };
    Ok(model::load_as(path, &config, device)?)
}

/// Write a finished run into `out`: its model (saved by `save` to a
/// temporary file, then renamed, so a stop never leaves half a model at
/// [`TrainReport::model_path`]), `train.json` (the run's own `fields` and the
/// report under `report`) and the curves.
pub fn write_finished_run(
    out: &Path,
    report: &TrainReport,
    save: impl FnOnce(&Path) -> anyhow::Result<()>,
    mut fields: serde_json::Map<String, serde_json::Value>,
) -> anyhow::Result<()> {
    let tmp = out.join("model.bpk.tmp");
    save(&tmp)?;
    std::fs::rename(&tmp, &report.model_path)?;
    fields.insert("report".into(), serde_json::to_value(report)?);
    let json = serde_json::Value::Object(fields);
    write_atomically(&out.join(run_files::REPORT), &[serde_json::to_string_pretty(&json)?.as_bytes()])?;
    curves(&report.history).save(out.join(run_files::CURVES))?;
    Ok(())
}

/// A run's own fields of `train.json`, by name.
pub fn run_fields<const N: usize>(
    fields: [(&str, serde_json::Value); N],
) -> serde_json::Map<String, serde_json::Value> {
    fields.into_iter().map(|(name, value)| (name.to_string(), value)).collect()
}
