//! Streaming one shard: read and decode batches ahead on a reader thread, score them, cut the
//! stream into groups of complete trajectories (a trajectory that crosses a batch boundary waits
//! for the next round) and hand each [`Group`] to a [`GroupSink`] (`write::WriteSink` when
//! writing, dataset scope's ranking pass otherwise). The channels hold a few batches, so memory
//! is bounded by the batch size plus the longest trajectory, and the rows keep their order, so
//! the output is the same as one thread's.

use std::sync::mpsc::sync_channel;

use arrow::array::RecordBatch;

use super::options::Summary;
use super::plan::{Plan, Worker};
use crate::error::Result;
use crate::io::decode::{BatchDecoder, DecodedBatch, open_checked};
use crate::io::reader::{Segmenter, Segments, Shard, ShardReader};
use crate::randomness::{KeyScope, Purpose, TrajectoryRng};
use crate::selection::TrajectoryView;
use crate::trajectory_key::TrajectoryKey;

/// Record batches each stage of a shard's pipeline may run ahead of the next.
pub(super) const PIPELINE_DEPTH: usize = 2;

/// Progress of a shard, group by group: rows, trajectories and rewritten actions.
pub type Progress<'a> = &'a (dyn Fn(u64, u64, u64) + Sync);

/// The shard a group comes from, as its sink needs it.
pub struct ShardContext<'a> {
    /// The shard's path relative to IN (the audit's `shard`).
    pub name: &'a str,
    /// What keys its trajectories' randomness.
    pub key_scope: KeyScope<'a>,
}

/// What becomes of each group of complete trajectories (in the manner of ripgrep's `Sink`):
/// selected, rewritten and written, or ranked for dataset scope's second pass.
pub trait GroupSink {
    /// Handles one group, whose trajectories are `spans` (`(first row, length)` each), adding
    /// what it rewrote to `summary`; returns the rows rewritten.
    fn group(
        &mut self,
        group: Group,
        spans: &[(usize, usize)],
        shard: &ShardContext,
        worker: &mut Worker,
        summary: &mut Summary,
    ) -> Result<u64>;
}

/// Rows in file order with their decoded vectors: the stream's pending rows, and each group of
/// complete trajectories cut off their front.
#[derive(Default)]
pub struct Group {
    pub(super) batches: Vec<RecordBatch>,
    pub(super) first_row: u64,
    pub(super) obs: Vec<f32>,
    pub(super) act: Vec<f32>,
    /// The ranked sequence x_t (the scorer's F, or `--score advantage`'s A_F; empty when the
    /// selector does not need it).
    pub(super) scores: Vec<f32>,
    pub(super) keys: Vec<TrajectoryKey>,
    pub(super) starts: Vec<bool>,
    /// Rows of no trajectory (Minari's final observations): written as they are.
    pub(super) padding: Vec<bool>,
}

impl Group {
    pub fn rows(&self) -> usize {
        self.keys.len()
    }

    pub fn push(&mut self, batch: DecodedBatch, scores: Vec<f32>) {
        if self.rows() == 0 {
            self.first_row = batch.first_row;
        }
        self.scores.extend(scores);
        self.obs.extend(batch.obs);
        self.act.extend(batch.act);
        self.keys.extend(batch.segments.keys);
        self.starts.extend(batch.segments.starts);
        self.padding.extend(batch.segments.padding);
        self.batches.push(batch.batch);
    }

    /// The row where the last trajectory starts (0 if none): every row before it is complete.
    pub fn last_start(&self) -> usize {
        self.starts.iter().rposition(|&s| s).unwrap_or(0)
    }

    /// Splits off the first `n` rows.
    pub fn take_front(&mut self, n: usize) -> Group {
        let mut front = Group { first_row: self.first_row, ..Default::default() };
        let mut remaining = n;
        let mut rest = Vec::new();
        for batch in self.batches.drain(..) {
            if remaining == 0 {
                rest.push(batch);
            } else if batch.num_rows() <= remaining {
                remaining -= batch.num_rows();
                front.batches.push(batch);
            } else {
                front.batches.push(batch.slice(0, remaining));
                rest.push(batch.slice(remaining, batch.num_rows() - remaining));
                remaining = 0;
            }
        }
        self.batches = rest;
        let od = self.obs.len() / self.rows().max(1);
        let ad = self.act.len() / self.rows().max(1);
        front.obs = self.obs.drain(..n * od).collect();
        front.act = self.act.drain(..n * ad).collect();
        if !self.scores.is_empty() {
            front.scores = self.scores.drain(..n).collect();
        }
        front.keys = self.keys.drain(..n).collect();
        front.starts = self.starts.drain(..n).collect();
        front.padding = self.padding.drain(..n).collect();
        self.first_row += n as u64;
        front
    }

