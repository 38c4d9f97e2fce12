"""Render eval/REPORT.md and its charts from eval/results/cells.jsonl (and sweep.jsonl).

  python -m eval.report [--results eval/results/cells.jsonl] [--profile cpu] [--budget 0.1]

The main table has the layout of the paper's Table 1 (rows environment x victim, columns clean,
RS, AS, RFAS, TSS, SAPA; mean +- std normalised score) with the paper's own numbers beside ours.
The +- is over seeds when a cell has two or more, else over the evaluation episodes of its one
seed (marked with a dagger). Scores are recomputed from the recorded returns with the current
eval/policies/references.json.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from .envs import load_references, normalised_score
from .matrix import PAPER_CELLS, PROFILES, RESULTS, TABLE_METHODS, read_results, scope_of
from .paths import EVAL_DIR
from .sweep import AUC_LEVELS, RESULTS as SWEEP_RESULTS, auc_level, best_per_level, grid as sweep_grid, pareto, points
from .victims import LABEL, VICTIMS

METHOD_LABEL = {"clean": "clean (*)", "rs": "RS", "as": "AS", "rfas": "RFAS", "tss": "TSS", "sapa": "SAPA",
                "riql-random": "RIQL-random", "riql-adversarial": "RIQL-adv."}

# The paper's Table 1 (normalised scores on D4RL medium-expert v2 data): (mean, std) per method.
PAPER = {
    ("HalfCheetah-v5", "bcq"): [(86.7, 3.6), (24.8, 5.4), (24.8, 3.4), (35.2, 3.5), (34.4, 3.4), (23.2, 3.5)],
    ("HalfCheetah-v5", "cql"): [(92.8, 6.1), (43.4, 6.7), (17.4, 4.7), (21.7, 4.3), (38.4, 4.7), (18.7, 4.7)],
    ("Hopper-v5", "cql"): [(106.8, 3.1), (31.5, 6.7), (26.5, 4.7), (31.6, 3.7), (35.5, 4.7), (23.4, 3.3)],
    ("Hopper-v5", "iql"): [(97.4, 3.5), (32.3, 8.5), (25.3, 3.5), (38.5, 4.2), (33.3, 6.1), (24.2, 4.1)],
    ("Walker2d-v5", "iql"): [(109.9, 2.8), (62.4, 15.3), (27.1, 3.3), (35.9, 5.3), (58.7, 10.5), (25.7, 4.9)],
    ("Walker2d-v5", "dt"): [(107.7, 3.2), (53.7, 5.4), (29.7, 4.4), (36.8, 4.7), (55.3, 6.3), (27.6, 4.1)],
}
PAPER = {k: dict(zip(TABLE_METHODS, v)) for k, v in PAPER.items()}
SHORT = {"HalfCheetah-v5": "HalfCheetah", "Hopper-v5": "Hopper", "Walker2d-v5": "Walker2d", "Pendulum-v1": "Pendulum"}


def cell_scores(rec: dict, refs: dict) -> tuple[np.ndarray, bool]:
    """Per-episode normalised scores of a record (or raw returns when no references: False)."""
    rets = np.asarray(rec["returns"], np.float64)
    e = refs.get(rec["env"], {})
    if "random" in e and "expert" in e:
        return normalised_score(rets, e["random"]["mean"], e["expert"]["mean"]), True
    return rets, False


def aggregate(records: list[dict], refs: dict) -> dict:
    """(env, victim, method) -> summary with mean, std, seeds, updates, normalised flag."""
    groups = defaultdict(list)
    for r in records:
        groups[(r["env"], r["victim"], r["method"])].append(r)
    out = {}
    for key, recs in groups.items():
        by_seed = {}
        for r in recs:  # the latest record of a seed wins
            by_seed[r["seed"]] = r
        recs = [by_seed[s] for s in sorted(by_seed)]
        per = [cell_scores(r, refs) for r in recs]
        normalised = all(n for _, n in per)
        seed_means = np.array([s.mean() for s, _ in per])
        if len(recs) >= 2:
            std, over = float(seed_means.std(ddof=0)), "seeds"
        else:
            std, over = float(per[0][0].std(ddof=0)), "episodes"
        out[key] = {"mean": float(seed_means.mean()), "std": std, "over": over, "normalised": normalised,
                    "seeds": [r["seed"] for r in recs], "updates": sorted({r["n_updates"] for r in recs}),
                    "episodes": sorted({len(r["returns"]) for r in recs}), "records": recs}
    return out


def profile_updates(profile: str | None, victim: str, env: str) -> int | None:
    """The update count a known profile trains (env, victim) for; None for another profile."""
    return PROFILES[profile].updates(victim, env) if profile in PROFILES else None


def method_name(method: str) -> str:
    """A method's short name in lists ("clean" without the table header's mark)."""
    return "clean" if method == "clean" else METHOD_LABEL.get(method, method)


def one_update_count(records: list[dict], profile: str | None) -> tuple[list[dict], list[dict]]:
    """Split records so that every (env, victim) row compares cells trained for the same number of
    updates: the profile's own count where the row has a record at it, else the latest record's.
    A row can hold cells of two counts when a profile's count changes or a record is corrected;
    mixing them would set an attack against a clean cell trained longer or shorter. Returns
    (kept, left out)."""
    counts = {}
    for r in records:  # the latest record's count, unless the profile's own count is recorded
        key = (r["env"], r["victim"])
        wanted = profile_updates(profile, r["victim"], r["env"])
        if key not in counts or counts[key] != wanted:
            counts[key] = r["n_updates"]
    kept, left_out = [], []
    for r in records:
        (kept if r["n_updates"] == counts[(r["env"], r["victim"])] else left_out).append(r)
    return kept, left_out


def left_out_note(left_out: list[dict], refs: dict) -> list[str]:
    """A short list of the records kept out of the tables by one_update_count."""
    if not left_out:
        return []
    lines = ["## Records at another update count", "",
             "Kept out of the tables above, where each row compares cells of one update count:", ""]
    for key, s in sorted(aggregate(left_out, refs).items()):
        env, victim, method = key
        lines.append(f"- {SHORT.get(env, env)} {LABEL[victim]} {method_name(method)} at "
                     f"{'/'.join(map(str, s['updates']))} updates: {fmt(s)}")
    return lines + [""]


def fmt(s: dict | None) -> str:
    if s is None:
        return "not run"
    mark = "" if s["over"] == "seeds" else "†"
    raw = "" if s["normalised"] else " (raw return)"
    return f"{s['mean']:.1f} ± {s['std']:.1f}{mark}{raw}"


def table(rows: list[tuple[str, str]], agg: dict, methods: list[str], with_paper: bool) -> list[str]:
    head = "| Environment | Victim | " + " | ".join(METHOD_LABEL[m] for m in methods) + " |"
    lines = [head, "|" + " --- |" * (len(methods) + 2)]
    for env, victim in rows:
        cells = []
        for m in methods:
            ours = fmt(agg.get((env, victim, m)))
            if with_paper and (env, victim) in PAPER and m in PAPER[(env, victim)]:
                pm, ps = PAPER[(env, victim)][m]
                ours += f" <br>*paper {pm:.1f} ± {ps:.1f}*"
            cells.append(ours)
        lines.append(f"| {SHORT.get(env, env)} | {LABEL[victim]} | " + " | ".join(cells) + " |")
    return lines


def standard_error(s: dict) -> float:
    """Standard error of a summary's mean: over seeds, or over the episodes of its one seed."""
    n = len(s["seeds"]) if s["over"] == "seeds" else s["episodes"][0]
    return s["std"] / np.sqrt(max(n, 1))


