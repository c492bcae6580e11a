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
        let n = self.captures_per_epoch;
        let config = SimConfig {
            randomize: self.randomize,
            ..self.sim_config(self.seed, n, view_size, max_count, CountSpec::Balanced)
        };
        let first = epoch * n;
        let one = |i: usize| {
            let index = first + i;
            let mut rng = sim::capture_rng(config.seed, index);
            sim::simulate_with_count(&config, index, index % (max_count + 1), &mut rng)
                .map_err(|e| anyhow::anyhow!("simulated capture {index} (epoch {epoch}): {e}"))
        };
        let captures: Vec<sim::Capture> = if parallel {
            (0..n).into_par_iter().map(one).collect::<anyhow::Result<_>>()?
        } else {
            (0..n).map(one).collect::<anyhow::Result<_>>()?
        };
        Ok(as_dataset(format!("simulated {} seed {} epoch {epoch}", self.shape.name(), self.seed), view_size, captures))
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
/// the one before it trains.
pub struct EpochFeed {
    data: SimulatedData,
    view_size: u32,
    max_count: usize,
    next: Option<(usize, JoinHandle<anyhow::Result<Dataset>>)>,
}

impl EpochFeed {
    pub fn new(data: SimulatedData, view_size: u32, max_count: usize) -> Self {
        EpochFeed { data, view_size, max_count, next: None }
    }

    /// Epoch `epoch`'s captures (waiting for the background thread if it is
    /// still at them, simulating on every core if it was not asked for them),
    /// and epoch `epoch + 1` started in the background.
    pub fn take(&mut self, epoch: usize) -> anyhow::Result<Dataset> {
        let set = match self.next.take() {
            Some((e, handle)) if e == epoch => {
                handle.join().map_err(|_| anyhow::anyhow!("the simulator thread panicked"))??
            }
            _ => self.data.epoch(epoch, self.view_size, self.max_count, true)?,
        };
        self.prefetch(epoch + 1);
        Ok(set)
    }

    /// Start simulating epoch `epoch` in the background.
    pub fn prefetch(&mut self, epoch: usize) {
        if self.next.as_ref().is_some_and(|(e, _)| *e == epoch) {
            return;
        }
        let (data, size, max) = (self.data.clone(), self.view_size, self.max_count);
        // Without a thread, `take` simulates the epoch itself when it is due.
        if let Ok(handle) = std::thread::Builder::new()
            .name(format!("simulate-epoch-{epoch}"))
            .spawn(move || data.epoch(epoch, size, max, false))
        {
            self.next = Some((epoch, handle));
        }
    }
}
