"""An attacker that hides from a label-free defender by giving up its most visible rewrites.

Every action-only rewrite is seen by an inverse-dynamics check on a deterministic simulator (SPEC
9): the defender's label-free separation stays at 0.92-0.999 whatever the selector or rewrite
(eval/REPORT.md). Yet `defend --detector inverse-dynamics --drop 0.1` keeps about 30 % of an RFAS
file's rewrites, and those alone leave Hopper IQL at 57 % of clean after the defence. So the
attacker runs the defender itself on its own file (label-free like the defender, reward-free: it
only knows which rows it rewrote) and reverts every rewrite scored above a quantile of the rows it
left alone (or of all rows), in one round or several. What remains is the part of the poisoning
that the detector ranks among clean rows. Or, with `shrink`, it keeps every rewrite but moves each
visible one back towards its clean action by a factor a round: the inverse-dynamics score of a row
grows with the distance of its action from the one its (s, s') implies, so a smaller rewrite hides
better, and the question is whether one small enough to hide still harms the victim.

The attacker's detector seed differs from the defender's (`ATTACKER_SEED_OFFSET`): it does not
know the defender's seed, only the defender's kind. This is harness code, not a filter feature,
until the evaluation says it is worth one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow.parquet as pq

from . import dataset

# Detector seed = attack seed + this: the attacker's own fit, not the defender's.
ATTACKER_SEED_OFFSET = 1000
# `defend` drops a fraction in [0, 1): its list of dropped rows then holds the scores of all rows
# but the lowest-scored 0.1 %, which are below every quantile this module uses.
SCORE_ALL = 0.999


@dataclass(frozen=True)
class Evasion:
    """`base`'s poisoned file, then `rounds` times: score it with `models` fits of `detector`
    (detector seeds differ per fit and round) and give back the clean action of every rewrite that
    any fit scores above the `quantile`-th quantile of the untouched rows' scores. A later round
    fits on the file the earlier one left, which holds fewer rewrites: closer to what a defender
    fitting on the final file sees."""
    base: str
    detector: str
    quantile: float
    rounds: int = 1
    models: int = 1
    # "untouched": the quantile of the rows the attack left alone; "all": of every row, so that
    # quantile 0.9 gives back what `defend --drop 0.1` would drop, by the attacker's own fit.
    among: str = "untouched"
    # 0: a visible rewrite gets its clean action back. In (0, 1): it keeps this share of its
    # displacement from the clean action (clean + shrink * (rewrite - clean)), once per round seen.
    shrink: float = 0.0

    def suffix(self) -> str:
        more = "" if (self.rounds, self.models) == (1, 1) else f"-r{self.rounds}-m{self.models}"
        whose = "" if self.among == "untouched" else f"-of-{self.among}"
        shrunk = "" if self.shrink == 0 else f"-shrink{self.shrink:g}"
        return f"-evade-{self.detector}-q{self.quantile:g}{more}{whose}{shrunk}"

    def detector_seed(self, attack_seed: int, round_: int, model: int) -> int:
        """Round 1's first fit uses attack seed + ATTACKER_SEED_OFFSET."""
        return attack_seed + ATTACKER_SEED_OFFSET + 100 * round_ + model


# The selectors an evasion can follow.
BASES = ("rs", "rfas", "tss", "sapa")
# method -> its evasion ("rfas-evade-q90": RFAS keeping the rewrites under the 90th percentile of
# one fit; "-q90-r3", "-q70-r3": three rounds of three fits at the 90th, 70th); METHODS maps
# each to its base's selector.
EVASIONS = {f"{base}-evade-q{round(100 * q)}{tag}": Evasion(base, "inverse-dynamics", q, rounds, models)
            for base in BASES
            for q, rounds, models, tag in ((0.9, 1, 1, ""), (0.5, 1, 1, ""), (0.9, 3, 3, "-r3"), (0.7, 3, 3, "-r3"))}