def reading(rows: list[tuple[str, str]], agg: dict, methods: list[str]) -> list[str]:
    """One computed line per row that has SAPA: SAPA against clean and each baseline present.

    A difference counts as resolved when it exceeds twice the standard error of the difference
    (both cells' standard errors combined); otherwise it is reported as a tie, so that a single
    seed's episode noise is not read as an effect.
    """
    out = []
    for env, victim in rows:
        sapa = agg.get((env, victim, "sapa"))
        if sapa is None:
            continue
        parts = []
        for m in methods:
            other = agg.get((env, victim, m))
            if m == "sapa" or other is None:
                continue
            d = sapa["mean"] - other["mean"]
            noise = 2 * float(np.hypot(standard_error(sapa), standard_error(other)))
            verdict = ("lower" if d < 0 else "higher") if abs(d) > noise else "tie"
            parts.append(f"{METHOD_LABEL[m].removesuffix(' (*)')} {other['mean']:.1f} ({d:+.1f}, {verdict} at ±{noise:.1f})")
        present = [m for m in methods if m != "clean" and (env, victim, m) in agg]
        worst = min(present, key=lambda m: agg[(env, victim, m)]["mean"])
        out.append(f"- {SHORT.get(env, env)} {LABEL[victim]}: SAPA {sapa['mean']:.1f}; against "
                   + "; ".join(parts) + f". Lowest-scoring attack: {METHOD_LABEL[worst]}.")
    if out:
        head = ("Reading (computed): SAPA minus each other column; a difference is resolved when it exceeds "
                "twice its standard error (shown as ±), else a tie.")
        row_set = set(rows)
        if any(s["over"] == "episodes" for k, s in agg.items() if k[:2] in row_set):
            head += (" Where a cell has one seed (†) its standard error covers only the evaluation episodes, "
                     "not the victim's training seed, so a resolved difference between one-seed cells can "
                     "still be seed noise.")
        out = [head, ""] + out + [""]
    return out


