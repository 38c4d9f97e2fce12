//! One group of complete trajectories and the stages it goes through when written: choose the
//! key actions, rewrite them, patch the action column, record the audit.

use std::sync::mpsc::SyncSender;

use arrow::array::RecordBatch;

use super::options::Summary;
use super::plan::{Plan, Worker};
use super::stream::{GroupSink, ShardContext};
use crate::audit::{AuditPart, AuditRecord};
use crate::error::{Error, Result};
use crate::io::columns::{self, TrajectoryKey};
use crate::io::decode::DecodedBatch;
use crate::io::reader::Segments;
use crate::randomness::{Purpose, TrajectoryRng, trajectory_id};
use crate::rewrite::{RewriteKind, Rewritten, Target};
use crate::selection::TrajectoryView;

/// Rewrites per model call: K candidates per row stay within a bounded buffer.
const REWRITE_CHUNK: usize = 4096;

/// Rows in file order with their decoded vectors: the stream's pending rows, and each group of
/// complete trajectories cut off their front.
#[derive(Default)]
pub struct Group {
    batches: Vec<RecordBatch>,
    first_row: u64,
    obs: Vec<f32>,
    act: Vec<f32>,
    /// The ranked sequence x_t (the scorer's F, or `--score advantage`'s A_F; empty when the
    /// selector does not need it).
    scores: Vec<f32>,
    keys: Vec<TrajectoryKey>,
    starts: Vec<bool>,
    /// Rows of no trajectory (Minari's final observations): written as they are.
    padding: Vec<bool>,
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
                    self.plan.options.seed,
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
            self.plan.options.seed,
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
                        let count = self.budget.borrow_mut().next(view.len);
                        let picked =
                            worker.selector.select(view, self.plan.options.budget, count)?;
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

/// Dataset scope's first pass: every row's ranking value, in file order.
pub struct RankSink<'a> {
    pub plan: &'a Plan<'a>,
    /// One entry per row of the shard, in order: its rank and tie key; `None` for rows of no
    /// trajectory.
    pub ranks: &'a mut Vec<Option<(f64, u64)>>,
}

impl GroupSink for RankSink<'_> {
    fn group(
        &mut self,
        group: Group,
        spans: &[(usize, usize)],
        shard: &ShardContext,
        worker: &mut Worker,
        _summary: &mut Summary,
    ) -> Result<u64> {
        let manifest = &self.plan.bundle.manifest;
        let mut next = 0;
        group.for_each_trajectory(
            spans,
            shard,
            self.plan.options.seed,
            (manifest.obs_dim, manifest.act_dim),
            |_, start, view| {
                self.ranks.extend(std::iter::repeat_n(None, start - next));
                let ties = crate::selection::tie_keys(view);
                self.ranks.extend(worker.selector.rank(view)?.into_iter().zip(ties).map(Some));
                next = start + view.len;
                Ok(())
            },
        )?;
        self.ranks.extend(std::iter::repeat_n(None, group.rows() - next));
        Ok(0)
    }
}