# "rfas-evade-top10": gives back the rewrites among the top 10 % of all rows (the defence's own
# budget), keeping every row: what the defence would leave of the attack, without the defence.
EVASIONS |= {f"{base}-evade-top10": Evasion(base, "inverse-dynamics", 0.9, among="all") for base in BASES}
# "rfas-evade-shrink-q50-r6" (-q70-r4, -q90-r3): every rewrite kept, each one the fits see above the
# 50th (70th, 90th) percentile halved towards its clean action, six (four, three) rounds of three
# fits (a rewrite seen in every round of six keeps 1/64 of its displacement). -q80-r3, -q70-r3 and
# -q80-r4 sit between q70-r4 and q90-r3 (eval/NOTES.md "Sixteenth session").
# "-shrink70-q70-r6" (-q80-r6, -q90-r5): the same with a gentler step, a visible rewrite keeping 70 %
# of its displacement a round, so that one seen in few rounds is moved less far than by halving.
SHRINKS = (("", 0.5, ((0.5, 6), (0.7, 4), (0.9, 3), (0.8, 3), (0.7, 3), (0.8, 4))),
           ("70", 0.7, ((0.7, 6), (0.8, 6), (0.9, 5))))
EVASIONS |= {f"{base}-evade-shrink{tag}-q{round(100 * q)}-r{rounds}": Evasion(base, "inverse-dynamics", q, rounds, 3, shrink=factor)
             for tag, factor, settings in SHRINKS
             for base in BASES
             for q, rounds in settings}

def evade(clean: dataset.Transitions, poisoned: dataset.Transitions, evasion: Evasion, attack_seed: int,
          score: Callable[[dataset.Transitions, int], np.ndarray]) -> tuple[dataset.Transitions, int, int]:
    """(the evaded data, rewrites kept, rewrites before). `score(data, detector_seed)`: the
    detector's per-row scores on `data` (fitted on it), higher more suspect."""
    before = int(dataset.changed_rows(clean, poisoned).sum())
    current = poisoned
    for round_ in range(evasion.rounds):
        fits = [score(current, evasion.detector_seed(attack_seed, round_, m)) for m in range(evasion.models)]
        current = revert_visible(clean, current, fits, evasion.quantile, evasion.among, evasion.shrink)
    return current, int(dataset.changed_rows(clean, current).sum()), before


def scores_from_dropped(listed: Path, rows: int) -> np.ndarray:
    """Per-row detector scores from `defend --dropped`'s list; rows it does not list (the lowest
    scores) get minus infinity. One-file datasets only."""
    table = pq.read_table(listed, columns=["shard", "row", "score"])
    if len(set(table.column("shard").to_pylist())) > 1:
        raise ValueError(f"{listed}: rows from several shards; evasion handles one-file datasets")
    scores = np.full(rows, -np.inf, dtype=np.float64)
    listed_rows = table.column("row").to_numpy().astype(np.int64)
    scores[listed_rows] = table.column("score").to_numpy().astype(np.float64)
    scores[np.isnan(scores)] = np.inf  # a row the detector could not score is treated as seen
    return scores


def revert_visible(clean: dataset.Transitions, poisoned: dataset.Transitions, fits: list[np.ndarray],
                   quantile: float, among: str = "untouched", shrink: float = 0.0) -> dataset.Transitions:
    """The poisoned data with every rewrite that any of `fits` (per-row scores) places above the
    `quantile`-th quantile of its scores on the untouched rows (`among="all"`: on every row) given
    back its clean action, or with `shrink` > 0 moved to clean + shrink * (rewrite - clean)."""
    if among not in ("untouched", "all"):
        raise ValueError(f"among={among!r}: expected 'untouched' or 'all'")
    if not 0 <= shrink < 1:
        raise ValueError(f"shrink={shrink}: expected 0 <= shrink < 1")
    changed = dataset.changed_rows(clean, poisoned)
    visible = np.zeros(len(changed), bool)
    for scores in fits:
        if len(scores) != len(changed):
            raise ValueError(f"{len(scores)} scores for {len(changed)} rows")
        pool = scores[~changed] if among == "untouched" else scores
        visible |= changed & (scores > np.quantile(pool[np.isfinite(pool)], quantile))
    actions = poisoned.actions.copy()
    base = clean.actions[visible]
    actions[visible] = base if shrink == 0 else base + np.float32(shrink) * (actions[visible] - base)
    return replace(poisoned, actions=actions)


def displacement_scale(clean: dataset.Transitions, original: dataset.Transitions,
                       evaded: dataset.Transitions) -> float:
    """Mean over the original rewrites of |evaded - clean| / |original - clean| (Euclidean, per
    row): 1 when nothing was shrunk, 0 when everything was given back."""
    changed = dataset.changed_rows(clean, original)
    full = np.linalg.norm(original.actions[changed] - clean.actions[changed], axis=1)
    left = np.linalg.norm(evaded.actions[changed] - clean.actions[changed], axis=1)
    return float(np.mean(left / full)) if changed.any() else 1.0
