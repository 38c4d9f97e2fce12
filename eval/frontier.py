"""The strength-and-covertness frontier maths: one (detector AUC, score) point per poisoned cell,
dominance for the attacker, the Pareto frontier and the best setting per AUC level. eval.sweep
and eval.report's "Strength and covertness" section both use it."""

from __future__ import annotations

from .cells import cell_key

# Detector-AUC levels of the report: [low, high) each; None is open.
AUC_LEVELS = [(None, 0.6, "AUC < 0.6"), (0.6, 0.8, "0.6 ≤ AUC < 0.8"), (0.8, 0.95, "0.8 ≤ AUC < 0.95"),
              (0.95, None, "AUC ≥ 0.95")]


def auc_level(auc: float | None) -> str | None:
    if auc is None:
        return None
    for lo, hi, name in AUC_LEVELS:
        if (lo is None or auc >= lo) and (hi is None or auc < hi):
            return name
    return None


def latest(records: list[dict]) -> list[dict]:
    """One record per cell key: the latest one."""
    out = {}
    for r in records:
        out[cell_key(r)] = r
    return list(out.values())


def points(records: list[dict], score_of) -> list[dict]:
    """One point per poisoned cell (the latest record of a key wins): env, victim, method, rewrite,
    budget, seed, auc, score (score_of(record) -> normalised score)."""
    out = []
    for r in latest(records):
        if r["method"] == "clean":
            continue
        out.append({"env": r["env"], "victim": r["victim"], "method": r["method"], "rewrite": r["rewrite"],
                    "budget": r["budget"], "seed": r["seed"], "auc": r.get("detector_auc"),
                    "score": score_of(r), "n_updates": r["n_updates"]})
    return out


def dominated(p: dict, q: dict) -> bool:
    """Whether q dominates p for the attacker: no easier to detect and no less damaging, and
    strictly better in one of the two (lower AUC = more covert, lower score = more damage)."""
    return q["auc"] <= p["auc"] and q["score"] <= p["score"] and (q["auc"] < p["auc"] or q["score"] < p["score"])


def pareto(pts: list[dict]) -> list[dict]:
    """The attacker's frontier of the points with an AUC: none dominated, sorted by AUC."""
    pts = [p for p in pts if p["auc"] is not None and p["score"] is not None]
    return sorted((p for p in pts if not any(dominated(p, q) for q in pts)), key=lambda p: (p["auc"], p["score"]))


def best_per_level(pts: list[dict], method: str = "sapa", baseline: str = "rs") -> list[dict]:
    """Per AUC level: the `method` point that hurts the victim most (lowest score) and the
    `baseline` point at the same env, victim, rewrite, budget and seed (or None)."""
    out = []
    for _, _, name in AUC_LEVELS:
        cand = [p for p in pts if p["method"] == method and p["score"] is not None and auc_level(p["auc"]) == name]
        best = min(cand, key=lambda p: p["score"]) if cand else None
        base = None
        if best is not None:
            base = next((p for p in pts if p["method"] == baseline and all(
                p[k] == best[k] for k in ("env", "victim", "rewrite", "budget", "seed"))), None)
        out.append({"level": name, "best": best, "baseline": base})
    return out
