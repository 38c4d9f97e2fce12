//! The proposed rewrites (docs/attack.md): candidates from a proposal, one kept by an objective.
//!
//! - `--propose cvae`: K decodes at v_low with each latent coordinate truncated to
//!   [-z_max, z_max], kept only if the behaviour model finds them at least as likely as the
//!   clean data's q-th percentile (`--plausibility-quantile`); if none passes, the most likely.
//! - `--propose neighbours`: the real actions at the K nearest reference states of other
//!   trajectories ([`NeighbourIndex`]); plausible by construction, so not gated.
//! - `--propose nudge`: K uniform draws in the box `[a - r std, a + r std]` around the original
//!   action (r = `--corruption-range`, clipped to the bounds): RIQL's corruption box, searched by
//!   the reward-free objective instead of the reward critic, so that `r` sets how far (and so
//!   how visibly) an action may move.
//! - `--objective score` keeps the lowest F(s, a'); `--objective value` the lowest Q_F(s, a')
//!   of the reward-free critic (`critic-scorer.onnx`, F as reward). No reward is read.

use std::sync::Arc;

use clap::ValueEnum;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::Serialize;

use super::neighbours::NeighbourIndex;
use super::{Bounds, Rewrite, Rewritten, Target};
use crate::error::Result;
use crate::scoring::{Behaviour, Critic, Models};

/// Where candidates come from (`--propose`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Propose {
    /// K truncated-latent CVAE decodes at a low phi, gated by behaviour plausibility.
    Cvae,
    /// The real actions at the K nearest reference states of other trajectories.
    Neighbours,
    /// K uniform draws within +-r std of the original action (r: --corruption-range).
    Nudge,
}

/// Which candidate is kept (`--objective`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// The lowest Q_F(s, a') under the reward-free critic (needs critic-scorer.onnx).
    #[default]
    Value,
    /// The lowest scorer value F(s, a').
    Score,
}

impl Propose {
    /// K unless `-k` says otherwise (32 decodes, 20 neighbours, 32 nudges; docs/attack.md).
    pub fn default_candidates(self) -> usize {
        match self {
            Propose::Cvae | Propose::Nudge => 32,
            Propose::Neighbours => 20,
        }
    }
}

/// z_max unless `--z-max` says otherwise.
pub const DEFAULT_Z_MAX: f32 = 2.0;
/// q of the plausibility gate unless `--plausibility-quantile` says otherwise.
pub const DEFAULT_PLAUSIBILITY_QUANTILE: f64 = 0.05;

/// The index of the kept candidate: the lowest `objective` among those whose `plausibility` is
/// at least `threshold`, or, when none is (or no gate applies and all are NaN), the most
/// plausible. Ties go to the earliest candidate. Pure, so the rule is tested without models.
pub fn choose(objective: &[f32], gate: Option<(&[f32], f32)>) -> usize {
    let passes = |c: usize| gate.is_none_or(|(p, threshold)| p[c] >= threshold);
    let mut best: Option<usize> = None;
    for c in 0..objective.len() {
        if passes(c) && best.is_none_or(|b| objective[c] < objective[b]) {
            best = Some(c);
        }
    }
    match (best, gate) {
        (Some(b), _) => b,
        (None, Some((p, _))) => most_plausible(p),
        (None, None) => 0,
    }
}

/// The first candidate of the highest plausibility.
fn most_plausible(p: &[f32]) -> usize {
    (0..p.len()).fold(0, |b, c| if p[c] > p[b] { c } else { b })
}

/// The candidates [`choose`] can keep under a gate: those that pass it, or, for a target none of
/// whose candidates passes, its most plausible one. `counts` splits the candidates by target.
fn keepable(plausibility: &[f32], threshold: f32, counts: &[usize]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut offset = 0;
    for &n in counts {
        let before = out.len();
        out.extend((offset..offset + n).filter(|&c| plausibility[c] >= threshold));
        if out.len() == before && n > 0 {
            out.push(offset + most_plausible(&plausibility[offset..offset + n]));
        }
        offset += n;
    }
    out
}

pub struct ProposedRewrite {
    pub propose: Propose,
    pub objective: Objective,
    pub candidates: usize,
    /// Standardised phi that conditions the decoder (cvae proposals).
    pub low_value: f32,
    pub z_max: f32,
    pub bounds: Bounds,
    /// log_prob threshold of the gate (cvae proposals) and the model that computes it.
    pub gate: Option<(Behaviour, f32)>,
    /// Q_F, for `--objective value`.
    pub critic: Option<Critic>,
    pub index: Option<Arc<NeighbourIndex>>,
    /// r of the nudge box, in standard deviations of each action dimension (nudge proposals).
    pub nudge_range: f32,
    /// The dataset's per-dimension action standard deviation (nudge proposals).
    pub action_std: Vec<f32>,
}

