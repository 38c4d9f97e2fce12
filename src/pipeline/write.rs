//! Writing one shard: each group of complete trajectories goes through its stages (choose the
//! key actions, rewrite them, patch the action column, record the audit) in [`WriteSink`], and a
//! writer thread encodes the finished batches ([`write_shard`]).

use std::path::Path;
use std::sync::mpsc::{SyncSender, sync_channel};

use arrow::array::RecordBatch;

use super::options::Summary;
use super::plan::{Plan, Worker};
use super::stream::{self, Group, GroupSink, PIPELINE_DEPTH, Progress, ShardContext};
use crate::audit::{AuditPart, AuditRecord};
use crate::error::{Error, Result};
use crate::io::columns;
use crate::io::reader::Shard;
use crate::output::originals::{self, Originals};
use crate::output::{self, LayoutWriter};
use crate::randomness::{Purpose, TrajectoryRng, trajectory_id};
use crate::rewrite::{RewriteKind, Rewritten, Target};

/// Rewrites per model call: K candidates per row stay within a bounded buffer.
const REWRITE_CHUNK: usize = 4096;

/// A step chosen for rewriting.
struct Chosen {
    /// Row within the group.
    row: usize,
    /// Trajectory within the group, and the step within it.
    trajectory: usize,
    step: u64,
    /// The selector's ranking value (NaN when a dataset-scope mask chose it).
    rank: f64,
}

/// Selects, rewrites and writes each group (trajectory scope, and dataset scope's second pass).
pub struct WriteSink<'a> {
    pub plan: &'a Plan<'a>,
    pub writer: &'a SyncSender<RecordBatch>,
    pub audit: Option<&'a mut AuditPart>,
    /// Dataset scope: the rows of this shard chosen in the first pass.
    pub mask: Option<&'a [bool]>,
    /// Trajectory scope: the shard's budget, carried from trajectory to trajectory.
    pub budget: std::cell::RefCell<crate::selection::BudgetCarry>,
}

impl GroupSink for WriteSink<'_> {
    fn group(
        &mut self,
        group: Group,
        spans: &[(usize, usize)],
        shard: &ShardContext,
        worker: &mut Worker,
        summary: &mut Summary,
    ) -> Result<u64> {
        let chosen = self.choose(&group, spans, shard, worker)?;
        let rngs: Vec<TrajectoryRng> = spans
            .iter()
            .map(|&(start, _)| {
                TrajectoryRng::new(
                    self.plan.options.attack.seed,
                    Purpose::Rewrite,
                    shard.key_scope,
                    &group.keys[start],
                )
            })
            .collect();
        let ids: Vec<u64> = spans
            .iter()
            .map(|&(start, _)| trajectory_id(shard.key_scope, &group.keys[start]))
            .collect();
        // The chosen rows' states and original actions, gathered once for every model call below.
        let rows = chosen_rows(&group, &chosen, self.dims());
        let (rewritten, before) = self.rewrite(&group, &chosen, &rows, &rngs, &ids, worker)?;
        summary.rewritten += chosen.len() as u64;
        summary.score_before_sum += before.iter().map(|&s| s as f64).sum::<f64>();
        summary.score_after_sum += rewritten.scores.iter().map(|&s| s as f64).sum::<f64>();
        self.summarise_objective(&rows, &before, &rewritten, worker, summary)?;
        let originals = self.patch_and_send(&group, &chosen, &rewritten.actions)?;
        if let Some(audit) = self.audit.as_deref_mut() {
            audit.append(&audit_records(&group, shard, &chosen, &rewritten, &before, originals))?;
        }
        Ok(chosen.len() as u64)
    }
}

