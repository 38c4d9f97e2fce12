"""An attacker that hides from a label-free defender by giving up its most visible rewrites.

Every action-only rewrite is seen by an inverse-dynamics check on a deterministic simulator (SPEC
9): the defender's label-free separation stays at 0.92-0.999 whatever the selector or rewrite
(eval/REPORT.md). Yet `defend --detector inverse-dynamics --drop 0.1` keeps about 30 % of an RFAS
file's rewrites, and those alone leave Hopper IQL at 57 % of clean after the defence. So the
attacker runs the defender itself on its own file (label-free like the defender, reward-free: it
only knows which rows it rewrote) and reverts every rewrite scored above a quantile of the rows it
left alone. What remains is the part of the poisoning that the detector ranks among clean rows.

The attacker's detector seed differs from the defender's (`ATTACKER_SEED_OFFSET`): it does not
know the defender's seed, only the defender's kind. This is harness code, not a filter feature,
until the evaluation says it is worth one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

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
    """Method `name` is `base` whose rewrites `detector` scores above the `quantile`-th quantile of
    the untouched rows' scores are reverted to the clean action."""
    base: str
    detector: str
    quantile: float

    def suffix(self) -> str:
        return f"-evade-{self.detector}-q{self.quantile:g}"


# method -> its evasion ("rfas-evade-q90": RFAS keeping the rewrites under the 90th percentile);
# METHODS maps each to its base's selector.
EVASIONS = {f"{base}-evade-q{round(100 * q)}": Evasion(base, "inverse-dynamics", q)
            for base in ("rs", "rfas", "tss", "sapa") for q in (0.9, 0.5)}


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


def revert_visible(clean: dataset.Transitions, poisoned: dataset.Transitions, scores: np.ndarray,
                   quantile: float) -> tuple[dataset.Transitions, int, int]:
    """(the poisoned data with every rewrite scored above the `quantile`-th quantile of the
    untouched rows' scores given back its clean action, rewrites kept, rewrites before)."""
    changed = dataset.changed_rows(clean, poisoned)
    if len(scores) != len(changed):
        raise ValueError(f"{len(scores)} scores for {len(changed)} rows")
    untouched = scores[~changed]
    threshold = np.quantile(untouched[np.isfinite(untouched)], quantile)
    visible = changed & (scores > threshold)
    actions = poisoned.actions.copy()
    actions[visible] = clean.actions[visible]
    return replace(poisoned, actions=actions), int(changed.sum() - visible.sum()), int(changed.sum())
