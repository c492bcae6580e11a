//! Where training captures come from: a dataset folder (recorded or simulated
//! captures, loaded once and split 9:1 by capture), or the simulator itself,
//! which draws a fresh, count-balanced set for every epoch on a background
//! thread while the previous epoch trains. A simulated run holds out a fixed
//! simulated set with a seed of its own.
//!
//! Epoch `e` of a simulated run is captures `e * N .. (e + 1) * N` of the
//! training stream (`N` = captures per epoch), capture `i` holding `i % (max + 1)`
//! objects and drawing from the simulator's stream `i` of the seed: no capture
//! is seen twice, counts are exactly balanced, and every epoch depends only on
//! the options, so a resumed run sees the data the uninterrupted one saw.

use crate::dataset::{Dataset, LabelRow, ObjectMark};
use crate::sim::{self, CountSpec, ObjectShape, SimConfig};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::Instant;

/// Options of a run that trains on the simulator's output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimulatedData {
    pub shape: ObjectShape,
    /// Fresh captures per epoch, each count equally often.
    pub captures_per_epoch: usize,
    /// Seed of the training stream.
    pub seed: u64,
    /// Size of the fixed held-out set.
    pub held_out_captures: usize,
    /// Its seed (no training epoch draws from it).
    pub held_out_seed: u64,
    /// Its count distribution (by default the paper's, as the targets are scored).
    pub held_out_counts: CountSpec,
    /// Domain randomisation of the training captures (`--randomize`); the
    /// held-out set stays in the standard look the targets are scored on.
    #[serde(default)]
    pub randomize: sim::Randomize,
}

impl SimulatedData {
    /// `handcount train --simulate SHAPE`'s defaults: 20,000 captures an
    /// epoch from stream seed 100, held out 1,000 `--counts paper` captures
    /// of seed 101.
    pub fn new(shape: ObjectShape) -> SimulatedData {
        SimulatedData {
            shape,
            captures_per_epoch: 20_000,
            seed: 100,
            held_out_captures: 1000,
            held_out_seed: 101,
            held_out_counts: CountSpec::Paper,
            randomize: sim::Randomize::default(),
        }
    }

    fn sim_config(&self, seed: u64, n: usize, view_size: u32, max_count: usize, counts: CountSpec) -> SimConfig {
        SimConfig { shape: self.shape, n, seed, size: view_size, max_count, counts, ..SimConfig::default() }
    }

    /// The captures of training epoch `epoch` (on the current rayon pool when
    /// `parallel`, else on this thread).
    pub fn epoch(&self, epoch: usize, view_size: u32, max_count: usize, parallel: bool) -> anyhow::Result<Dataset> {
        let one = |i: usize| self.capture(epoch, i, view_size, max_count);
        let captures: Vec<sim::Capture> = if parallel {
            (0..self.captures_per_epoch).into_par_iter().map(one).collect::<anyhow::Result<_>>()?
        } else {
            (0..self.captures_per_epoch).map(one).collect::<anyhow::Result<_>>()?
        };
        Ok(self.as_epoch(epoch, view_size, captures))
    }

    /// Capture `i` of training epoch `epoch`: stream index `epoch * N + i`,
    /// which fixes its count and its random draws.
    fn capture(&self, epoch: usize, i: usize, view_size: u32, max_count: usize) -> anyhow::Result<sim::Capture> {
        let config = SimConfig {
            randomize: self.randomize,
            ..self.sim_config(self.seed, self.captures_per_epoch, view_size, max_count, CountSpec::Balanced)
        };
        let index = epoch * self.captures_per_epoch + i;
        let mut rng = sim::capture_rng(config.seed, index);
        sim::simulate_with_count(&config, index, index % (max_count + 1), &mut rng)
            .map_err(|e| anyhow::anyhow!("simulated capture {index} (epoch {epoch}): {e}"))
    }

    fn as_epoch(&self, epoch: usize, view_size: u32, captures: Vec<sim::Capture>) -> Dataset {
        as_dataset(format!("simulated {} seed {} epoch {epoch}", self.shape.name(), self.seed), view_size, captures)
    }

    /// The fixed held-out set, simulated on the current rayon pool.
    pub fn held_out(&self, view_size: u32, max_count: usize) -> anyhow::Result<Dataset> {
        let config = self.sim_config(
            self.held_out_seed,
            self.held_out_captures,
            view_size,
            max_count,
            self.held_out_counts.clone(),
        );
        let captures = (0..config.n)
            .into_par_iter()
            .map(|i| sim::simulate_capture(&config, i).map_err(|e| anyhow::anyhow!("held-out capture {i}: {e}")))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(as_dataset(
            format!("simulated {} seed {} (held out)", self.shape.name(), self.held_out_seed),
            view_size,
            captures,
        ))
    }

    /// The `handcount simulate` command that writes the held-out set to disk.
    pub fn held_out_command(&self, view_size: u32, max_count: usize) -> String {
        format!(
            "handcount simulate --shape {} --n {} --seed {} --counts {} --size {view_size} --max {max_count} --out DIR",
            self.shape.name(),
            self.held_out_captures,
            self.held_out_seed,
            self.held_out_counts
        )
    }
}

