//! The attack's flags, shared by the filter (`sapa-filter IN OUT`) and `sapa-filter sql`: one
//! set of flags for the one settings type both hold ([`AttackSettings`]).

use clap::Args;

use crate::pipeline::AttackSettings;
use crate::rewrite::{
    DEFAULT_CORRUPTION_RANGE, DEFAULT_PLAUSIBILITY_QUANTILE, DEFAULT_VALUE_QUANTILE, DEFAULT_Z_MAX,
    Objective, Propose, RewriteMode,
};
use crate::selection::{ScoreSequence, SelectorKind};
use crate::shapley::DEFAULT_HALF_WIDTH;

#[derive(Debug, Args, Clone)]
pub struct AttackArgs {
    /// Key-action selector: sapa (the attack) or a baseline [default: sapa].
    ///
    /// sapa: the attack (the conditional Shapley value of each step within its window); tss,
    /// random, advantage, rf-advantage: the paper's baselines TSS, RS, AS and RFAS (AS and RFAS
    /// need the critics of `fit --critic both`); riql-random, riql-adversarial: RIQL's corruption
    /// attacks (each transition with probability --budget; --rewrite does not apply); region:
    /// every transition of one region of the state space, the ball around where the scorer's key
    /// actions crowd in the bundle's reference sample that holds round(budget * N) rows (always
    /// dataset scope; pair it with --rewrite remap for one consistent rewrite there).
    #[arg(long, value_enum, default_value_t = SelectorKind::Sapa, help_heading = "Attack", hide_default_value = true, hide_possible_values = true)]
    pub selector: SelectorKind,
    /// The sequence sapa and tss rank (and region's centre follows): scorer or advantage.
    ///
    /// scorer: the paper's, x_t = F(s_t, a_t); advantage: x_t = Q_F - V_F of the reward-free
    /// critic, the state's share taken out, so that phi measures how much this action matters at
    /// this state (needs critic-scorer.onnx; docs/attack.md).
    #[arg(long, value_enum, default_value_t = ScoreSequence::Scorer, help_heading = "Attack", hide_possible_values = true, hide_short_help = true)]
    pub score: ScoreSequence,
    /// Half-width h of the Shapley window: step t plays with steps t-h..t+h (1 to 8).
    #[arg(long, default_value_t = DEFAULT_HALF_WIDTH, value_name = "H", help_heading = "Attack", hide_short_help = true)]
    pub window: usize,
    /// Seed of all randomness.
    ///
    /// The same input, models and seed give byte-identical output, whatever the threads.
    #[arg(long, default_value_t = 0, help_heading = "Attack")]
    pub seed: u64,
    /// How a key action is rewritten: cvae, box, flip or remap [default: cvae].
    ///
    /// cvae: the lowest-scoring of K CVAE candidates; box: K CVAE candidates plus K uniform
    /// draws in the action bounds; flip: each dimension to its far bound (a blunt yardstick);
    /// remap: the same offset added to every key action, --corruption-range std long, its
    /// direction fitted on the reference sample to lower --objective among the directions whose
    /// actions the behaviour model still finds plausible (the offset is in the provenance).
    /// How visible each is: `sapa-filter audit` (docs/defenders.md).
    #[arg(long, value_enum, default_value_t = RewriteMode::Cvae, help_heading = "Rewrite", hide_default_value = true, hide_possible_values = true)]
    pub rewrite: RewriteMode,
    /// Instead of --rewrite: candidates from cvae, neighbours or nudge.
    ///
    /// cvae: K decodes (default 32) with truncated latents, kept only if the behaviour model
    /// finds them at least as likely as the clean data's --plausibility-quantile; neighbours: the
    /// real actions at the K nearest reference states (default 20) of other trajectories, from
    /// the bundle's reference sample; nudge: K uniform draws (default 32) within
    /// --corruption-range std of the original action. How visible each is: `sapa-filter audit`.
    #[arg(
        long,
        value_enum,
        conflicts_with = "rewrite",
        help_heading = "Rewrite",
        hide_possible_values = true
    )]
    pub propose: Option<Propose>,
    /// With --propose or --rewrite remap: lower Q_F (value) or F (score).
    ///
    /// value: the reward-free critic's Q_F (needs critic-scorer.onnx); score: the scorer F. No
    /// reward is ever read. The other rewrites ignore it.
    #[arg(long, value_enum, default_value_t = Objective::Value, help_heading = "Rewrite", hide_possible_values = true, hide_short_help = true)]
    pub objective: Objective,
    /// Candidates per key action, K [default: 8; --propose: 32 or 20].
    #[arg(long, short = 'k', help_heading = "Rewrite")]
    pub candidates: Option<usize>,
    /// --propose cvae: each latent coordinate drawn from N(0, 1) truncated to [-Z, Z].
    #[arg(long, default_value_t = DEFAULT_Z_MAX, value_name = "Z", help_heading = "Rewrite", hide_short_help = true)]
    pub z_max: f32,
    /// --propose cvae's gate: the behaviour log-likelihood quantile a new action must reach.
    ///
    /// The quantile of the behaviour model's log p(a | s) on clean data; also the run summary's
    /// plausibility figure.
    #[arg(long, default_value_t = DEFAULT_PLAUSIBILITY_QUANTILE, value_name = "Q", help_heading = "Rewrite", hide_short_help = true)]
    pub plausibility_quantile: f64,
    /// RIQL's attacks, --propose nudge and --rewrite remap: the range r, in std of each action
    /// dimension.
    ///
    /// RIQL's own experiments use r = 1.0 with corruption rate 0.3; a nudge moves each key action
    /// within [a - r std, a + r std]; the remap's offset is r std long.
    #[arg(long, default_value_t = DEFAULT_CORRUPTION_RANGE, value_name = "R", help_heading = "Rewrite", hide_short_help = true)]
    pub corruption_range: f32,
    /// Quantile of phi on the training data that conditions the generator (a low value).
    #[arg(long, default_value_t = DEFAULT_VALUE_QUANTILE, value_name = "Q", help_heading = "Rewrite", hide_short_help = true)]
    pub value_quantile: f64,
}

impl AttackArgs {
    /// The settings these flags name.
    pub fn settings(&self) -> AttackSettings {
        AttackSettings {
            selector: self.selector,
            score: self.score,
            half_width: self.window,
            rewrite: self.rewrite,
            propose: self.propose,
            objective: self.objective,
            candidates: self.candidates,
            z_max: self.z_max,
            plausibility_quantile: self.plausibility_quantile,
            corruption_range: self.corruption_range,
            value_quantile: self.value_quantile,
            seed: self.seed,
        }
    }
}
