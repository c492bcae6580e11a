//! The stages of a run behind a [`Trainer`], which holds what every stage
//! reads (the run's settings, the device, its folder, its progress bar):
//! where the run starts (fresh, its checkpoint, or `--init`), each epoch's
//! steps, the figures after it, the checkpoint, and the finished run.

use super::*;

/// What a stage trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum StageKind {
    /// SupCon on `z'`: the encoder and projection head.
    Contrastive,
    /// Cross-entropy on the classifier alone, the embedder frozen (its batch
    /// norm in inference mode, statistics re-estimated first).
    Classifier,
    /// Cross-entropy through the whole network.
    EndToEnd,
}

impl StageKind {
    /// Stage 1's kind (`contrastive`) or stage 2's.
    pub(super) fn of(contrastive: bool) -> Self {
        if contrastive { StageKind::Contrastive } else { StageKind::Classifier }
    }
}

/// One stage of a run: its number (what `train.json`, checkpoints and the
/// epoch seeds record), what it trains, for how many epochs, at what
/// learning rate.
#[derive(Clone, Copy, Debug)]
struct Stage {
    number: u8,
    kind: StageKind,
    epochs: usize,
    lr: f64,
}

impl Stage {
    /// The stages `config` runs, in order. SupCon: 1 contrastive, 2 the
    /// classifier, 3 the optional end-to-end fine-tuning; cross-entropy alone
    /// is one end-to-end stage numbered 2 (the classifier's number: it is the
    /// stage that reports held-out accuracy).
    fn plan(config: &TrainConfig) -> Vec<Stage> {
        let stage = |number, kind, epochs, lr| Stage { number, kind, epochs, lr };
        match config.objective {
            Objective::Supcon => vec![
                stage(1, StageKind::Contrastive, config.contrastive_epochs, config.run.lr),
                stage(
                    2,
                    StageKind::Classifier,
                    config.classifier_epochs,
                    config.classifier_lr.unwrap_or(config.run.lr),
                ),
                stage(3, StageKind::EndToEnd, config.finetune_epochs, config.finetune_lr),
            ],
            Objective::CrossEntropy => {
                vec![stage(2, StageKind::EndToEnd, config.contrastive_epochs + config.classifier_epochs, config.run.lr)]
            }
        }
    }
}

/// Where an epoch stands: its stage, its number in it, and its first step
/// among the stage's steps (for the learning-rate schedule).
struct EpochPlace {
    stage: Stage,
    epoch: usize,
    first_step: usize,
    total_steps: usize,
}

/// An epoch's batches: sample indices into `set`, their counts, and the
/// augmentation and its generator.
struct EpochBatches<'a> {
    set: &'a Dataset,
    chunks: &'a [Vec<usize>],
    labels: &'a [u32],
    aug: Augment,
    rng: rand_chacha::ChaCha8Rng,
}

/// What an epoch's steps add up to.
struct EpochSums {
    loss: f64,
    /// The weighted density loss (stage 1 with `--density-weight`).
    density: f64,
    steps: usize,
    /// Right predictions and predictions made (the cross-entropy stages).
    correct: usize,
    seen: usize,
}

/// A run being trained: its options, the device it trains on, its folder
/// and its progress bar, which every stage reads. The stages are its
/// methods ([`Trainer::run`]).
pub(super) struct Trainer<'a> {
    pub(super) config: &'a TrainConfig,
    pub(super) device: Device,
    pub(super) out: &'a Path,
    pub(super) bar: &'a ProgressBar,
}