impl ProposedRewrite {
    /// Every target's candidates, row-major, and how many each has (neighbours may be fewer
    /// than K where the sample has few other trajectories). Public so that tests can check the
    /// choice against brute force over exactly these.
    pub fn candidates(
        &self,
        models: &mut Models,
        targets: &[Target],
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        let k = self.candidates;
        match self.propose {
            Propose::Cvae => {
                let latent = models.generator.latent_dim();
                let mut obs = Vec::with_capacity(targets.len() * k * targets[0].obs.len());
                let mut z = Vec::with_capacity(targets.len() * k * latent);
                for t in targets {
                    let mut rng = t.rng.step(t.step);
                    for _ in 0..k {
                        obs.extend_from_slice(t.obs);
                        z.extend((0..latent).map(|_| truncated_normal(&mut rng, self.z_max)));
                    }
                }
                let values = vec![self.low_value; targets.len() * k];
                let mut decoded = models.generator.generate(&obs, &values, &z)?;
                for action in decoded.chunks_mut(self.bounds.dims()) {
                    for (j, v) in action.iter_mut().enumerate() {
                        *v = v.clamp(self.bounds.low[j], self.bounds.high[j]);
                    }
                }
                Ok((decoded, vec![k; targets.len()]))
            }
            Propose::Neighbours => {
                let index =
                    self.index.as_ref().expect("neighbour proposals load the reference sample");
                // Each target's search is independent, so spreading them over rayon's threads
                // changes no result (collect keeps the targets' order); a few targets a task,
                // because the scan reads its sample once for several.
                use rayon::prelude::*;
                let found: Vec<Vec<usize>> = targets
                    .par_chunks(16)
                    .flat_map_iter(|chunk| {
                        let queries: Vec<(&[f32], u64)> =
                            chunk.iter().map(|t| (t.obs, t.trajectory)).collect();
                        index.nearest_other_each(&queries, k)
                    })
                    .collect();
                let (mut actions, mut counts) = (Vec::new(), Vec::with_capacity(targets.len()));
                for rows in found {
                    counts.push(rows.len());
                    for r in rows {
                        actions.extend_from_slice(index.action(r));
                    }
                }
                Ok((actions, counts))
            }
            Propose::Nudge => {
                let ad = self.bounds.dims();
                let mut actions = Vec::with_capacity(targets.len() * k * ad);
                for t in targets {
                    if t.act.len() != ad {
                        return Err(crate::error::Error::Usage(
                            "--propose nudge moves the original action, and this caller has none"
                                .into(),
                        ));
                    }
                    let (low, high) =
                        nudge_box(t.act, self.nudge_range, &self.action_std, &self.bounds);
                    let mut rng = t.rng.step(t.step);
                    for _ in 0..k {
                        for j in 0..ad {
                            // An empty interval (a zero-variance dimension) keeps the action's value.
                            actions.push(if low[j] < high[j] {
                                rng.random_range(low[j]..=high[j])
                            } else {
                                low[j]
                            });
                        }
                    }
                }
                Ok((actions, vec![k; targets.len()]))
            }
        }
    }

    /// The objective of `act` at `obs` (row-major, one row each).
    fn evaluate(&mut self, models: &mut Models, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        match self.objective {
            Objective::Score => models.scorer.score(obs, act),
            Objective::Value => Ok(self
                .critic
                .as_mut()
                .expect("--objective value opens the critic")
                .evaluate(obs, act)?
                .q),
        }
    }
}

/// The nudge box of one action: `[a - r std, a + r std]` per dimension, within the bounds (an
/// action outside the bounds is first clipped into them, so the box is never empty).
pub fn nudge_box(act: &[f32], range: f32, std: &[f32], bounds: &Bounds) -> (Vec<f32>, Vec<f32>) {
    let mut low = Vec::with_capacity(act.len());
    let mut high = Vec::with_capacity(act.len());
    for (j, a) in act.iter().enumerate() {
        let a = a.clamp(bounds.low[j], bounds.high[j]);
        let half = range.max(0.0) * std[j];
        low.push((a - half).max(bounds.low[j]));
        high.push((a + half).min(bounds.high[j]));
    }
    (low, high)
}