impl WriteSink<'_> {
    fn dims(&self) -> (usize, usize) {
        (self.plan.bundle.manifest.obs_dim, self.plan.bundle.manifest.act_dim)
    }

    /// Stage 1: the steps to rewrite, by the selector per trajectory or from the mask.
    fn choose(
        &self,
        group: &Group,
        spans: &[(usize, usize)],
        shard: &ShardContext,
        worker: &mut Worker,
    ) -> Result<Vec<Chosen>> {
        let mut chosen = Vec::new();
        group.for_each_trajectory(
            spans,
            shard,
            self.plan.options.attack.seed,
            self.dims(),
            |trajectory, start, view| {
                match self.mask {
                    Some(mask) => {
                        let base = group.first_row as usize + start;
                        chosen.extend((0..view.len).filter(|&step| mask[base + step]).map(
                            |step| Chosen {
                                row: start + step,
                                trajectory,
                                step: step as u64,
                                rank: f64::NAN,
                            },
                        ));
                    }
                    None => {
                        let picked = worker.selector.select(view, &mut self.budget.borrow_mut())?;
                        chosen.extend(picked.into_iter().map(|(step, rank)| Chosen {
                            row: start + step,
                            trajectory,
                            step: step as u64,
                            rank,
                        }));
                    }
                }
                Ok(())
            },
        )?;
        Ok(chosen)
    }

    /// Stage 2: the new actions and their scores, and the scores of the actions they replace
    /// (`rows`: the chosen rows' states and actions).
    fn rewrite(
        &self,
        group: &Group,
        chosen: &[Chosen],
        rows: &(Vec<f32>, Vec<f32>),
        rngs: &[TrajectoryRng],
        ids: &[u64],
        worker: &mut Worker,
    ) -> Result<(Rewritten, Vec<f32>)> {
        let (od, ad) = self.dims();
        let mut rewritten = Rewritten {
            actions: Vec::with_capacity(chosen.len() * ad),
            scores: Vec::with_capacity(chosen.len()),
            ..Default::default()
        };
        // A chunk without the optional figures makes them absent for the whole group.
        let (mut has_objective, mut has_log_prob) = (true, true);
        for chunk in chosen.chunks(REWRITE_CHUNK) {
            let targets: Vec<Target> = chunk
                .iter()
                .map(|c| Target {
                    obs: &group.obs[c.row * od..(c.row + 1) * od],
                    act: &group.act[c.row * ad..(c.row + 1) * ad],
                    rng: &rngs[c.trajectory],
                    step: c.step,
                    trajectory: ids[c.trajectory],
                })
                .collect();
            let part = worker.rewrite.rewrite(&mut worker.models, &targets)?;
            has_objective &= part.objective.len() == chunk.len();
            has_log_prob &= part.log_prob.len() == chunk.len();
            rewritten.actions.extend(part.actions);
            rewritten.scores.extend(part.scores);
            rewritten.objective.extend(part.objective);
            rewritten.log_prob.extend(part.log_prob);
        }
        if !has_objective {
            rewritten.objective.clear();
        }
        if !has_log_prob {
            rewritten.log_prob.clear();
        }
        let before = if group.scores.is_empty() || !worker.sequence_is_scorer() {
            worker.models.scorer.score(&rows.0, &rows.1)?
        } else {
            chosen.iter().map(|c| group.scores[c.row]).collect()
        };
        Ok((rewritten, before))
    }

    /// The run summary's figures (docs/attack.md): the objective before and after, and how many new
    /// actions fall under the plausibility threshold of the behaviour model. Figures the
    /// rewrite already computed (`before` scores, the kept candidates' objective and log_prob)
    /// are reused; only the rest runs the models.
    fn summarise_objective(
        &self,
        (obs, act): &(Vec<f32>, Vec<f32>),
        before_scores: &[f32],
        rewritten: &Rewritten,
        worker: &mut Worker,
        summary: &mut Summary,
    ) -> Result<()> {
        if matches!(self.plan.attack.rewrite, RewriteKind::Proposed { .. }) {
            let sum = |values: &[f32]| values.iter().map(|&v| v as f64).sum::<f64>();
            let (before, after) = if worker.rewrite.objective_is_score() {
                (sum(before_scores), sum(&rewritten.scores))
            } else {
                let before = sum(&worker.rewrite.objective(&mut worker.models, obs, act)?);
                let after = if rewritten.objective.is_empty() {
                    sum(&worker.rewrite.objective(&mut worker.models, obs, &rewritten.actions)?)
                } else {
                    sum(&rewritten.objective)
                };
                (before, after)
            };
            *summary.objective_before_sum.get_or_insert(0.0) += before;
            *summary.objective_after_sum.get_or_insert(0.0) += after;
        }
        if let (Some(behaviour), Some(threshold)) =
            (worker.models.behaviour.as_mut(), self.plan.plausibility_threshold())
        {
            let computed;
            let log_prob = if !rewritten.log_prob.is_empty() || obs.is_empty() {
                &rewritten.log_prob
            } else {
                computed = behaviour.log_prob(obs, &rewritten.actions)?;
                &computed
            };
            *summary.implausible.get_or_insert(0) +=
                log_prob.iter().filter(|&&l| l < threshold).count() as u64;
        }
        Ok(())
    }

    /// Stage 3: each batch with the chosen actions patched, sent to the writer thread. Returns
    /// the exact original actions when auditing (empty otherwise).
    fn patch_and_send(
        &self,
        group: &Group,
        chosen: &[Chosen],
        actions: &[f32],
    ) -> Result<Vec<Vec<f64>>> {
        let ad = self.dims().1;
        let column = &self.plan.options.roles.actions;
        let mut originals = Vec::with_capacity(if self.audit.is_some() { chosen.len() } else { 0 });
        let (mut offset, mut cursor) = (0usize, 0usize);
        for batch in &group.batches {
            let end = offset + batch.num_rows();
            let (mut rows, mut values) = (Vec::new(), Vec::new());
            while cursor < chosen.len() && chosen[cursor].row < end {
                rows.push(chosen[cursor].row - offset);
                values.extend(actions[cursor * ad..(cursor + 1) * ad].iter().map(|&v| v as f64));
                cursor += 1;
            }
            if self.audit.is_some() {
                let original = batch.column_by_name(column).expect("checked when opening");
                originals.extend(rows.iter().map(|&r| columns::exact_vector(original, r, ad)));
            }
            let patched = columns::with_patched_vectors(batch, column, &rows, &values)
                .map_err(|e| Error::arrow("rewriting actions", e))?;
            self.writer
                .send(patched)
                .map_err(|_| Error::Runtime("the output writer stopped".into()))?;
            offset = end;
        }
        Ok(originals)
    }
}

