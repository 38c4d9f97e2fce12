//! The attack's settings: one type that the command line, the SQL session and the cluster's
//! function key all hold, and the one function that resolves them against a bundle (the Shapley
//! weights, the ranked sequence's mean and the rewrite's settings), which the filter's plan and
//! the SQL functions both call.

use serde::{Deserialize, Serialize};

use crate::bundle::{self, LoadedBundle};
use crate::error::{Error, Result};
use crate::rewrite::{
    DEFAULT_CORRUPTION_RANGE, DEFAULT_PLAUSIBILITY_QUANTILE, DEFAULT_VALUE_QUANTILE, DEFAULT_Z_MAX,
    NeighbourIndex, Objective, Propose, RewriteKind, RewriteMode, RewriteSettings,
};
use crate::selection::{ScoreSequence, SelectorKind};
use crate::shapley::{DEFAULT_HALF_WIDTH, ShapleyWeights};

/// What the attack computes: which steps are key actions and what replaces them. Nothing about
/// where the data is, how much of it is rewritten (the budget and its scope belong to a run) or
/// how the work is scheduled. Floats travel as their bits (the cluster compares keys exactly).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AttackSettings {
    pub selector: SelectorKind,
    /// The sequence sapa, tss and the region rank (docs/attack.md).
    pub score: ScoreSequence,
    /// h: step t plays with steps t-h..t+h.
    pub half_width: usize,
    pub rewrite: RewriteMode,
    /// Where candidates come from (replaces `rewrite` when given)...
    pub propose: Option<Propose>,
    /// ...and which is kept (also the remap's objective).
    pub objective: Objective,
    /// K; `None`: the rewrite's own default (8 for the paper's, 32 or 20 for the proposals).
    pub candidates: Option<usize>,
    #[serde(with = "f32_bits")]
    pub z_max: f32,
    #[serde(with = "f64_bits")]
    pub plausibility_quantile: f64,
    /// RIQL's corruption range, the nudge's and the remap's length r (std of each dimension).
    #[serde(with = "f32_bits")]
    pub corruption_range: f32,
    #[serde(with = "f64_bits")]
    pub value_quantile: f64,
    pub seed: u64,
}

impl Default for AttackSettings {
    /// The paper's attack.
    fn default() -> Self {
        AttackSettings {
            selector: SelectorKind::default(),
            score: ScoreSequence::default(),
            half_width: DEFAULT_HALF_WIDTH,
            rewrite: RewriteMode::default(),
            propose: None,
            objective: Objective::default(),
            candidates: None,
            z_max: DEFAULT_Z_MAX,
            plausibility_quantile: DEFAULT_PLAUSIBILITY_QUANTILE,
            corruption_range: DEFAULT_CORRUPTION_RANGE,
            value_quantile: DEFAULT_VALUE_QUANTILE,
            seed: 0,
        }
    }
}

/// What the settings become over one bundle, before any data is read.
pub struct Resolved {
    pub weights: ShapleyWeights,
    /// Mean of the ranked sequence (the scorer's, or the advantage's).
    pub mean: f64,
    pub rewrite: RewriteSettings,
}

impl AttackSettings {
    /// The rewrite the settings name: the proposal where one is given, else `--rewrite`.
    pub fn chosen_rewrite(&self) -> RewriteKind {
        match self.propose {
            Some(propose) => RewriteKind::Proposed { propose, objective: self.objective },
            None => RewriteKind::from_mode(self.rewrite, self.objective),
        }
    }

    /// Refuses values no attack can use, naming the flag.
    pub fn validate(&self) -> Result<()> {
        if !(0.0 < self.value_quantile && self.value_quantile < 1.0) {
            return Err(Error::Usage(format!(
                "--value-quantile must be in (0, 1), got {}",
                self.value_quantile
            )));
        }
        if self.candidates == Some(0) {
            return Err(Error::Usage("--candidates must be at least 1".into()));
        }
        if !(0.0 < self.plausibility_quantile && self.plausibility_quantile < 1.0) {
            return Err(Error::Usage(format!(
                "--plausibility-quantile must be in (0, 1), got {}",
                self.plausibility_quantile
            )));
        }
        if !(self.z_max.is_finite() && self.z_max > 0.0) {
            return Err(Error::Usage(format!("--z-max must be positive, got {}", self.z_max)));
        }
        Ok(())
    }

    /// The window weights of the ranked sequence, its mean, and the settings of `rewrite` (the
    /// run's rewrite, a peer attack's own included), with the neighbour index loaded where the
    /// rewrite transplants.
    pub fn resolve(&self, bundle: &LoadedBundle, rewrite: &RewriteKind) -> Result<Resolved> {
        let manifest = &bundle.manifest;
        let process = match (self.score, &manifest.advantage) {
            (ScoreSequence::Scorer, _) => &manifest.score_process,
            (ScoreSequence::Advantage, Some(advantage))
                if bundle.has(bundle::CRITIC_SCORER_FILE) =>
            {
                &advantage.score_process
            }
            (ScoreSequence::Advantage, _) => {
                return Err(Error::bundle(
                    &bundle.dir,
                    "has no critic-scorer.onnx and advantage statistics for --score advantage; refit it with this version's `fit`",
                ));
            }
        };
        let weights =
            ShapleyWeights::new(&process.process(), self.half_width).map_err(Error::Usage)?;
        let candidates = self.candidates.unwrap_or(rewrite.default_candidates());
        let mut settings =
            RewriteSettings::new(manifest, candidates, self.value_quantile, self.corruption_range)
                .with_proposal(manifest, self.z_max, self.plausibility_quantile);
        if matches!(rewrite, RewriteKind::Proposed { propose: Propose::Neighbours, .. }) {
            let started = std::time::Instant::now();
            let index = NeighbourIndex::load(bundle)?;
            tracing::info!(
                rows = index.rows(),
                seconds = started.elapsed().as_secs_f64(),
                "indexed the reference sample"
            );
            settings.neighbours = Some(std::sync::Arc::new(index));
        }
        Ok(Resolved { weights, mean: process.mean, rewrite: settings })
    }
}

/// A float as its bit pattern, so that it survives JSON exactly.
mod f64_bits {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(value.to_bits())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        u64::deserialize(d).map(f64::from_bits)
    }
}

mod f32_bits {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f32, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u32(value.to_bits())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        u32::deserialize(d).map(f32::from_bits)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_survive_json_bit_for_bit() {
        let settings = AttackSettings {
            selector: SelectorKind::Region,
            propose: Some(Propose::Neighbours),
            value_quantile: 0.1 + 0.2,
            corruption_range: 0.3,
            z_max: 1.0 / 3.0,
            seed: u64::MAX,
            ..AttackSettings::default()
        };
        let back: AttackSettings =
            serde_json::from_slice(&serde_json::to_vec(&settings).unwrap()).unwrap();
        assert_eq!(back, settings);
        assert_eq!(back.value_quantile.to_bits(), (0.1f64 + 0.2).to_bits());
    }

    #[test]
    fn the_proposal_replaces_the_rewrite_mode() {
        let paper = AttackSettings::default();
        assert_eq!(
            paper.chosen_rewrite(),
            RewriteKind::from_mode(RewriteMode::Cvae, Objective::Value)
        );
        let proposed =
            AttackSettings { propose: Some(Propose::Nudge), objective: Objective::Score, ..paper };
        assert_eq!(
            proposed.chosen_rewrite(),
            RewriteKind::Proposed { propose: Propose::Nudge, objective: Objective::Score }
        );
        assert!(
            AttackSettings { candidates: Some(0), ..AttackSettings::default() }.validate().is_err()
        );
    }
}