impl Trainer<'_> {
    /// [`train_for`]'s run: every stage [`Stage::plan`] lists, from where the
    /// checkpoint or `--init` leaves off, a checkpoint after every epoch.
    pub(super) fn run(
        &self,
        set: Option<&Dataset>,
        resume: bool,
        epochs: Option<usize>,
    ) -> anyhow::Result<TrainReport> {
        let Trainer { config, ref device, out, bar } = *self;
        let start = Instant::now();
        let mut budget = epochs.unwrap_or(usize::MAX);
        device.seed(config.run.seed);
        let mut captures =
            Captures::new(set, &config.run, config.views, (config.max_count(), config.view_size()), bar)?;
        let train_len = captures.samples_per_epoch();
        let data_identity = captures.identity();
        let Start { mut model, mut history, mut done, optim: mut optim_bytes, best, mut kept } =
            self.start(resume, data_identity.as_deref())?;
        let mut tracker = select::Tracker { best };
        // Training minutes before this process started (a resumed run's curve goes on).
        let minutes_before = history.last().map_or(0.0, |e: &EpochLog| e.minutes);

        let aug = config.run.augmentation();
        let stages = Stage::plan(config);
        // A simulated run's epochs are numbered over all stages: each draws its own captures.
        let epoch_offset = |stage: u8| stages.iter().take_while(|s| s.number != stage).map(|s| s.epochs).sum::<usize>();
        let steps_per_epoch = |kind: StageKind| config.steps_per_epoch(kind, train_len);
        bar.set_length(stages.iter().map(|s| (s.epochs * steps_per_epoch(s.kind)) as u64).sum());

        for &current in &stages {
            let Stage { number: stage, kind, epochs, .. } = current;
            if stage < done.0 || (stage == done.0 && done.1 >= epochs && epochs > 0) || epochs == 0 {
                bar.inc((epochs * steps_per_epoch(kind)) as u64);
                continue;
            }
            let first = if stage == done.0 { done.1 } else { 0 };
            bar.inc((first * steps_per_epoch(kind)) as u64);
            let mut optim = config.optimizer.init();
            if let (Some(bytes), true) = (optim_bytes.take(), stage == done.0 && first > 0) {
                optim = optim
                    .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
                    .map_err(|e| anyhow::anyhow!("optimizer state: {e:?}"))?;
            }
            let total_steps = epochs * steps_per_epoch(kind);
            let mut frozen = None;
            let (mut last, mut stopped) = (first, false);
            // The checkpoint's header after `epochs_done` epochs of this stage.
            let header_after =
                |epochs_done: usize, history: &[EpochLog], best, kept: &[select::Best]| CheckpointHeader {
                    config: config.clone(),
                    stage,
                    epochs_done,
                    history: history.to_vec(),
                    data: data_identity.clone(),
                    best,
                    kept: kept.to_vec(),
                };
            for epoch in first..epochs {
                if budget == 0 {
                    return Ok(TrainReport::unfinished(history, out, start));
                }
                budget -= 1;
                let t0 = Instant::now();
                if config.run.simulate.is_some() {
                    bar.set_message(format!("stage {stage} epoch {}/{epochs}: simulating", epoch + 1));
                }
                let (set, pool, sample_labels) = captures.epoch(epoch_offset(stage) + epoch)?;
                let set: &Dataset = &set;
                let mut rng = crate::sim::capture_rng(config.run.seed ^ (stage as u64) << 32, epoch);
                // Dropout draws from the device's generator: reseed it per epoch too.
                device.seed(rng.random());
                // Hard-count mining weighs stage 1 only: a classifier trained on
                // weighted counts would learn the weights as a prior.
                let weights = config.count_weights.as_deref().filter(|_| kind == StageKind::Contrastive);
                let order = data::weighted_epoch(&pool, &sample_labels, weights, &mut rng);
                // Batch-norm statistics are re-estimated on `order`, the balanced
                // draw the network trains on, never on the pool as it is: the
                // projection head's batch norm centres the pooled features over
                // the batch, so statistics of a set of mostly empty hands (a
                // recorded set at the paper's counts) move every capture's
                // features and its count (a fine-tuning test: 86.7 -> 50 %
                // held out at a learning rate of 1e-7).
                // Stage 2 of SupCon reads a frozen encoder and head: re-estimate
                // their statistics and take their inference copy once. (A run
                // resumed inside stage 2 has them in its checkpoint already.)
                if kind == StageKind::Classifier && frozen.is_none() {
                    if epoch == 0 {
                        self.recalibrate_batch_norm(&model, set, &order);
                        if config.selection.centroid_classifier {
                            model = self.centroid_classifier(model, set, &pool, &sample_labels);
                        }
                    }
                    frozen = Some(model.embedder.valid());
                }
                let chunks: Vec<Vec<usize>> = data::batches(
                    &order,
                    config.run.batch,
                    if kind == StageKind::Contrastive { config.repeats() } else { 1 },
                )
                .collect();
                let place =
                    EpochPlace { stage: current, epoch, first_step: epoch * steps_per_epoch(kind), total_steps };
                let batches = EpochBatches { set, chunks: &chunks, labels: &sample_labels, aug, rng };
                let sums;
                (model, sums) = self.epoch(model, &mut optim, &place, batches, frozen.as_ref())?;
                let (probe_accuracy, test_accuracy) =
                    self.evaluate(&model, kind, set, &order, &sample_labels, &captures.held_out);
                let minutes = minutes_before + start.elapsed().as_secs_f64() / 60.0;
                history.push(EpochLog::of(
                    &current,
                    epoch,
                    &sums,
                    (probe_accuracy, test_accuracy),
                    config,
                    t0,
                    minutes,
                ));
                print_line(bar, &epoch_line(history.last().expect("pushed above")));
                // Model selection: the stage's best epoch so far, and whether it is time to stop.
                let weights = weights_of(&model)?;
                let score = if kind == StageKind::Contrastive { probe_accuracy } else { test_accuracy };
                if let (p @ 1.., Some(score)) = (config.selection.patience, score) {
                    stopped = tracker.after_epoch(stage, epoch + 1, score, &weights, p, out)?;
                }
                last = epoch + 1;
                let optim_state = optim.into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let header = header_after(epoch + 1, &history, tracker.best, &kept);
                write_checkpoint(out, &header, &weights, &optim_state)?;
                if stopped {
                    bar.inc(((epochs - last) * steps_per_epoch(kind)) as u64);
                    print_line(
                        bar,
                        &format!(
                            "stage {stage}: no better held-out epoch in {} epochs, stage ended",
                            config.selection.patience
                        ),
                    );
                    break;
                }
            }
            if config.selection.patience > 0 {
                let restored;
                (model, restored) = tracker.restore(stage, last, model, out)?;
                if let Some(b) = restored {
                    print_line(
                        bar,
                        &format!("stage {stage}: kept epoch {}, its best ({:.2} % held out)", b.epoch, 100.0 * b.score),
                    );
                    kept.push(b);
                }
                // The stage is done, with the weights it keeps: a resumed run goes on from here.
                if restored.is_some() || stopped {
                    save_checkpoint(out, &header_after(epochs, &history, None, &kept), &model, &[])?;
                }
            }
            done = (stage + 1, 0);
        }

        self.finish(model, history, kept, &captures.held_out, start)
    }

    /// The [`Start`] of the run in its folder. A checkpoint made with other
    /// options, or on other captures than `data_identity` names, is refused.
    fn start(&self, resume: bool, data_identity: Option<&str>) -> anyhow::Result<Start> {
        let Trainer { config, ref device, out, .. } = *self;
        // The density (and scene) heads train beside the encoder and live in the
        // checkpoint, not in the finished model ([`finish`] drops them).
        let with_head = |m: CountModel| with_training_heads(m, config, device);
        let model = with_head(config.net.init(device));
        if resume {
            let (head, weights, optim) = load_checkpoint(out)?;
            anyhow::ensure!(head.config == *config, "{}: the checkpoint was made with other options", out.display());
            if let (Some(was), Some(now)) = (&head.data, data_identity) {
                anyhow::ensure!(
                    was == now,
                    "{}: the checkpoint was trained on other captures ({was}); --data now holds {now}",
                    out.display()
                );
            }
            let model = with_weights(model, weights)?;
            return Ok(Start {
                model,
                history: head.history,
                done: (head.stage, head.epochs_done),
                optim: Some(optim),
                best: head.best,
                kept: head.kept,
            });
        }
        let (model, history) = match &config.init {
            Some(init) => {
                let (m, history) = self.initial_model(init)?;
                (with_head(m), history)
            }
            None => (model, Vec::new()),
        };
        Ok(Start { model, history, done: (1, 0), optim: None, best: None, kept: Vec::new() })
    }

    /// One epoch of `place.stage`: a step of its objective ([`step`]) on each
    /// batch, in order. Batches are assembled and augmented on a thread of their
    /// own, in order and from the epoch's generator (so the run is the same),
    /// while the model trains on the batch before. A diverged loss stops the run
    /// before its step, so the last checkpoint stays the last good one.
    fn epoch(
        &self,
        model: CountModel,
        optim: &mut burn::optim::ModuleOptimizer,
        place: &EpochPlace,
        batches: EpochBatches,
        frozen: Option<&model::Embedder>,
    ) -> anyhow::Result<(CountModel, EpochSums)> {
        let Trainer { config, ref device, out, bar } = *self;
        let Stage { number: stage, kind, epochs, lr: base_lr } = place.stage;
        let EpochBatches { set, chunks, labels, aug, rng } = batches;
        let ce = CrossEntropyLossConfig::new().init(device);
        // Stage 1's keys of earlier batches: empty at each epoch's start, so a
        // resumed run repeats this one.
        let mut memory = loss::Memory::new(config.memory);
        let mut sums = EpochSums { loss: 0.0, density: 0.0, steps: 0, correct: 0, seen: 0 };
        let density = kind == StageKind::Contrastive && config.density_weight > 0.0;
        let model = std::thread::scope(|scope| -> anyhow::Result<CountModel> {
            let mut model = model;
            let (tx, rx) = std::sync::mpsc::sync_channel(2);
            let mut batch_rng = rng;
            scope.spawn(move || {
                for chunk in chunks {
                    let (x, shifts) = data::batch_data_and_shifts(set, config.views, chunk, aug, &mut batch_rng);
                    let targets =
                        if density { data::density_targets(set, chunk, &shifts, config.density_mass) } else { None };
                    if tx.send((x, targets)).is_err() {
                        break;
                    }
                }
            });
            for (k, (chunk, (x, targets))) in chunks.iter().zip(rx).enumerate() {
                let x = Tensor::from_data(x, device);
                let y: Vec<u32> = chunk.iter().map(|&i| labels[i]).collect();
                let (value, right, grads) = match (kind, frozen) {
                    (StageKind::Contrastive, _) => {
                        let targets = targets.map(|t| (Tensor::from_data(t, device), config.density_weight));
                        let (value, aux, grads) =
                            step::supcon(&model, x, &y, config.temperature, config.run.replicas, &mut memory, targets);
                        sums.density += aux;
                        (value, None, grads)
                    }
                    (StageKind::Classifier, Some(embedder)) => {
                        let (value, right, grads) = step::classifier(&model, embedder, x, &y, &ce, config.run.replicas);
                        (value, Some(right), grads)
                    }
                    (StageKind::Classifier | StageKind::EndToEnd, _) => {
                        let (value, right, grads) = step::cross_entropy(&model, x, &y, &ce, config.run.replicas);
                        (value, Some(right), grads)
                    }
                };
                if let Some(right) = right {
                    sums.correct += right;
                    sums.seen += y.len();
                }
                anyhow::ensure!(
                    value.is_finite(),
                    "stage {stage} epoch {} step {}: the loss is {value}: training diverged (try a smaller --lr \
                 or a larger --temperature); the last good checkpoint, if any, is kept in {}",
                    place.epoch + 1,
                    k + 1,
                    out.display()
                );
                let lr = config.run.lr_at(base_lr, place.first_step + k, place.total_steps);
                model = optim.step(lr, model, grads);
                sums.loss += value;
                sums.steps += 1;
                bar.set_message(format!(
                    "stage {stage} epoch {}/{epochs} loss {:.3}",
                    place.epoch + 1,
                    sums.loss / sums.steps as f64
                ));
                bar.inc(1);
            }
            Ok(model)
        })?;
        Ok((model, sums))
    }

    /// After an epoch of stage kind `kind` on `order` of `set`: the batch-norm
    /// statistics the next use reads, and the epoch's figures: the centroid
    /// probe (the contrastive stage, on the pool) and the held-out accuracy
    /// (the stages that train a classifier).
    fn evaluate(
        &self,
        model: &CountModel,
        kind: StageKind,
        set: &Dataset,
        order: &[usize],
        labels: &[u32],
        held_out: &HeldOutSet,
    ) -> (Option<f64>, Option<f64>) {
        if kind == StageKind::EndToEnd {
            self.recalibrate_batch_norm(model, set, order);
        }
        let probe = if kind == StageKind::Contrastive {
            // Inference reads the running statistics, which trail the weights.
            self.recalibrate_batch_norm(model, set, order);
            self.centroid_probe(model, set, order, labels, held_out)
        } else {
            None
        };
        let test = (kind != StageKind::Contrastive && !held_out.captures.is_empty())
            .then(|| self.held_out_accuracy(model, held_out));
        (probe, test)
    }

    /// The end of a finished run: `model.bpk`, the comparison with the `--init`
    /// model on the held-out captures, `train.json` and `curves.png`.
    fn finish(
        &self,
        mut model: CountModel,
        history: Vec<EpochLog>,
        kept_epochs: Vec<select::Best>,
        held_out: &HeldOutSet,
        start: Instant,
    ) -> anyhow::Result<TrainReport> {
        let Trainer { config, ref device, out, .. } = *self;
        model.embedder.sync_running_stats();
        (model.density, model.scene) = (None, None);
        // A folder run names its held-out split; a simulated run's is its own set.
        let (test_indices, test_captures) = held_out.listing(config.run.simulate.is_none());
        // Both models on the same held-out captures: what the run bought, or lost.
        let mut kept_start = false;
        let init_comparison = match &config.init {
            Some(init) if !held_out.captures.is_empty() => {
                let before = load_model(init, device)?;
                let c = InitComparison {
                    before: self.held_out_accuracy(&before, held_out),
                    after: self.held_out_accuracy(&model, held_out),
                };
                if config.selection.keep_better && c.worse() {
                    (model, kept_start) = (before, true);
                }
                Some(c)
            }
            _ => None,
        };
        let report = TrainReport {
            init_comparison,
            kept_epochs,
            kept_start,
            ..TrainReport::finished(history, (test_indices, test_captures), out, start)
        };
        let side = config.views.input_side(config.net.view_size);
        let fields = run_fields([
            ("config", serde_json::to_value(config)?),
            ("macs_per_input", config.net.macs(side).into()),
            ("parameters", model.num_params().into()),
        ]);
        write_finished_run(out, &report, |tmp| Ok(model::save(&model, tmp)?), fields)?;
        Ok(report)
    }
}

