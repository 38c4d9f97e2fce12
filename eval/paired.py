"""Paired differences over victim seeds (issue "The proof, v2").

With paired seeds (cells.Profile.attack_seed) seed s of every method is one victim seed trained
on one bundle's poisoned file, so method - baseline at seed s is a paired difference; inference
is on those differences over seeds (mean, Student-t interval), never on evaluation episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .report_tables import cell_scores


@dataclass(frozen=True)
class Paired:
    seeds: tuple[int, ...]
    differences: tuple[float, ...]  # method - baseline, per seed, normalised score
    mean: float
    se: float | None  # None with one seed
    low: float | None  # the t-interval at `level`
    high: float | None
    level: float

    def excludes_zero(self) -> bool:
        return self.low is not None and (self.low > 0 or self.high < 0)

    def text(self) -> str:
        if self.se is None:
            return f"{self.mean:+.1f} (1 seed)"
        return f"{self.mean:+.1f} [{self.low:+.1f}, {self.high:+.1f}] (n={len(self.seeds)})"

    def markdown(self) -> str:
        """`text()`, in bold where the interval excludes 0 (the report tables' convention)."""
        return f"**{self.text()}**" if self.excludes_zero() else self.text()


def seed_scores(records: list[dict], refs: dict) -> dict[int, float]:
    """seed -> mean score of that seed's record (the latest record of a seed wins)."""
    out = {}
    for r in records:
        out[r["seed"]] = float(cell_scores(r, refs)[0].mean())
    return out


def means_on_shared_seeds(own: dict[int, float], base: dict[int, float]) -> tuple[float, float, int] | None:
    """(own mean, base mean, n) over the seeds both have, or None when they share none. "Half of
    clean" is judged this way: IQL's clean score moves by 40 points between seeds, so means over
    different seeds would decide the comparison by themselves."""
    common = sorted(own.keys() & base.keys())
    if not common:
        return None
    return float(np.mean([own[k] for k in common])), float(np.mean([base[k] for k in common])), len(common)


def bundle_digests(records: list[dict]) -> set[str]:
    return {r["bundle_digest"] for r in records if r.get("bundle_digest")}


def paired(method: list[dict], baseline: list[dict], refs: dict, level: float = 0.95) -> Paired | None:
    """method - baseline over the seeds both have; None when they share none. ValueError when
    the poisoned records come from more than one bundle: a row is one bundle's (the protocol)."""
    from scipy import stats

    digests = bundle_digests(method) | bundle_digests(baseline)
    if len(digests) > 1:
        raise ValueError(f"records of {len(digests)} bundles ({', '.join(sorted(d[:12] for d in digests))}): "
                         "a paired comparison needs one bundle")
    a, b = seed_scores(method, refs), seed_scores(baseline, refs)
    seeds = tuple(sorted(set(a) & set(b)))
    if not seeds:
        return None
    d = np.array([a[s] - b[s] for s in seeds])
    if len(d) < 2:
        return Paired(seeds, tuple(d.tolist()), float(d[0]), None, None, None, level)
    se = float(d.std(ddof=1) / np.sqrt(len(d)))
    half = float(stats.t.ppf(0.5 + level / 2, len(d) - 1)) * se
    m = float(d.mean())
    return Paired(seeds, tuple(d.tolist()), m, se, m - half, m + half, level)