    /// `(start, len)` of each trajectory in these rows (padding rows are in none).
    pub fn trajectories(&self) -> Vec<(usize, usize)> {
        Segments::spans(&self.starts, &self.padding)
    }

    /// Rows that belong to no trajectory.
    pub fn padding_rows(&self) -> u64 {
        self.padding.iter().filter(|&&p| p).count() as u64
    }

    /// Calls `visit` with each trajectory's index, first row and the view its selector sees;
    /// `spans` are [`Group::trajectories`].
    pub fn for_each_trajectory(
        &self,
        spans: &[(usize, usize)],
        shard: &ShardContext,
        seed: u64,
        dims: (usize, usize),
        mut visit: impl FnMut(usize, usize, &TrajectoryView) -> Result<()>,
    ) -> Result<()> {
        let (od, ad) = dims;
        for (t, &(start, len)) in spans.iter().enumerate() {
            let key = &self.keys[start];
            let rng = TrajectoryRng::new(seed, Purpose::RandomSelection, shard.key_scope, key);
            let view = TrajectoryView {
                key,
                obs: &self.obs[start * od..(start + len) * od],
                act: &self.act[start * ad..(start + len) * ad],
                scores: if self.scores.is_empty() { &[] } else { &self.scores[start..start + len] },
                len,
                rng: &rng,
            };
            visit(t, start, &view)?;
        }
        Ok(())
    }
}

/// Opens a shard for streaming, with the checks of [`open_checked`].
pub fn open(plan: &Plan, shard: &Shard) -> Result<(ShardReader, Segmenter)> {
    open_checked(&shard.path, &plan.options.roles, plan.options.batch_size)
}

/// Streams one shard through `sink` and returns its counts.
pub fn stream(
    plan: &Plan,
    shard: &Shard,
    (mut reader, segmenter): (ShardReader, Segmenter),
    worker: &mut Worker,
    sink: &mut dyn GroupSink,
    progress: Progress,
) -> Result<Summary> {
    let manifest = &plan.bundle.manifest;
    let name = shard.relative.to_string_lossy().into_owned();
    let context = ShardContext { name: &name, key_scope: segmenter.boundaries().key_scope(&name) };
    let needs_scores = worker.selector.needs_scores();
    let mut decoder = BatchDecoder {
        path: &shard.path,
        roles: &plan.options.roles,
        obs_dim: manifest.obs_dim,
        act_dim: manifest.act_dim,
        segmenter,
    };
    std::thread::scope(|scope| {
        let (decoded_tx, decoded) = sync_channel::<Result<DecodedBatch>>(PIPELINE_DEPTH);
        // The reader thread: read, decode and segment ahead of the models. It stops at the end of
        // the file, after sending an error, or when the worker hangs up.
        scope.spawn(move || {
            loop {
                let next = reader.next_batch().and_then(|next| {
                    next.map(|(batch, first_row)| decoder.decode(batch, first_row)).transpose()
                });
                let stop = !matches!(next, Ok(Some(_)));
                if let Some(item) = next.transpose()
                    && decoded_tx.send(item).is_err()
                {
                    return;
                }
                if stop {
                    return;
                }
            }
        });
        let mut pending = Group::default();
        let mut summary = Summary { shards: 1, ..Default::default() };
        loop {
            // A closed channel is the end of the file: errors arrive as items.
            let next = decoded.recv().ok().transpose()?;
            crate::interrupt::check(&plan.options.output)?;
            let at_end = next.is_none();
            if let Some(batch) = next {
                let scores = if needs_scores {
                    worker.sequence(&batch.obs, &batch.act)?
                } else {
                    Vec::new()
                };
                pending.push(batch, scores);
            }
            // Rows before the last trajectory start are complete (at the end, all rows are).
            let cut = if at_end { pending.rows() } else { pending.last_start() };
            if cut > 0 {
                let group = pending.take_front(cut);
                let spans = group.trajectories();
                summary.rows += cut as u64;
                summary.trajectories += spans.len() as u64;
                summary.padding_rows += group.padding_rows();
                let rewritten = sink.group(group, &spans, &context, worker, &mut summary)?;
                progress(cut as u64, spans.len() as u64, rewritten);
            }
            if at_end {
                return Ok(summary);
            }
        }
    })
}
