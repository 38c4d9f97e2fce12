"""Paired differences over victim seeds (the proof profile).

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


@dataclass(frozen=True)
class Pooled:
    """A configuration's difference against clean pooled over attack seeds (bundles) and victim
    seeds, with an interval that carries the bundles' variance as well as the victims'."""
    attack_seeds: tuple[int, ...]
    seeds: tuple[int, ...]  # the victim seeds every attack seed and clean share
    mean: float
    se: float | None
    df: float | None  # Satterthwaite's
    low: float | None
    high: float | None
    level: float

    def excludes_zero(self) -> bool:
        return self.low is not None and (self.low > 0 or self.high < 0)

    def markdown(self) -> str:
        n = f"n={len(self.seeds)}×{len(self.attack_seeds)}"
        if self.se is None:
            return f"{self.mean:+.1f} ({n})"
        text = f"{self.mean:+.1f} [{self.low:+.1f}, {self.high:+.1f}] ({n}, df {self.df:.1f})"
        return f"**{text}**" if self.excludes_zero() else text


def crossed_interval(d: np.ndarray, level: float = 0.95) -> tuple[float, float, float, float, float]:
    """(mean, se, df, low, high) of the grand mean of d[bundle, victim seed], a crossed design
    without replication: every bundle's poisoned file trains every victim seed. Bundle and victim
    seed are both random, so the mean's variance is sigma_b^2/B + sigma_s^2/S + sigma_e^2/(BS);
    the two-way ANOVA mean squares estimate it by (MS_b + MS_s - MS_e)/(BS). We drop the - MS_e
    (conservative: it can only widen, and never goes negative) and take Satterthwaite's degrees of
    freedom for the sum. With two bundles that is close to 1 df when the bundles disagree: two
    attack seeds say little about the attack's own spread, and the interval shows it. Closed form
    by hand rather than a REML fit (statsmodels' MixedLM with crossed variance components): its
    Wald interval uses the normal quantile, with no small-sample df, and with 2 bundles the df is
    the point."""
    from scipy import stats

    d = np.asarray(d, dtype=float)
    b, s = d.shape
    if b < 2 or s < 2:
        raise ValueError(f"a crossed interval needs 2+ bundles and 2+ victim seeds, got {b}x{s}")
    grand = float(d.mean())
    ms_b = s * float(((d.mean(axis=1) - grand) ** 2).sum()) / (b - 1)
    ms_s = b * float(((d.mean(axis=0) - grand) ** 2).sum()) / (s - 1)
    var = (ms_b + ms_s) / (b * s)
    if var == 0.0:
        return grand, 0.0, float("inf"), grand, grand
    df = (ms_b + ms_s) ** 2 / (ms_b ** 2 / (b - 1) + ms_s ** 2 / (s - 1))
    se = var ** 0.5
    half = float(stats.t.ppf(0.5 + level / 2, df)) * se
    return grand, se, df, grand - half, grand + half


def pooled_over_attack_seeds(by_attack_seed: dict[int, list[dict]], baseline: list[dict], refs: dict,
                             level: float = 0.95) -> Pooled | None:
    """method - baseline pooled over attack seeds, on the victim seeds that every attack seed and
    the baseline share; None when fewer than two attack seeds share a victim seed with it."""
    for a, g in by_attack_seed.items():
        if len(bundle_digests(g)) > 1:
            raise ValueError(f"attack seed {a}: records of {len(bundle_digests(g))} bundles; one attack seed is one bundle")
    base = seed_scores(baseline, refs)
    scores = {a: seed_scores(g, refs) for a, g in sorted(by_attack_seed.items())}
    seeds = set(base)
    for sc in scores.values():
        seeds &= set(sc)
    seeds = tuple(sorted(seeds))
    if len(scores) < 2 or not seeds:
        return None
    d = np.array([[sc[v] - base[v] for v in seeds] for sc in scores.values()])
    if len(seeds) < 2:
        return Pooled(tuple(scores), seeds, float(d.mean()), None, None, None, None, level)
    return Pooled(tuple(scores), seeds, *crossed_interval(d, level), level)