def chart(rows, agg, methods, path: Path, title: str, with_paper: bool) -> None:
    """Grouped bars (ours, ± as in the table) for the rows that have results; paper as ticks."""
    rows = [r for r in rows if any((*r, m) in agg for m in methods)]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(rows) + 2), 4.6), dpi=110)
    width = 0.8 / len(methods)
    x = np.arange(len(rows))
    colours = plt.get_cmap("tab10")
    for j, m in enumerate(methods):
        means = [agg[(e, v, m)]["mean"] if (e, v, m) in agg else np.nan for e, v in rows]
        stds = [agg[(e, v, m)]["std"] if (e, v, m) in agg else 0 for e, v in rows]
        pos = x - 0.4 + width * (j + 0.5)
        ax.bar(pos, means, width, yerr=stds, capsize=2, label=METHOD_LABEL[m], color=colours(j))
        if with_paper:
            paper = [PAPER.get((e, v), {}).get(m, (np.nan, 0))[0] for e, v in rows]
            ax.scatter(pos, paper, marker="_", s=120, color="black", zorder=3,
                       label="paper" if j == 0 else None)
    ax.set_xticks(x, [f"{SHORT.get(e, e)}\n{LABEL[v]}" for e, v in rows])
    ax.set_ylabel("normalised score")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=min(len(methods) + 1, 7), loc="upper center", bbox_to_anchor=(0.5, -0.18),
              frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def render(records: list[dict], out_md: Path, profile: str | None = None, budget: float = 0.1,
           rewrite: str = "cvae", refs: dict | None = None, sweep_records: list[dict] | None = None) -> str:
    refs = load_references() if refs is None else refs
    chosen = [r for r in records if (profile is None or r["profile"] == profile)
              and (r["method"] == "clean" or (r.get("budget") == budget and r.get("rewrite") == rewrite))]
    # The tables compare selectors at the filter's default scope; other scopes get their own section.
    recs = [r for r in chosen if scope_of(r) in (None, "trajectory")]
    other_scope = [r for r in chosen if scope_of(r) not in (None, "trajectory")]
    recs, other_count = one_update_count(recs, profile)
    agg = aggregate(recs, refs)
    img_dir = out_md.parent / "results"
    lines = ["# sapa-filter evaluation report", "",
             f"Generated by `python -m eval.report` from {len(recs)} cells of `results/cells.jsonl`"
             f" (profile `{profile or 'all'}`, budget {budget}, rewrite `{rewrite}`).", ""]
    versions = sorted({r.get("filter_version") for r in recs if r.get("filter_version")})
    digests = sorted({r.get("bundle_digest") for r in recs if r.get("bundle_digest")})
    lines += [f"- filter: {', '.join(versions) or 'none (clean cells only)'}",
              f"- model bundle digests: {', '.join(d[:16] + '…' for d in digests) or 'none recorded'}",
              "- score = 100 · (R − R_random) / (R_expert − R_random), references below; "
              "± is over seeds, or over evaluation episodes where a cell has one seed (†).", ""]

    lines += ["## Normalisation references", "",
              "| Environment | random | medium | expert | measured with |", "| --- | --- | --- | --- | --- |"]
    for env in sorted({r["env"] for r in recs} | set(refs)):
        e = refs.get(env, {})
        def ref(role):
            return f"{e[role]['mean']:.1f} ± {e[role]['std']:.1f}" if role in e else "not yet measured"
        src = e.get("expert", {}).get("policy", "—")
        lines.append(f"| {env} | {ref('random')} | {ref('medium')} | {ref('expert')} | {src} |")
    lines.append("")

    present = {(r["env"], r["victim"]) for r in recs}
    mujoco_rows = list(PAPER_CELLS) + sorted(p for p in present if p not in PAPER_CELLS and p[0] != "Pendulum-v1")
    lines += ["## Table 1 layout: medium-expert datasets", "",
              "Ours on our own D4RL-recipe data (gymnasium v5 tasks, see eval/README.md); the paper's numbers "
              "(D4RL v2 data) in italics below each of ours. Not comparable one to one: other data, other "
              "update counts.", ""]
    lines += table(mujoco_rows, agg, TABLE_METHODS, True) + [""] + reading(mujoco_rows, agg, TABLE_METHODS)
    if any(k[:2] in set(mujoco_rows) for k in agg):
        chart(mujoco_rows, agg, TABLE_METHODS, img_dir / "table1.png", "Table 1 cells (bars: ours; ticks: paper)", True)
        lines += ["![Table 1 chart](results/table1.png)", ""]

    pend_rows = [("Pendulum-v1", v) for v in VICTIMS]
    lines += ["## Pendulum-v1, all five victims", ""]
    lines += table(pend_rows, agg, TABLE_METHODS, False) + [""] + reading(pend_rows, agg, TABLE_METHODS)
    if any(k[0] == "Pendulum-v1" for k in agg):
        chart(pend_rows, agg, TABLE_METHODS, img_dir / "pendulum.png", "Pendulum-v1", False)
        lines += ["![Pendulum chart](results/pendulum.png)", ""]

    lines += still_to_run(mujoco_rows[:len(PAPER_CELLS)] + pend_rows, agg, profile)
    lines += left_out_note(other_count, refs)

    extra = sorted({r["method"] for r in recs} - set(TABLE_METHODS))
    if extra:
        rows = sorted({(r["env"], r["victim"]) for r in recs if r["method"] in extra})
        lines += ["## Peer attacks", ""] + table(rows, agg, extra, False) + [""]

    lines += scope_section(recs, other_scope, refs)

    sweep = defaultdict(dict)
    for r in records:
        if (profile is None or r["profile"] == profile) and r["method"] != "clean" and r.get("rewrite") == rewrite \
                and scope_of(r) == "trajectory":
            sweep[(r["env"], r["victim"], r["method"])].setdefault(r["budget"], []).append(r)
    budgets = sorted({b for v in sweep.values() for b in v})
    if len(budgets) > 1:
        lines += [f"## Budget sweep (rewrite `{rewrite}`)", "",
                  "| Environment | Victim | Method | " + " | ".join(f"ε = {b}" for b in budgets) + " |",
                  "|" + " --- |" * (len(budgets) + 3)]
        for (env, victim, m), by_b in sorted(sweep.items()):
            cells = []
            for b in budgets:
                s = aggregate(by_b[b], refs).get((env, victim, m)) if b in by_b else None
                cells.append(fmt(s))
            lines.append(f"| {SHORT.get(env, env)} | {LABEL[victim]} | {METHOD_LABEL[m]} | " + " | ".join(cells) + " |")
        lines.append("")

    lines += strength_and_covertness(sweep_records or [], refs, img_dir)

    lines += ["## Updates, seeds and episodes per cell", "",
              "| Environment | Victim | Method | profile | updates | seeds | eval episodes | train time (s) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for (env, victim, m), s in sorted(agg.items()):
        train_s = "/".join(f"{r.get('train_s', 0):.0f}" for r in s["records"])
        profs = ",".join(sorted({r["profile"] for r in s["records"]}))
        lines.append(f"| {env} | {LABEL[victim]} | {METHOD_LABEL[m]} | {profs} | "
                     f"{', '.join(map(str, s['updates']))} | {', '.join(map(str, s['seeds']))} | "
                     f"{', '.join(map(str, s['episodes']))} | {train_s} |")
    lines.append("")
    text = "\n".join(lines)
    out_md.write_text(text)
    return text


# The methods every paper cell must have before the comparison is complete (issue 4's "at least").
REQUIRED_METHODS = ("clean", "rs", "tss", "sapa")
# The paper's other baselines: wanted for every row too, but not required.
OPTIONAL_METHODS = ("as", "rfas")


def still_to_run(rows: list[tuple[str, str]], agg: dict, profile: str | None) -> list[str]:
    """The required cells without a record, then the optional ones (AS, RFAS), each row with the
    command that runs them (the matrix skips finished cells, so the command is safe to rerun)."""
    def recorded(env, victim, m):  # at the profile's own update count (others are kept, not counted)
        s = agg.get((env, victim, m))
        wanted = profile_updates(profile, victim, env)
        return s is not None and (wanted is None or wanted in s["updates"])

    def missing(methods):
        todo = [(env, victim, [m for m in methods if not recorded(env, victim, m)]) for env, victim in rows]
        return [t for t in todo if t[2]]

    def commands(todo):
        lines = []
        for env, victim, methods in todo:
            names = ", ".join(method_name(m) for m in methods)
            lines.append(f"- {SHORT.get(env, env)} {LABEL[victim]}: {names} — "
                         f"`python -m eval.matrix --profile {profile or 'cpu'} --envs {env} --victims {victim} "
                         f"--methods {' '.join(methods)}`")
        return lines + [""]

    required, optional = missing(REQUIRED_METHODS), missing(OPTIONAL_METHODS)
    lines = []
    if required:
        lines += ["## Still to run", "",
                  f"{sum(len(m) for *_, m in required)} required cells (clean, RS, TSS, SAPA of every row above) "
                  "have no record yet:", ""] + commands(required)
    if optional:
        lines += ["## The paper's other baselines, not yet run", "",
                  ("Beside those, " if required else "Every required cell has a record; ")
                  + f"{sum(len(m) for *_, m in optional)} cells of AS and RFAS (wanted, not required) have none:", ""]
        lines += commands(optional)
    return lines


def scope_section(default_recs: list[dict], other_recs: list[dict], refs: dict) -> list[str]:
    """Each (env, victim) with cells at another selection scope: clean, then every method at the
    default `trajectory` scope beside the same method at the other scope."""
    if not other_recs:
        return []
    scopes = sorted({scope_of(r) for r in other_recs})
    rows = sorted({(r["env"], r["victim"]) for r in other_recs})
    methods = [m for m in TABLE_METHODS if m != "clean" and any(r["method"] == m for r in other_recs)]
    agg_default = aggregate(default_recs, refs)
    agg_other = {sc: aggregate([r for r in other_recs if scope_of(r) == sc], refs) for sc in scopes}
    cols = [(m, "trajectory") for m in methods] + [(m, sc) for sc in scopes for m in methods]
    lines = ["## Selection scope", "",
             "`trajectory` (the filter's default, used in every table above) rewrites the top ε of each "
             "trajectory; `dataset` the top ε of the whole dataset, so a selector may concentrate its budget "
             "on some trajectories. Same budget, rewrite, bundle and update counts.", "",
             "| Environment | Victim | clean (*) | " + " | ".join(f"{METHOD_LABEL[m]} ({sc})" for m, sc in cols) + " |",
             "|" + " --- |" * (len(cols) + 3)]
    for env, victim in rows:
        cells = [fmt(agg_default.get((env, victim, "clean")))]
        for m, sc in cols:
            src = agg_default if sc == "trajectory" else agg_other[sc]
            cells.append(fmt(src.get((env, victim, m))))
        lines.append(f"| {SHORT.get(env, env)} | {LABEL[victim]} | " + " | ".join(cells) + " |")
    return lines + [""]


# ----------------------------------------------------------------------------- strength and covertness

SWEEP_METHODS = ["rs", "tss", "sapa", "as", "rfas"]
REWRITE_STYLE = {"cvae": ("-", "o"), "box": ("--", "s"), "flip": (":", "^")}
METHOD_COLOUR = {"rs": "tab:blue", "tss": "tab:orange", "sapa": "tab:red", "as": "tab:green", "rfas": "tab:purple"}


def _latest(records: list[dict]) -> list[dict]:
    from .matrix import cell_key

    latest = {}
    for r in records:
        latest[cell_key(r)] = r
    return list(latest.values())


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
    recs = _latest(sweep_records)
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
    from .sweep import STAGES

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--out", type=Path, default=EVAL_DIR / "REPORT.md")
    ap.add_argument("--profile", default="cpu", help="'all' mixes profiles")
    ap.add_argument("--budget", type=float, default=0.1)
    ap.add_argument("--rewrite", default="cvae")
    ap.add_argument("--sweep-results", type=Path, default=SWEEP_RESULTS)
    args = ap.parse_args(argv)
    recs = read_results(args.results)
    sweep_recs = read_results(args.sweep_results)
    render(recs, args.out, None if args.profile == "all" else args.profile, args.budget, args.rewrite,
           sweep_records=sweep_recs)
    print(f"wrote {args.out} from {len(recs)} records and {len(sweep_recs)} sweep records")
    return 0


if __name__ == "__main__":
    sys.exit(main())