/// The states and original actions of the chosen rows, row-major.
fn chosen_rows(group: &Group, chosen: &[Chosen], (od, ad): (usize, usize)) -> (Vec<f32>, Vec<f32>) {
    let obs = chosen
        .iter()
        .flat_map(|c| group.obs[c.row * od..(c.row + 1) * od].iter().copied())
        .collect();
    let act = chosen
        .iter()
        .flat_map(|c| group.act[c.row * ad..(c.row + 1) * ad].iter().copied())
        .collect();
    (obs, act)
}

/// Stage 4: one audit record per rewritten action.
fn audit_records(
    group: &Group,
    shard: &ShardContext,
    chosen: &[Chosen],
    rewritten: &Rewritten,
    before: &[f32],
    originals: Vec<Vec<f64>>,
) -> Vec<AuditRecord> {
    let ad = rewritten.actions.len() / chosen.len().max(1);
    chosen
        .iter()
        .zip(originals)
        .enumerate()
        .map(|(i, (c, original))| AuditRecord {
            shard: shard.name.to_string(),
            row: group.first_row + c.row as u64,
            trajectory: group.keys[c.row].to_string(),
            step: c.step,
            score_before: before[i],
            score_after: rewritten.scores[i],
            rank: c.rank,
            original,
            new: rewritten.actions[i * ad..(i + 1) * ad].iter().map(|&v| v as f64).collect(),
        })
        .collect()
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
    let opened = stream::open(plan, shard)?;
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
        let streamed = stream::stream(plan, shard, opened, worker, &mut sink, progress);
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
