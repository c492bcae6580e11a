//! Where a run's captures come from ([`Captures`]: a folder split once, or
//! the simulator's fresh epochs) and the captures it holds out
//! ([`HeldOutSet`]): what every trainer, the contrastive model's and the
//! baselines', reads its batches from.

use super::*;

pub(super) fn labels_of(set: &Dataset, max_count: usize) -> anyhow::Result<Vec<u32>> {
    set.rows
        .iter()
        .map(|r| {
            let c = r.count.ok_or_else(|| anyhow::anyhow!("line {}: capture {} has no count", r.line, r.capture))?;
            anyhow::ensure!(
                c as usize <= max_count,
                "line {}: capture {} holds {c} objects, more than --max {max_count}",
                r.line,
                r.capture
            );
            Ok(c)
        })
        .collect()
}

/// Each sample's count from its capture's (`per` samples a capture: the
/// tiled input, or each of the four views).
pub(super) fn per_sample(labels: &[u32], per: usize) -> Vec<u32> {
    labels.iter().flat_map(|&l| std::iter::repeat_n(l, per)).collect()
}

/// The held-out captures of a run: its dataset's test split, or the fixed
/// simulated set of a simulated run.
pub struct HeldOutSet<'a> {
    pub set: std::borrow::Cow<'a, Dataset>,
    /// The held-out captures, indices into `set`.
    pub captures: Vec<usize>,
    /// Every capture's count in `set`, by index.
    pub labels: Vec<u32>,
}

impl HeldOutSet<'_> {
    /// What a run's report lists of its held-out captures: a folder run's
    /// split, by index and by name; nothing for a simulated run's own set.
    pub fn listing(&self, folder_run: bool) -> (Vec<usize>, Vec<String>) {
        if !folder_run {
            return (Vec::new(), Vec::new());
        }
        (self.captures.clone(), self.captures.iter().map(|&i| self.set.rows[i].capture.clone()).collect())
    }
}

/// Where a run's captures come from: a folder (split once; the same
/// training samples every epoch) or the simulator (a fresh set every epoch
/// and a fixed held-out set of its own seed). Every method trains from it.
pub struct Captures<'a> {
    pub held_out: HeldOutSet<'a>,
    /// A folder run's training samples and each sample's count.
    folder: Option<(&'a Dataset, Vec<usize>, Vec<u32>)>,
    /// A simulated run's stream, made a set ahead on a background thread.
    feed: Option<source::EpochFeed>,
    views: Views,
    max_count: usize,
    samples_per_epoch: usize,
}

impl<'a> Captures<'a> {
    /// From a folder (`set`, split by `run`'s seed and test share) or from
    /// `run.simulate`; exactly one of the two. Samples are `views` of
    /// views of `view_size`, counts `0..=max_count`.
    pub fn new(
        set: Option<&'a Dataset>,
        run: &RunOptions,
        views: Views,
        (max_count, view_size): (usize, u32),
        bar: &ProgressBar,
    ) -> anyhow::Result<Self> {
        let per = views.per_capture();
        let (held_out, folder, feed, samples_per_epoch) = match (set, run.simulate.as_ref()) {
            (Some(set), None) => {
                anyhow::ensure!(
                    set.size == view_size,
                    "the dataset was loaded at {} px, the options say {view_size}",
                    set.size
                );
                let labels = labels_of(set, max_count)?;
                let (train_idx, test_idx) = data::split(set.len(), run.test_share, run.seed);
                anyhow::ensure!(!train_idx.is_empty(), "no captures to train on");
                let samples = views.samples(&train_idx);
                let n = samples.len();
                let held =
                    HeldOutSet { set: std::borrow::Cow::Borrowed(set), captures: test_idx, labels: labels.clone() };
                (held, Some((set, samples, per_sample(&labels, per))), None, n)
            }
            (None, Some(sim)) => {
                anyhow::ensure!(sim.captures_per_epoch > 0, "--captures-per-epoch must be at least 1");
                bar.set_message("simulating the held-out set");
                let held = sim.held_out(view_size, max_count)?;
                let labels = labels_of(&held, max_count)?;
                let feed = source::EpochFeed::new(sim.clone(), view_size, max_count);
                let held =
                    HeldOutSet { captures: (0..held.len()).collect(), set: std::borrow::Cow::Owned(held), labels };
                (held, None, Some(feed), sim.captures_per_epoch * per)
            }
            (Some(_), Some(_)) => anyhow::bail!("train from a dataset folder or from the simulator, not both"),
            (None, None) => anyhow::bail!("no training captures: give a dataset folder or simulator options"),
        };
        Ok(Captures { held_out, folder, feed, views, max_count, samples_per_epoch })
    }

    /// Training samples an epoch holds.
    pub fn samples_per_epoch(&self) -> usize {
        self.samples_per_epoch
    }

    /// A folder run's [`Dataset::fingerprint`] (a simulated run's captures
    /// are fixed by its options).
    pub fn identity(&self) -> Option<String> {
        self.folder.as_ref().map(|(set, _, _)| set.fingerprint())
    }

    /// The captures of the run's `epoch`-th epoch (numbered over all its
    /// stages): the dataset, the samples to draw from and each sample's count.
    pub fn epoch(&mut self, epoch: usize) -> anyhow::Result<(std::borrow::Cow<'a, Dataset>, Vec<usize>, Vec<u32>)> {
        match (&self.folder, self.feed.as_mut()) {
            (Some((set, samples, labels)), _) => {
                Ok((std::borrow::Cow::Borrowed(*set), samples.clone(), labels.clone()))
            }
            (None, Some(feed)) => {
                let fresh = feed.take(epoch)?;
                let labels = per_sample(&labels_of(&fresh, self.max_count)?, self.views.per_capture());
                let samples = self.views.samples(&(0..fresh.len()).collect::<Vec<_>>());
                Ok((std::borrow::Cow::Owned(fresh), samples, labels))
            }
            (None, None) => unreachable!("Captures::new makes one of the two"),
        }
    }
}
