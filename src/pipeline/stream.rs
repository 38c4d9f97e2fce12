//! Streaming one shard: read and decode batches ahead on a reader thread, score them, cut the
//! stream into groups of complete trajectories (a trajectory that crosses a batch boundary waits
//! for the next round) and hand each group to a [`GroupSink`]. When writing, a writer thread
//! encodes the finished batches. The channels hold a few batches, so memory is bounded by the
//! batch size plus the longest trajectory, and the rows keep their order, so the output is the
//! same as one thread's.

use std::path::Path;
use std::sync::mpsc::sync_channel;

use arrow::array::RecordBatch;

use super::group::{Group, WriteSink};
use super::options::Summary;
use super::plan::{Plan, Worker};
use crate::audit::AuditPart;
use crate::error::Result;
use crate::io::decode::{BatchDecoder, DecodedBatch, open_checked};
use crate::io::reader::{Segmenter, Shard, ShardReader};
use crate::output::originals::{self, Originals};
use crate::output::{self, LayoutWriter};
use crate::randomness::KeyScope;

/// Record batches each stage of a shard's pipeline may run ahead of the next.
const PIPELINE_DEPTH: usize = 2;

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
    let context =
        ShardContext { name: &name, key_scope: KeyScope::of(segmenter.boundaries(), &name) };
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

/// The part file of a shard's originals record, beside its audit part.
pub fn originals_part(audit_part: &Path) -> std::path::PathBuf {
    audit_part.with_extension("originals")
}

/// Streams one shard into a new output file at `dest` (and its audit records into `audit_part`);
/// returns its counts and the finished, not yet committed, writer.
/// `budget_start`: the transitions of the shards before this one, where its share of the
/// trajectory-scope budget starts (see `pipeline::budget_starts`).
#[allow(clippy::too_many_arguments)]
pub fn write_shard(
    plan: &Plan,
    shard: &Shard,
    dest: &Path,
    audit_part: Option<&Path>,
    worker: &mut Worker,
    mask: Option<&[bool]>,
    budget_start: u64,
    progress: Progress,
) -> Result<(Summary, LayoutWriter)> {
    let opened = open(plan, shard)?;
    let actions = &plan.options.roles.actions;
    let writer = LayoutWriter::create(
        dest,
        &shard.path,
        opened.0.schema.clone(),
        &opened.0.metadata,
        actions,
    )?;
    // What restore needs to give this input back byte for byte, beside its audit records.
    if let Some(part) = audit_part {
        let name = shard.relative.to_string_lossy();
        if let Some(record) = Originals::of(
            &shard.path,
            &name,
            &opened.0.metadata,
            &output::leaves_of(&opened.0.metadata, actions),
        )? {
            originals::write_part(&record, &originals_part(part))?;
        }
    }
    let mut audit =
        audit_part.map(|p| AuditPart::create(p, plan.bundle.manifest.act_dim)).transpose()?;
    let (summary, mut writer) = std::thread::scope(|scope| {
        let (batches, received) = sync_channel::<RecordBatch>(PIPELINE_DEPTH);
        let encoder = scope.spawn(move || -> Result<LayoutWriter> {
            let mut writer = writer;
            for batch in received {
                writer.write(&batch)?;
            }
            Ok(writer)
        });
        let budget = std::cell::RefCell::new(crate::selection::BudgetCarry::starting_at(
            plan.options.budget,
            budget_start,
        ));
        let mut sink = WriteSink { plan, writer: &batches, audit: audit.as_mut(), mask, budget };
        let streamed = stream(plan, shard, opened, worker, &mut sink, progress);
        drop(batches);
        let written = encoder.join().expect("the writer thread panicked");
        // When writing fails the worker only sees a closed channel: the writer's error is the cause.
        match (streamed, written) {
            (Ok(summary), Ok(writer)) => Ok((summary, writer)),
            (_, Err(e)) | (Err(e), _) => Err(e),
        }
    })?;
    if let Some(a) = audit {
        a.close()?;
    }
    writer.add_metadata(output::PROVENANCE_KEY, plan.provenance.for_shard(shard, &summary));
    Ok((summary, writer))
}
