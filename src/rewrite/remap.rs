//! `--rewrite remap`: one smooth remap a' = clip(a + delta) for every rewritten action.
//!
//! The other rewrites choose each action on its own, so the rewritten rows disagree with each
//! other as much as with the clean ones. The remap adds the *same* offset delta to every
//! rewritten action, so that with `--selector region` the region's poisoned behaviour is
//! consistent: a detector fitted on the poisoned file sees one shifted policy there, not many
//! scattered outliers. The offset is fitted once per run on the bundle's reference sample (the
//! region's reference rows, or the whole sample under another selector):
//! - candidates are unit directions u in action space, each dimension scaled by the data's action
//!   standard deviation and by r (`--corruption-range`): delta = r * std * u ([`directions`]);
//! - each candidate's mean objective over those rows is computed (Q_F of the reward-free critic,
//!   or the scorer F with `--objective score`), and where the bundle has a behaviour model the
//!   median log_prob of the remapped actions;
//! - the kept offset is the lowest objective among those whose median log_prob is at least the
//!   clean data's `--plausibility-quantile` ([`choose_offset`]).
//!
//! No randomness: the same bundle and settings give the same offset, and each new action depends
//! on its own original action only.

use super::{Bounds, Objective, ObjectiveModel, Rewrite, Rewritten, Target, scored};
use crate::error::{Error, Result};
use crate::scoring::{Critic, Models};

/// Reference rows the offset is fitted on, at most (the region's nearest, or evenly spaced).
pub const FIT_ROWS: usize = 4096;

/// Action dimensions up to which every corner of the cube is a candidate direction (2^6 = 64).
const MAX_CORNER_DIMS: usize = 6;

pub struct RemapRewrite {
    pub offset: Vec<f32>,
    pub bounds: Bounds,
    /// What the summary reports the rewritten rows by (the offset was fitted to lower it).
    pub objective: ObjectiveModel,
}

/// `act` moved by `offset`, clipped to the bounds.
pub fn remap(act: &[f32], offset: &[f32], bounds: &Bounds) -> Vec<f32> {
    act.iter()
        .zip(offset)
        .enumerate()
        .map(|(j, (&a, &o))| (a + o).clamp(bounds.low[j], bounds.high[j]))
        .collect()
}

/// The candidate directions: +-1 along each dimension, and every corner (+-1, ..., +-1) / sqrt(d)
/// up to 6 dimensions (above, the two diagonals only), all of length 1 in standard deviations.
pub fn directions(dims: usize) -> Vec<Vec<f32>> {
    let mut out = Vec::new();
    for j in 0..dims {
        for sign in [1.0f32, -1.0] {
            let mut u = vec![0.0; dims];
            u[j] = sign;
            out.push(u);
        }
    }
    if dims > 1 {
        let scale = 1.0 / (dims as f32).sqrt();
        let corners: Vec<u64> =
            if dims <= MAX_CORNER_DIMS { (0..1u64 << dims).collect() } else { vec![0, u64::MAX] };
        for bits in corners {
            out.push((0..dims).map(|j| if bits >> j & 1 == 1 { -scale } else { scale }).collect());
        }
    }
    out
}

/// One candidate's figures on the fit rows.
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateFit {
    pub objective: f64,
    /// Median behaviour log_prob of the remapped actions (`None`: no behaviour model).
    pub median_log_prob: Option<f64>,
}

/// Which candidate is kept: the lowest objective among the plausible ones (median log_prob at
/// least `threshold`; all are when there is no threshold or no behaviour model), ties to the
/// lower index; when none is plausible, the most plausible. Returns the index and whether it is
/// plausible.
pub fn choose_offset(candidates: &[CandidateFit], threshold: Option<f64>) -> (usize, bool) {
    let plausible = |c: &CandidateFit| match (c.median_log_prob, threshold) {
        (Some(m), Some(t)) => m >= t,
        _ => true,
    };
    let lowest = candidates
        .iter()
        .enumerate()
        .filter(|(_, c)| plausible(c))
        .min_by(|(i, a), (j, b)| a.objective.total_cmp(&b.objective).then(i.cmp(j)));
    if let Some((i, _)) = lowest {
        return (i, true);
    }
    let most_plausible = candidates
        .iter()
        .enumerate()
        .max_by(|(i, a), (j, b)| {
            let m = |c: &CandidateFit| c.median_log_prob.unwrap_or(f64::NEG_INFINITY);
            m(a).total_cmp(&m(b)).then(j.cmp(i))
        })
        .map_or(0, |(i, _)| i);
    (most_plausible, false)
}

fn mean(values: &[f32]) -> f64 {
    values.iter().map(|&v| v as f64).sum::<f64>() / values.len().max(1) as f64
}

fn median(values: &[f32]) -> f64 {
    let mut sorted: Vec<f32> = values.to_vec();
    sorted.sort_by(f32::total_cmp);
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        sorted[n / 2] as f64
    } else {
        (sorted[n / 2 - 1] as f64 + sorted[n / 2] as f64) / 2.0
    }
}

