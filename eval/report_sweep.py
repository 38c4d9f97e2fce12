"""The sweep.jsonl half of eval/REPORT.md: the "Strength and covertness" section (eval.sweep's
cells), its frontier chart, its table and the reading computed from it with eval/frontier.py."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from .frontier import AUC_LEVELS, auc_level, best_per_level, latest, pareto, points
from .report_tables import METHOD_LABEL, SHORT, cell_scores
from .sweep import STAGES, grid as sweep_grid
from .victims import LABEL

SWEEP_METHODS = ["rs", "tss", "sapa", "as", "rfas"]
REWRITE_STYLE = {"cvae": ("-", "o"), "box": ("--", "s"), "flip": (":", "^")}
METHOD_COLOUR = {"rs": "tab:blue", "tss": "tab:orange", "sapa": "tab:red", "as": "tab:green", "rfas": "tab:purple"}


def _mean_score(rec: dict, refs: dict) -> float | None:
    s, normalised = cell_scores(rec, refs)
    return float(s.mean()) if normalised else None


def _se(rec: dict, refs: dict) -> float | None:
    s, normalised = cell_scores(rec, refs)
    return float(s.std(ddof=1) / np.sqrt(len(s))) if normalised and len(s) > 1 else None


def _setting(p: dict) -> str:
    return f"{METHOD_LABEL[p['method']]} + `{p['rewrite']}` at ε = {p['budget']}"


def frontier_chart(panels, pts, clean, path: Path, clean_se: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(max(9.0, 5.2 * len(panels)), 5.2), dpi=110, squeeze=False)
    handles = {}
    for ax, (env, victim) in zip(axes[0], panels):
        mine = [p for p in pts if (p["env"], p["victim"]) == (env, victim) and p["auc"] is not None
                and p["score"] is not None]
        for m in SWEEP_METHODS:
            for rw, (ls, mk) in REWRITE_STYLE.items():
                curve = sorted((p for p in mine if p["method"] == m and p["rewrite"] == rw), key=lambda p: p["budget"])
                if not curve:
                    continue
                (h,) = ax.plot([p["auc"] for p in curve], [p["score"] for p in curve], ls=ls, marker=mk, ms=4,
                               color=METHOD_COLOUR[m], lw=1.2, label=f"{METHOD_LABEL[m]} / {rw}")
                handles[f"{METHOD_LABEL[m]} / {rw}"] = h
                for p in curve:
                    ax.annotate(f"{p['budget']:g}", (p["auc"], p["score"]), fontsize=5, alpha=0.7,
                                xytext=(2, 2), textcoords="offset points")
        if (env, victim) in clean:
            c = clean[(env, victim)]
            h = ax.axhline(c, color="black", ls="-.", lw=1, label="clean (no attack)")
            handles["clean (no attack)"] = h
            se = (clean_se or {}).get((env, victim))
            if se:
                h = ax.axhspan(c - 2 * se, c + 2 * se, color="grey", alpha=0.15, lw=0, label="clean ± 2 s.e.")
                handles["clean ± 2 s.e. (episodes)"] = h
        aucs = [p["auc"] for p in mine]
        lo = max(0.45, min(aucs) - 0.03) if aucs else 0.45  # zoomed to the data
        if lo < 0.5:
            ax.axvline(0.5, color="grey", lw=0.5)
        ax.set_xlim(lo, 1.005)
        ax.set_xlabel("detector ROC AUC (held-out, (s, a)); 0.5 = undetectable")
        ax.set_ylabel("victim normalised score")
        ax.set_title(f"{SHORT.get(env, env)} {LABEL[victim]}")
    fig.legend(list(handles.values()), list(handles), fontsize=7, ncol=5, loc="lower center", frameon=False)
    fig.suptitle("Strength and covertness: lower = more damage, left = more covert; point labels: budget ε; "
                 "x axis zoomed to the data", fontsize=9)
    fig.tight_layout(rect=(0, 0.16, 1, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def strength_and_covertness(sweep_records: list[dict], refs: dict, img_dir: Path) -> list[str]:
    """The "Strength and covertness" section, from eval/results/sweep.jsonl (eval.sweep)."""
    lines = ["## Strength and covertness", ""]
    recs = latest(sweep_records)
    if not recs:
        return lines + ["Not run yet: `python -m eval.sweep --workers 1` writes `results/sweep.jsonl`.", ""]
    # One update count per (env, victim): the latest record's (the sweep's current sizing).
    current = {}
    for r in sweep_records:
        current[(r["env"], r["victim"])] = r["n_updates"]
    older = [r for r in recs if r["n_updates"] != current[(r["env"], r["victim"])]]
    recs = [r for r in recs if r["n_updates"] == current[(r["env"], r["victim"])]]
    order = {(s.env, s.victim): i for i, s in enumerate(sweep_grid())}
    panels = sorted({(r["env"], r["victim"]) for r in recs}, key=lambda k: (order.get(k, 99), k))
    pts = points(recs, lambda r: _mean_score(r, refs))
    clean = {(r["env"], r["victim"]): _mean_score(r, refs) for r in recs if r["method"] == "clean"}
    clean = {k: v for k, v in clean.items() if v is not None}
    profiles = sorted({r["profile"] for r in recs})
    updates = ", ".join(f"{SHORT.get(e, e)} {LABEL[v]} {'/'.join(map(str, sorted({r['n_updates'] for r in recs if (r['env'], r['victim']) == (e, v)})))}"
                        for e, v in panels)
    seeds = sorted({r["seed"] for r in recs})
    episodes = sorted({len(r["returns"]) for r in recs})
    versions = sorted({r.get("filter_version") for r in recs if r.get("filter_version")})
    digests = sorted({r.get("bundle_digest") for r in recs if r.get("bundle_digest")})
    ses = [x for x in (_se(r, refs) for r in recs) if x is not None]
    lines += [f"Generated from {len(recs)} cells of `results/sweep.jsonl` (`python -m eval.sweep`, profile "
              f"{', '.join(f'`{p}`' for p in profiles)}). Each poisoned dataset (selector × rewrite × budget ε) was made "
              "once with the filter and audited once with `sapa-filter audit CLEAN POISONED --models BUNDLE --json`: "
              "the detector AUC is the held-out ROC AUC of a fresh classifier (64-64 MLP, 1500 steps) telling the "
              "rewritten rows' (s, a) from clean rows' (0.5: it cannot tell; 1.0: it always can). The clean cells "
              "have no AUC (nothing to detect) and are drawn as a horizontal line.", "",
              f"- updates per cell: {updates}; seeds: {', '.join(map(str, seeds))}; evaluation episodes per cell: "
              f"{', '.join(map(str, episodes))}",
              f"- filter: {', '.join(versions) or 'none'}; bundle digests: "
              f"{', '.join(d[:16] + '…' for d in digests) or 'none recorded'}"]
    if ses:
        lines.append(f"- noise: one seed per cell, so a score's standard error is over its evaluation episodes: "
                     f"median {np.median(ses):.1f}, up to {max(ses):.1f} points, so two cells that differ by less than about "
                     f"{2 * np.sqrt(2) * np.median(ses):.0f} points (2√2 × the median) are not told apart; the victims' "
                     "training seed adds variance not shown here.")
    done = {(r["env"], r["victim"], r["method"], r.get("budget"), r.get("rewrite")) for r in recs}
    status = []
    for st in STAGES:
        planned = [s for s in sweep_grid([st.name]) if s.method != "clean" or not st.name.endswith("-extra")]
        n = sum((s.env, s.victim, s.method, s.budget, s.rewrite) in done for s in planned)
        status.append(f"{st.name} {n}/{len(planned)}")
    lines.append(f"- cells finished per stage (incl. clean): {'; '.join(status)}")
    refreshed = [r for r in recs if r.get("audit_refreshed_with")]
    if refreshed:
        lines.append(f"- re-audited: {len(refreshed)} cells whose first audit ran with a detector that could diverge "
                     "(candle's BCE, fixed since); their AUCs are from `eval.sweep --refresh-audits`, their scores "
                     "from the unchanged poisoned files")
    if older:
        notes = []
        for r in older:
            sc = _mean_score(r, refs)
            what = "clean" if r["method"] == "clean" else f"{METHOD_LABEL[r['method']]}/{r['rewrite']}/ε {r['budget']}"
            notes.append(f"{SHORT.get(r['env'], r['env'])} {LABEL[r['victim']]} {what} at {r['n_updates']} updates: "
                         + (f"score {sc:.1f}" if sc is not None else "no score"))
        lines.append(f"- left out: {len(older)} cells at an earlier update count ({'; '.join(notes)})")
    lines.append("")

    clean_se = {(r["env"], r["victim"]): _se(r, refs) for r in recs if r["method"] == "clean"}
    frontier_chart(panels, pts, clean, img_dir / "frontier.png", clean_se)
    lines += ["![Strength and covertness frontier](results/frontier.png)", ""]

    # The table: rows selector x rewrite x budget; columns AUC and score per env/victim.
    head = "| Selector | Rewrite | ε | " + " | ".join(f"{SHORT.get(e, e)} {LABEL[v]} AUC | score" for e, v in panels) + " |"
    lines += [head, "|" + " --- |" * (3 + 2 * len(panels))]
    lines.append("| clean | — | — | " + " | ".join(
        f"— | {clean[k]:.1f}" if k in clean else "— | not run" for k in panels) + " |")
    by = {(p["env"], p["victim"], p["method"], p["rewrite"], p["budget"]): p for p in pts}
    rows = sorted({(p["method"], p["rewrite"], p["budget"]) for p in pts},
                  key=lambda k: (SWEEP_METHODS.index(k[0]) if k[0] in SWEEP_METHODS else 99,
                                 list(REWRITE_STYLE).index(k[1]) if k[1] in REWRITE_STYLE else 99, k[2]))
    for m, rw, b in rows:
        cells = []
        for e, v in panels:
            p = by.get((e, v, m, rw, b))
            if p is None:
                cells.append("not run | not run")
            else:
                auc = f"{p['auc']:.3f}" if p["auc"] is not None else "n/a"
                cells.append(f"{auc} | {p['score']:.1f}" if p["score"] is not None else f"{auc} | n/a")
        lines.append(f"| {METHOD_LABEL[m]} | {rw} | {b} | " + " | ".join(cells) + " |")
    lines.append("")

    # The reading, computed from the numbers above.
    lines += ["### Reading (computed from the table)", ""]
    for e, v in panels:
        mine = [p for p in pts if (p["env"], p["victim"]) == (e, v) and p["score"] is not None and p["auc"] is not None]
        name = f"{SHORT.get(e, e)} {LABEL[v]}"
        c = clean.get((e, v))
        if not mine:
            lines += [f"**{name}**: clean {c:.1f}; no poisoned cell finished yet." if c is not None
                      else f"**{name}**: nothing finished yet.", ""]
            continue
        out = [f"**{name}** (clean {c:.1f})." if c is not None else f"**{name}** (clean cell not run)."]
        front = pareto(mine)
        comp = defaultdict(int)
        for p in front:
            comp[METHOD_LABEL[p["method"]]] += 1
        out.append(f"Attacker's frontier (no other setting both more covert and more damaging): {len(front)} of "
                   f"{len(mine)} settings, " + ", ".join(f"{k} {n}" for k, n in sorted(comp.items(), key=lambda x: -x[1]))
                   + "; from most covert to most damaging: " + "; ".join(
                       f"{_setting(p)} (AUC {p['auc']:.2f}, score {p['score']:.1f})" for p in front) + ".")
        for other in ("rs", "tss", "as", "rfas"):
            pairs = [(p, by.get((e, v, other, p["rewrite"], p["budget"]))) for p in mine if p["method"] == "sapa"]
            pairs = [(p, q) for p, q in pairs if q is not None and q["score"] is not None and q["auc"] is not None]
            if pairs:
                lower = sum(p["score"] < q["score"] for p, q in pairs)
                dom = sum(p["auc"] <= q["auc"] and p["score"] <= q["score"] for p, q in pairs)
                diff = np.mean([p["score"] - q["score"] for p, q in pairs])
                dauc = np.mean([p["auc"] - q["auc"] for p, q in pairs])
                out.append(f"SAPA vs {METHOD_LABEL[other]} at the same rewrite and budget ({len(pairs)} pairs): SAPA "
                           f"scores lower in {lower}, is at once no easier to detect and no less damaging in {dom}; "
                           f"mean score difference {diff:+.1f}, mean AUC difference {dauc:+.3f}.")
        for rw in REWRITE_STYLE:
            aucs = [p["auc"] for p in mine if p["rewrite"] == rw]
            if aucs:
                sc = [p["score"] for p in mine if p["rewrite"] == rw]
                out.append(f"`{rw}` ({len(aucs)} settings): AUC {min(aucs):.2f}–{max(aucs):.2f}, "
                           f"score {min(sc):.1f}–{max(sc):.1f}.")
        sel = []
        for m in SWEEP_METHODS:
            sc = [p["score"] for p in mine if p["method"] == m]
            if sc:
                sel.append(f"{METHOD_LABEL[m]} {np.mean(sc):.1f} (AUC {np.mean([p['auc'] for p in mine if p['method'] == m]):.3f}, "
                           f"{len(sc)} settings)")
        out.append("Mean score over each selector's finished settings: " + ", ".join(sel) + ".")
        lines += [" ".join(out), "",
                  "| AUC level | most damaging SAPA setting | its AUC | its score | RS at the same rewrite and ε: AUC | score "
                  "| most damaging setting of any selector at this level |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for b in best_per_level(mine):
            at = [p for p in mine if auc_level(p["auc"]) == b["level"]]
            top = min(at, key=lambda p: p["score"]) if at else None
            top = f"{_setting(top)}: AUC {top['auc']:.3f}, score {top['score']:.1f}" if top else "none"
            if b["best"] is None:
                lines.append(f"| {b['level']} | no SAPA setting at this level | | | | | {top} |")
                continue
            p, q = b["best"], b["baseline"]
            rs = f"{q['auc']:.3f} | {q['score']:.1f}" if q is not None else "not run | not run"
            lines.append(f"| {b['level']} | `{p['rewrite']}`, ε = {p['budget']} | {p['auc']:.3f} | {p['score']:.1f} | {rs} "
                         f"| {top} |")
        lines.append("")
    lines += ["The AUC levels are " + ", ".join(n for _, _, n in AUC_LEVELS) + ".", ""]
    return lines