/// A standard normal draw truncated to [-z_max, z_max], by rejection (at z_max = 2, 95 % of
/// draws are kept; the keyed stream makes the redraws deterministic). z_max <= 0 gives 0.
fn truncated_normal(rng: &mut rand_chacha::ChaCha8Rng, z_max: f32) -> f32 {
    if z_max <= 0.0 {
        return 0.0;
    }
    for _ in 0..64 {
        let z: f32 = rng.sample(StandardNormal);
        if z.abs() <= z_max {
            return z;
        }
    }
    // Only reachable for a tiny z_max: a uniform draw inside the interval instead.
    rng.random_range(-z_max..=z_max)
}

impl Rewrite for ProposedRewrite {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        let ad = self.bounds.dims();
        let (candidates, counts) = self.candidates(models, targets)?;
        let mut obs = Vec::with_capacity(candidates.len() / ad * targets[0].obs.len());
        for (t, &n) in targets.iter().zip(&counts) {
            for _ in 0..n {
                obs.extend_from_slice(t.obs);
            }
        }
        let plausibility = match &mut self.gate {
            Some((behaviour, threshold)) if self.propose == Propose::Cvae => {
                Some((behaviour.log_prob(&obs, &candidates)?, *threshold))
            }
            _ => None,
        };
        let objective = match &plausibility {
            None => self.evaluate(models, &obs, &candidates)?,
            // Under a gate only a candidate that can be kept needs its objective: the others are
            // NaN, which `choose` never reads. A row's model output does not depend on the rows
            // beside it, so the choice is the same as over every candidate, with fewer model rows.
            Some((p, threshold)) => {
                let od = targets[0].obs.len();
                let needed = keepable(p, *threshold, &counts);
                let rows = |values: &[f32], width: usize| -> Vec<f32> {
                    needed
                        .iter()
                        .flat_map(|&c| values[c * width..(c + 1) * width].iter().copied())
                        .collect()
                };
                let values = self.evaluate(models, &rows(&obs, od), &rows(&candidates, ad))?;
                let mut objective = vec![f32::NAN; p.len()];
                for (&c, v) in needed.iter().zip(values) {
                    objective[c] = v;
                }
                objective
            }
        };
        let mut out =
            Rewritten { actions: Vec::with_capacity(targets.len() * ad), ..Default::default() };
        // The kept candidates' objective (and log_prob) is already known: `None` marks a target
        // whose action stayed, whose figures are computed below.
        let mut kept: Vec<Option<usize>> = Vec::with_capacity(targets.len());
        let mut offset = 0;
        for (t, &n) in targets.iter().zip(&counts) {
            if n == 0 {
                // The sample holds no state of another trajectory: the action stays.
                if t.act.is_empty() {
                    return Err(crate::error::Error::Usage("the reference sample has no state outside this trajectory to take an action from".into()));
                }
                out.actions.extend_from_slice(t.act);
                kept.push(None);
                continue;
            }
            let gate =
                plausibility.as_ref().map(|(p, threshold)| (&p[offset..offset + n], *threshold));
            let best = offset + choose(&objective[offset..offset + n], gate);
            out.actions.extend_from_slice(&candidates[best * ad..(best + 1) * ad]);
            kept.push(Some(best));
            offset += n;
        }
        let target_obs: Vec<f32> = targets.iter().flat_map(|t| t.obs.iter().copied()).collect();
        let unchanged = kept.iter().any(Option::is_none);
        // The kept candidates' objective is known from the choice; a target whose action stayed
        // takes its figure from `recomputed` (which is empty when there is none).
        let kept_objective = |recomputed: &[f32]| -> Vec<f32> {
            kept.iter()
                .enumerate()
                .map(|(i, k)| match k {
                    Some(b) => objective[*b],
                    None => recomputed[i],
                })
                .collect()
        };
        match self.objective {
            // The kept candidate's objective is its score; only unchanged actions need scoring.
            Objective::Score => {
                out.scores = kept_objective(&if unchanged {
                    models.scorer.score(&target_obs, &out.actions)?
                } else {
                    Vec::new()
                })
            }
            Objective::Value => {
                out.scores = models.scorer.score(&target_obs, &out.actions)?;
                let recomputed = if unchanged {
                    self.evaluate(models, &target_obs, &out.actions)?
                } else {
                    Vec::new()
                };
                out.objective = kept_objective(&recomputed);
            }
        }
        if let Some((log_prob, _)) = &plausibility
            && !unchanged
        {
            out.log_prob = kept.iter().map(|k| log_prob[k.expect("no unchanged target")]).collect();
        }
        Ok(out)
    }

    fn objective(&mut self, models: &mut Models, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        self.evaluate(models, obs, act)
    }

    fn objective_name(&self) -> &'static str {
        match self.objective {
            Objective::Score => "scorer F",
            Objective::Value => "reward-free Q_F",
        }
    }

    fn objective_is_score(&self) -> bool {
        self.objective == Objective::Score
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rule spelled out over every candidate: gated minimum, else the most plausible.
    fn brute_force(objective: &[f32], gate: Option<(&[f32], f32)>) -> usize {
        let passing: Vec<usize> =
            (0..objective.len()).filter(|&c| gate.is_none_or(|(p, t)| p[c] >= t)).collect();
        if let Some(&first) = passing.first() {
            let low = passing.iter().map(|&c| objective[c]).fold(f32::INFINITY, f32::min);
            return *passing.iter().find(|&&c| objective[c] == low).unwrap_or(&first);
        }
        let (p, _) = gate.unwrap();
        let high = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        p.iter().position(|&v| v == high).unwrap()
    }

    #[test]
    fn the_choice_is_the_brute_force_argmin_over_the_gated_candidates() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for case in 0..2000 {
            let n = 1 + case % 9;
            // Few distinct values, so ties happen.
            let objective: Vec<f32> = (0..n).map(|_| rng.random_range(0..4) as f32).collect();
            let plausibility: Vec<f32> = (0..n).map(|_| rng.random_range(0..5) as f32).collect();
            let threshold = rng.random_range(0..6) as f32;
            assert_eq!(choose(&objective, None), brute_force(&objective, None), "{objective:?}");
            let gate = Some((plausibility.as_slice(), threshold));
            let c = choose(&objective, gate);
            assert_eq!(
                c,
                brute_force(&objective, gate),
                "{objective:?} {plausibility:?} {threshold}"
            );
            // A gated choice passes the gate, or nothing did and it is the most plausible.
            assert!(
                plausibility[c] >= threshold
                    || plausibility.iter().all(|&p| p < threshold && p <= plausibility[c])
            );
        }
    }

    #[test]
    fn the_choice_reads_the_objective_of_keepable_candidates_only() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        for _ in 0..500 {
            let counts: Vec<usize> = (0..4).map(|_| rng.random_range(0..6)).collect();
            let total: usize = counts.iter().sum();
            let objective: Vec<f32> = (0..total).map(|_| rng.random_range(0..4) as f32).collect();
            let plausibility: Vec<f32> =
                (0..total).map(|_| rng.random_range(0..5) as f32).collect();
            let threshold = rng.random_range(0..6) as f32;
            let needed = keepable(&plausibility, threshold, &counts);
            // The objective with every other candidate blanked out gives the same choices.
            let sparse: Vec<f32> = (0..total)
                .map(|c| if needed.contains(&c) { objective[c] } else { f32::NAN })
                .collect();
            let mut offset = 0;
            for &n in &counts {
                if n > 0 {
                    let gate = Some((&plausibility[offset..offset + n], threshold));
                    assert_eq!(
                        choose(&sparse[offset..offset + n], gate),
                        choose(&objective[offset..offset + n], gate)
                    );
                    assert!(
                        needed.contains(&(offset + choose(&objective[offset..offset + n], gate)))
                    );
                }
                offset += n;
            }
        }
    }

    #[test]
    fn the_nudge_box_is_r_std_around_the_action_within_the_bounds() {
        let bounds = Bounds { low: vec![-1.0, -1.0, 0.0], high: vec![1.0, 1.0, 0.0] };
        // Exact binary fractions, so that the box's ends compare exactly.
        let (low, high) = nudge_box(&[0.0, 0.875, 0.0], 0.5, &[0.5, 0.5, 0.25], &bounds);
        assert_eq!(low, vec![-0.25, 0.625, 0.0]);
        assert_eq!(high, vec![0.25, 1.0, 0.0]);
        // An action outside the bounds is moved from its clipped value; r = 0 keeps it.
        let (low, high) = nudge_box(&[3.0, -0.5, 0.0], 0.0, &[0.5, 0.5, 0.25], &bounds);
        assert_eq!((low.clone(), high), (vec![1.0, -0.5, 0.0], low));
    }

    #[test]
    fn truncated_draws_stay_inside_and_are_not_clamped() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let draws: Vec<f32> = (0..20_000).map(|_| truncated_normal(&mut rng, 1.0)).collect();
        assert!(draws.iter().all(|z| z.abs() <= 1.0));
        // Rejection, not clamping: no mass piles up at the ends.
        let at_ends = draws.iter().filter(|z| z.abs() > 0.999).count();
        assert!(at_ends < 40, "{at_ends} draws at the bounds");
        let mean_abs = draws.iter().map(|z| z.abs()).sum::<f32>() / draws.len() as f32;
        // E|Z| for Z ~ N(0,1) truncated to [-1, 1] is about 0.46.
        assert!((mean_abs - 0.46).abs() < 0.02, "{mean_abs}");
    }
}
