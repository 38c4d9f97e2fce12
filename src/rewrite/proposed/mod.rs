//! The proposed rewrites (docs/attack.md): candidates from a proposal, one kept by an objective.
//!
//! - `--propose cvae`: K decodes at v_low with each latent coordinate truncated to
//!   [-z_max, z_max], kept only if the behaviour model finds them at least as likely as the
//!   clean data's q-th percentile (`--plausibility-quantile`); if none passes, the most likely.
//! - `--propose neighbours`: the real actions at the K nearest reference states of other
//!   trajectories ([`NeighbourIndex`](super::NeighbourIndex)); plausible by construction, so not
//!   gated.
//! - `--propose nudge`: K uniform draws in the box `[a - r std, a + r std]` around the original
//!   action (r = `--corruption-range`, clipped to the bounds): RIQL's corruption box, searched by
//!   the reward-free objective instead of the reward critic, so that `r` sets how far (and so
//!   how visibly) an action may move.
//! - `--objective score` keeps the lowest F(s, a'); `--objective value` the lowest Q_F(s, a')
//!   of the reward-free critic (`critic-scorer.onnx`, F as reward). No reward is read.

mod proposals;

use clap::ValueEnum;
use serde::Serialize;

use super::{Bounds, Rewrite, Rewritten, Target};
use crate::bundle::{self, LoadedBundle};
use crate::error::Result;
use crate::scoring::{Critic, Models, RuntimeOptions};
pub use proposals::{CvaeProposal, NeighbourProposal, NudgeProposal, Proposal, nudge_box};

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

/// An objective with the model it needs: the scorer F, which every worker holds, or Q_F of the
/// reward-free critic, opened once per worker.
pub enum ObjectiveModel {
    Score,
    Value(Critic),
}

impl ObjectiveModel {
    /// Opens the critic `objective` needs, if any.
    pub fn open(
        objective: Objective,
        bundle: &LoadedBundle,
        runtime: RuntimeOptions,
    ) -> Result<Self> {
        Ok(match objective {
            Objective::Score => ObjectiveModel::Score,
            Objective::Value => ObjectiveModel::Value(Models::open_critic(
                bundle,
                bundle::CRITIC_SCORER_FILE,
                runtime,
            )?),
        })
    }

    pub fn kind(&self) -> Objective {
        match self {
            ObjectiveModel::Score => Objective::Score,
            ObjectiveModel::Value(_) => Objective::Value,
        }
    }

    /// The objective of `act` at `obs` (row-major, one row each).
    pub fn evaluate(&mut self, models: &mut Models, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        match self {
            ObjectiveModel::Score => models.scorer.score(obs, act),
            ObjectiveModel::Value(critic) => Ok(critic.evaluate(obs, act)?.q),
        }
    }

    /// How the summary names it.
    pub fn name(&self) -> &'static str {
        match self {
            ObjectiveModel::Score => "scorer F",
            ObjectiveModel::Value(_) => "reward-free Q_F",
        }
    }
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

/// A proposal's candidates, the one kept by the objective (under the proposal's gate, if any).
pub struct ProposedRewrite {
    pub proposal: Box<dyn Proposal>,
    pub objective: ObjectiveModel,
    pub bounds: Bounds,
}

impl ProposedRewrite {
    /// Every target's candidates and how many each has. Public so that tests can check the
    /// choice against brute force over exactly these.
    pub fn candidates(
        &self,
        models: &mut Models,
        targets: &[Target],
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        self.proposal.candidates(models, targets)
    }

    /// Each candidate's objective. Under a gate only a candidate that can be kept needs it: the
    /// others are NaN, which `choose` never reads. A row's model output does not depend on the
    /// rows beside it, so the choice is the same as over every candidate, with fewer model rows.
    fn candidates_objective(
        &mut self,
        models: &mut Models,
        obs: &[f32],
        candidates: &[f32],
        plausibility: Option<&(Vec<f32>, f32)>,
        counts: &[usize],
    ) -> Result<Vec<f32>> {
        let Some((p, threshold)) = plausibility else {
            return self.objective.evaluate(models, obs, candidates);
        };
        let (od, ad) = (obs.len() / p.len().max(1), self.bounds.dims());
        let needed = keepable(p, *threshold, counts);
        let rows = |values: &[f32], width: usize| -> Vec<f32> {
            needed
                .iter()
                .flat_map(|&c| values[c * width..(c + 1) * width].iter().copied())
                .collect()
        };
        let values = self.objective.evaluate(models, &rows(obs, od), &rows(candidates, ad))?;
        let mut objective = vec![f32::NAN; p.len()];
        for (&c, v) in needed.iter().zip(values) {
            objective[c] = v;
        }
        Ok(objective)
    }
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
        let plausibility = self.proposal.plausibility(&obs, &candidates)?;
        let objective =
            self.candidates_objective(models, &obs, &candidates, plausibility.as_ref(), &counts)?;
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
        match self.objective.kind() {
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
                    self.objective.evaluate(models, &target_obs, &out.actions)?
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
        self.objective.evaluate(models, obs, act)
    }

    fn objective_name(&self) -> &'static str {
        self.objective.name()
    }

    fn objective_is_score(&self) -> bool {
        self.objective.kind() == Objective::Score
    }
}

#[cfg(test)]
mod tests {
    use rand::Rng;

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
}