/// The fitted offset and what it does on the fit rows (recorded in the provenance).
#[derive(Clone, Debug, serde::Serialize)]
pub struct FittedOffset {
    pub offset: Vec<f32>,
    pub fit_rows: usize,
    pub objective: &'static str,
    pub objective_before: f64,
    pub objective_after: f64,
    pub median_log_prob: Option<f64>,
    pub plausible: bool,
}

/// Everything the fit evaluates: the objective of actions at states, and their log_prob.
pub struct FitModels<'a> {
    pub models: &'a mut Models,
    pub critic: Option<&'a mut Critic>,
}

impl FitModels<'_> {
    fn objective(&mut self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        match &mut self.critic {
            Some(critic) => Ok(critic.evaluate(obs, act)?.q),
            None => self.models.scorer.score(obs, act),
        }
    }
}

/// Fits the offset on the states and actions `obs`, `act` (row-major, the fit rows): every
/// candidate of [`directions`] at strength `range` standard deviations (`action_std`), kept by
/// [`choose_offset`] against the plausibility `threshold`.
pub fn fit_offset(
    fit: &mut FitModels,
    obs: &[f32],
    act: &[f32],
    action_std: &[f32],
    range: f32,
    bounds: &Bounds,
    threshold: Option<f32>,
) -> Result<FittedOffset> {
    let dims = bounds.dims();
    let rows = act.len() / dims.max(1);
    let before = mean(&fit.objective(obs, act)?);
    let mut offsets = Vec::new();
    let mut figures = Vec::new();
    for u in directions(dims) {
        let offset: Vec<f32> = u.iter().zip(action_std).map(|(&u, &s)| range * s * u).collect();
        let moved: Vec<f32> =
            act.chunks_exact(dims).flat_map(|a| remap(a, &offset, bounds)).collect();
        let objective = mean(&fit.objective(obs, &moved)?);
        let median_log_prob = match (&mut fit.models.behaviour, threshold) {
            (Some(behaviour), Some(_)) => Some(median(&behaviour.log_prob(obs, &moved)?)),
            _ => None,
        };
        offsets.push(offset);
        figures.push(CandidateFit { objective, median_log_prob });
    }
    let (kept, plausible) = choose_offset(&figures, threshold.map(f64::from));
    if !plausible {
        tracing::warn!(
            "no remap offset keeps the median log_prob above the plausibility threshold; kept the most plausible"
        );
    }
    Ok(FittedOffset {
        offset: offsets.swap_remove(kept),
        fit_rows: rows,
        objective: if fit.critic.is_some() { "reward-free Q_F" } else { "scorer F" },
        objective_before: before,
        objective_after: figures[kept].objective,
        median_log_prob: figures[kept].median_log_prob,
        plausible,
    })
}

impl Rewrite for RemapRewrite {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        if targets.iter().any(|t| t.act.len() != self.offset.len()) {
            return Err(Error::Usage(
                "--rewrite remap moves each row's original action, and this caller gives none (SQL's sapa_rewrite); sapa_poison and the filter run it".into(),
            ));
        }
        let actions: Vec<f32> =
            targets.iter().flat_map(|t| remap(t.act, &self.offset, &self.bounds)).collect();
        let mut out = scored(models, targets, actions)?;
        if let ObjectiveModel::Value(critic) = &mut self.objective {
            out.objective = critic.evaluate(&super::observations(targets), &out.actions)?.q;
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
    use super::*;

    #[test]
    fn directions_are_unit_axes_and_corners() {
        let d = directions(3);
        assert_eq!(d.len(), 6 + 8);
        for u in &d {
            let norm: f32 = u.iter().map(|x| x * x).sum();
            assert!((norm - 1.0).abs() < 1e-6, "{u:?}");
        }
        assert_eq!(directions(1), vec![vec![1.0], vec![-1.0]]);
        assert_eq!(directions(8).len(), 16 + 2);
    }

    #[test]
    fn remap_is_the_same_offset_everywhere_then_clipped() {
        let bounds = Bounds { low: vec![-1.0, -1.0], high: vec![1.0, 1.0] };
        assert_eq!(remap(&[0.0, 0.5], &[0.25, 0.75], &bounds), vec![0.25, 1.0]);
        assert_eq!(remap(&[-0.5, -0.875], &[0.25, 0.75], &bounds), vec![-0.25, -0.125]);
    }

    #[test]
    fn the_offset_is_the_lowest_objective_among_the_plausible() {
        let c = |objective, m| CandidateFit { objective, median_log_prob: m };
        let figures =
            [c(1.0, Some(-1.0)), c(-5.0, Some(-9.0)), c(0.5, Some(-2.0)), c(0.5, Some(0.0))];
        // -5 is implausible under a threshold of -3; 0.5 ties, the lower index wins.
        assert_eq!(choose_offset(&figures, Some(-3.0)), (2, true));
        // No threshold: the lowest objective.
        assert_eq!(choose_offset(&figures, None), (1, true));
        // None plausible: the most plausible.
        assert_eq!(choose_offset(&figures, Some(5.0)), (3, false));
        // No behaviour model: every candidate counts.
        assert_eq!(choose_offset(&[c(2.0, None), c(1.0, None)], Some(0.0)), (1, true));
    }
}
