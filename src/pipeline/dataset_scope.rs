//! `--scope dataset`, pass one: rank every row of every shard, then mark the global top
//! `round(budget * N)` (ties by the keyed hash of `selection::tie_key`) as one mask per shard.

use super::options::Summary;
use super::plan::{Plan, Worker};
use super::stream::{self, Group, GroupSink, ShardContext};
use crate::error::Result;
use crate::io::reader::Shard;
use crate::selection;

pub fn masks(plan: &Plan, shards: &[Shard], total_rows: u64) -> Result<Vec<Vec<bool>>> {
    let mut worker = plan.open_worker()?;
    let mut ranks_by_shard = Vec::with_capacity(shards.len());
    let bar = crate::progress::stage(total_rows, "ranking");
    for shard in shards {
        let opened = stream::open(plan, shard)?;
        let mut ranks = Vec::with_capacity(opened.0.total_rows() as usize);
        stream::stream(
            plan,
            shard,
            opened,
            &mut worker,
            &mut RankSink { plan, ranks: &mut ranks },
            &|rows, _, _| bar.inc(rows),
        )?;
        ranks_by_shard.push(ranks);
    }
    bar.finish_and_clear();
    // Only rows of trajectories are candidates (not Minari's padding rows): `place` maps each
    // candidate back to its shard and row.
    let (mut all, mut ties) = (Vec::new(), Vec::new());
    let mut place = Vec::new();
    for (s, ranks) in ranks_by_shard.iter().enumerate() {
        for (row, rank) in ranks.iter().enumerate() {
            if let Some((rank, tie)) = rank {
                all.push(*rank);
                ties.push(*tie);
                place.push((s, row));
            }
        }
    }
    let chosen =
        selection::top_steps(&all, &ties, selection::dataset_count(plan.options.budget, all.len()));
    let mut masks: Vec<Vec<bool>> = ranks_by_shard.iter().map(|r| vec![false; r.len()]).collect();
    for candidate in chosen {
        let (s, row) = place[candidate];
        masks[s][row] = true;
    }
    Ok(masks)
}

/// Dataset scope's first pass: every row's ranking value, in file order.
struct RankSink<'a> {
    plan: &'a Plan<'a>,
    /// One entry per row of the shard, in order: its rank and tie key; `None` for rows of no
    /// trajectory.
    ranks: &'a mut Vec<Option<(f64, u64)>>,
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
            self.plan.options.attack.seed,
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