impl EpochLog {
    /// The log line of epoch `epoch` (0-based) of `stage`.
    fn of(
        stage: &Stage,
        epoch: usize,
        sums: &EpochSums,
        (probe_accuracy, test_accuracy): (Option<f64>, Option<f64>),
        config: &TrainConfig,
        started: Instant,
        minutes: f64,
    ) -> EpochLog {
        let steps = sums.steps.max(1) as f64;
        EpochLog {
            stage: stage.number,
            epoch: epoch + 1,
            loss: sums.loss / steps,
            train_accuracy: (sums.seen > 0).then(|| sums.correct as f64 / sums.seen as f64),
            test_accuracy,
            probe_accuracy,
            density_loss: (stage.kind == StageKind::Contrastive && config.density_weight > 0.0)
                .then(|| sums.density / steps),
            seconds: started.elapsed().as_secs_f64(),
            minutes,
            inherited: false,
        }
    }
}

/// A line above the progress bar (or on stderr where the bar is hidden).
fn print_line(bar: &ProgressBar, line: &str) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// Where a run starts: fresh weights, its checkpoint (`resume`), or the
/// trained model of `--init`; with the epochs already done (stage, epochs of
/// it) and, from a checkpoint, the optimizer's state.
struct Start {
    model: CountModel,
    history: Vec<EpochLog>,
    done: (u8, usize),
    optim: Option<Vec<u8>>,
    best: Option<select::Best>,
    kept: Vec<select::Best>,
}