/// Simulated captures as an in-memory dataset, named as `handcount simulate` names them.
fn as_dataset(root: String, size: u32, captures: Vec<sim::Capture>) -> Dataset {
    let start = Instant::now();
    let rows = captures
        .iter()
        .enumerate()
        .map(|(k, c)| LabelRow {
            line: k as u64 + 2,
            capture: crate::dataset::write::capture_name(c.index),
            count: Some(c.count as u32),
            shape: Some(c.shape.name().to_string()),
        })
        .collect();
    let objects = captures
        .iter()
        .map(|c| {
            c.objects.each_ref().map(|view| {
                view.iter()
                    .map(|o| ObjectMark {
                        centre: o.centre,
                        visible: o.visible_fraction(),
                        bbox: o.bbox.map(|b| b.map(|v| v as f32)),
                    })
                    .collect()
            })
        })
        .collect();
    let tactile = captures.iter().map(|c| c.tactile.clone()).collect();
    let places = captures.iter().map(|c| c.places.clone()).collect();
    let pixels = captures.into_iter().map(|c| c.views).collect();
    Dataset {
        root: PathBuf::from(root),
        size,
        rows,
        pixels,
        objects: Some(objects),
        places: Some(places),
        tactile: Some(tactile),
        load_time: start.elapsed(),
        ..Dataset::default()
    }
}

/// Training epochs of a simulated run, each made on a background thread while
/// the one before it trains. A trainer that is already waiting for its next
/// epoch (a classifier epoch is shorter than its simulation) simulates the
/// rest of it on every core, beside that thread; while the trainer is busy
/// the simulation keeps to its one thread, so it does not compete with the
/// training step (`docs/lab/epoch-feed.md`).
pub struct EpochFeed {
    data: Arc<SimulatedData>,
    view_size: u32,
    max_count: usize,
    next: Option<(Arc<EpochWork>, Option<JoinHandle<()>>)>,
}

/// Captures claimed per turn: about a tenth of a second of simulation, so
/// that a waiting trainer's helpers and the background thread finish together.
const CLAIM: usize = 8;

/// One epoch's simulation, shared by whoever works on it: each worker claims
/// the next `CLAIM` capture indices and fills their slots. Every capture is
/// seeded by its index, so who simulates it does not change it.
struct EpochWork {
    epoch: usize,
    next: AtomicUsize,
    slots: Vec<OnceLock<anyhow::Result<sim::Capture>>>,
}

impl EpochWork {
    fn new(epoch: usize, n: usize) -> Self {
        EpochWork { epoch, next: AtomicUsize::new(0), slots: (0..n).map(|_| OnceLock::new()).collect() }
    }

    /// Simulate claimed captures until none is left to claim.
    fn work(&self, data: &SimulatedData, view_size: u32, max_count: usize) {
        loop {
            let start = self.next.fetch_add(CLAIM, Ordering::Relaxed);
            if start >= self.slots.len() {
                return;
            }
            for i in start..(start + CLAIM).min(self.slots.len()) {
                let _ = self.slots[i].set(data.capture(self.epoch, i, view_size, max_count));
            }
        }
    }
}

impl EpochFeed {
    pub fn new(data: SimulatedData, view_size: u32, max_count: usize) -> Self {
        EpochFeed { data: Arc::new(data), view_size, max_count, next: None }
    }

    /// Epoch `epoch`'s captures (what the background thread has not yet
    /// made, simulated on every core of the current rayon pool), and epoch
    /// `epoch + 1` started in the background.
    pub fn take(&mut self, epoch: usize) -> anyhow::Result<Dataset> {
        let (work, thread) = match self.next.take() {
            Some((work, thread)) if work.epoch == epoch => (work, thread),
            _ => (Arc::new(EpochWork::new(epoch, self.data.captures_per_epoch)), None),
        };
        let (data, size, max) = (&*self.data, self.view_size, self.max_count);
        rayon::broadcast(|_| work.work(data, size, max));
        if let Some(thread) = thread {
            // It finishes the captures it had claimed.
            thread.join().map_err(|_| anyhow::anyhow!("the simulator thread panicked"))?;
        }
        let work = Arc::try_unwrap(work).map_err(|_| anyhow::anyhow!("the simulator thread still holds the epoch"))?;
        let captures = work
            .slots
            .into_iter()
            .enumerate()
            .map(|(i, slot)| slot.into_inner().unwrap_or_else(|| Err(anyhow::anyhow!("capture {i} was not simulated"))))
            .collect::<anyhow::Result<Vec<_>>>()?;
        self.prefetch(epoch + 1);
        Ok(self.data.as_epoch(epoch, size, captures))
    }

    /// Start simulating epoch `epoch` in the background.
    pub fn prefetch(&mut self, epoch: usize) {
        if self.next.as_ref().is_some_and(|(work, _)| work.epoch == epoch) {
            return;
        }
        let work = Arc::new(EpochWork::new(epoch, self.data.captures_per_epoch));
        let (data, size, max, mine) = (self.data.clone(), self.view_size, self.max_count, work.clone());
        // Without a thread, `take` simulates the whole epoch when it is due.
        let thread = std::thread::Builder::new()
            .name(format!("simulate-epoch-{epoch}"))
            .spawn(move || mine.work(&data, size, max))
            .ok();
        self.next = Some((work, thread));
    }
}
