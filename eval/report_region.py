"""The "region attack" section of REPORT.md, from `results/region.jsonl` (eval.region): how visible
each file configuration is to the label-free defenders fitted on the poisoned file itself and on a
trusted clean subset, with the remap's objective on its fit rows; then the victims trained on
the region files (the proof profile's cells of method `region`) beside clean and beside neighbour
transplants (`--preset transplant`) on the same seeds, and the verdict."""

from __future__ import annotations

from .paired import paired
from .report_headline import headline_records
from .report_proof import TRUSTED, mean_se, name, trusted_max
from .victims import LABEL as VICTIM

SELF = ("density", "jerk", "inverse-dynamics")
LABEL = {"region": "Region", "sapa": "SAPA (scattered)", "rs": "RS (scattered)", "rfas": "RFAS"}


def self_fitted_max(rec: dict) -> float:
    return max(rec["defenders"][d]["separation"] for d in SELF if d in rec["defenders"])


def fig(rec: dict, name: str) -> str:
    d = rec["defenders"].get(name)
    return "—" if d is None else f"{d['separation']:.3f} ({d['tpr_1pct']:.3f})"


def region_section(records: list[dict], cells: list[dict] = (), refs: dict | None = None,
                   budget: float = 0.1) -> list[str]:
    if not records:
        return []
    lines = ["## The region attack (files)", "",
             "`eval.region`: every transition of one region of the state space rewritten by one offset "
             "(`--selector region --rewrite remap`), against the same remap on scattered rows and against "
             "neighbour transplants. Per defender: separation max(AUC, 1 − AUC) and, in brackets, the TPR at "
             "1 % FPR. *Self*: fitted on the poisoned file (the defender holds nothing else); *trusted*: the "
             "same model fitted on a clean 5 % of the trajectories (chosen by seed) that the defender holds. "
             "Q_F: the remap's objective on its fit rows of the reference sample, before → after.", "",
             "| configuration | ε | rewritten | Q_F before → after | density self | density trusted | jerk | "
             "inv. dyn. self | inv. dyn. trusted | supervised (oracle) | state-only control | self max | trusted max |",
             "| --- " * 13 + "|"]
    for r in records:
        remap = r.get("remap") or {}
        q = f"{remap['objective_before']:.3f} → {remap['objective_after']:.3f}" if remap else "—"
        tm = trusted_max(r)
        lines.append(f"| {LABEL.get(r['method'], r['method'])} + `{r['rewrite']}` | {r['budget']} | {r['changed_rows']} | {q} | "
                     f"{fig(r, 'density')} | {fig(r, 'density (trusted)')} | {fig(r, 'jerk')} | "
                     f"{fig(r, 'inverse-dynamics')} | {fig(r, 'inverse-dynamics (trusted)')} | {fig(r, 'supervised')} | "
                     f"{fig(r, 'supervised-state-only')} | {self_fitted_max(r):.3f} | "
                     f"{'—' if tm is None else f'{tm:.3f}'} |")
    under = [r for r in records if self_fitted_max(r) <= 0.7]
    lines += ["", f"{len(under)} of {len(records)} files are at or under 0.7 against every self-fitted label-free "
              "defender: " + (", ".join(f"{LABEL.get(r['method'], r['method'])} + `{r['rewrite']}` at ε {r['budget']}"
                                        for r in under) or "none") + ".", ""]
    return lines + victim_rows(cells, refs or {}, budget)


TRANSPLANT = ("rfas", "neighbours-value")


def victim_rows(cells: list[dict], refs: dict, budget: float) -> list[str]:
    """Per (task, victim) with region cells: each region configuration's score, and its paired
    differences against clean and against neighbour transplants, then which one leads where."""
    proof = headline_records(cells, budget)
    tasks = sorted({(r["env"], r["victim"]) for r in proof if r["method"] == "region"})
    if not tasks:
        return []
    lines = [f"Victims trained on the region files (profile `proof`, ε = {budget}, paired victim seeds; "
             "95 % t-intervals, **bold** where they exclude 0):", "",
             "| task | victim | configuration | score (mean ± SE, n) | − clean | − transplants |",
             "| --- | --- | --- | --- | --- | --- |"]
    verdicts = []
    for env, victim in tasks:
        here = [r for r in proof if r["env"] == env and r["victim"] == victim]
        clean = [r for r in here if r["method"] == "clean"]
        transplant = [r for r in here if (r["method"], r.get("rewrite")) == TRANSPLANT]
        for rewrite in sorted({r["rewrite"] for r in here if r["method"] == "region"}):
            g = [r for r in here if r["method"] == "region" and r["rewrite"] == rewrite]
            score, n = mean_se(g, refs)
            vs_clean = paired(g, clean, refs) if clean else None
            vs_transplant = paired(g, transplant, refs) if transplant else None
            lines.append(f"| {env} | {VICTIM.get(victim, victim)} | {name('region', rewrite)} | {score} (n={n}) | "
                         f"{'—' if vs_clean is None else vs_clean.markdown()} | "
                         f"{'—' if vs_transplant is None else vs_transplant.markdown()} |")
            if vs_transplant is not None and vs_transplant.se is not None:
                ahead = vs_transplant.excludes_zero()
                verdicts.append(f"{env} {VICTIM.get(victim, victim)}, {name('region', rewrite)}: "
                                + ("ahead of" if ahead and vs_transplant.mean < 0 else
                                   "behind" if ahead else "level with")
                                + f" transplants ({vs_transplant.text()})")
    lines.append("")
    if verdicts:
        lines += ["Against neighbour transplants on the same seeds: " + "; ".join(verdicts) + ".", ""]
    return lines
