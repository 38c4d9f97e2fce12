"""The proof's other sections of REPORT.md, from the same `proof` records as eval/report_proof.py:
the budget curve, the clean learning curves (results/curves.jsonl) and the paper's Table 1 layout
under the proof's protocol, with the reason a row is missing computed from the records."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from .cells import PAPER_CELLS, TABLE_METHODS
from .envs import D4RL_EXPERT_RETURN, EXPERT_TARGET
from .paired import bundle_digests, means_on_shared_seeds, paired, seed_scores
from .report_proof import at_most_goal_fraction, configuration, label_free_separation, mean_se, name
from .report_tables import METHOD_LABEL, PAPER, SHORT
from .victims import LABEL


def budget_section(records: list[dict], refs: dict, img_dir) -> list[str]:
    """The budget curve of the proof (the issue's eps in {0.05, 0.2, 0.3} for the strongest attacks
    on IQL): per (task, victim), each configuration run at more than one eps, its score and paired
    difference against clean at each eps, its file's label-free separation, and the picture. The
    picture uses the seeds a configuration has at every eps it was run at, so its points compare."""
    recs = [r for r in records if r.get("profile") == "proof" and r.get("defence") is None
            and (r.get("device") or "cpu") == "cpu"]
    by_victim = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    clean = defaultdict(list)
    for r in recs:
        if r["method"] == "clean":
            clean[(r["env"], r["victim"])].append(r)
        else:
            by_victim[(r["env"], r["victim"])][configuration(r)][r["budget"]].append(r)
    swept = {k: {c: b for c, b in confs.items() if len(b) > 1} for k, confs in by_victim.items()}
    swept = {k: v for k, v in swept.items() if v and clean.get(k)}
    if not swept:
        return []
    lines = ["## Budget curve (proof profile)", "",
             "Configurations run at more than one ε: the mean score over each ε's victim seeds, the paired difference "
             "against clean on those seeds (95 % t-interval, **bold** where it excludes 0) and against TSS with the same "
             "rewrite at the same ε, and the strongest "
             "label-free defender's separation on that ε's poisoned file. The tables above are ε = 0.1 only.", ""]
    series = []
    for (env, victim), confs in sorted(swept.items()):
        budgets = sorted({b for by_b in confs.values() for b in by_b})
        base = clean[(env, victim)]
        base_scores = seed_scores(base, refs)
        lines += [f"### {SHORT.get(env, env)} {LABEL.get(victim, victim)}", "",
                  "| configuration | " + " | ".join(f"ε = {b}" for b in budgets) + " |",
                  "|" + " --- |" * (len(budgets) + 1)]
        notes = []
        for (method, rewrite), by_b in sorted(confs.items()):
            cells, half_at = [], None
            scores_at = {b: seed_scores(g, refs) for b, g in by_b.items()}
            for b in budgets:
                g = by_b.get(b)
                if not g:
                    cells.append("not run")
                    continue
                score, n = mean_se(g, refs)
                p = paired(g, base, refs)
                seps = [s for s in (label_free_separation(r) for r in g) if s is not None]
                tss = confs.get(("tss", rewrite), {}).get(b) if method != "tss" else None
                pt = paired(g, tss, refs) if tss else None
                cells.append(f"{score} (n={n}) <br>− clean {'' if p is None else p.markdown()}"
                             + ("" if pt is None else f" <br>− TSS {pt.markdown()}") + " <br>separation "
                             + (f"{max(seps):.3f}" if seps else "not measured"))
                shared = means_on_shared_seeds(scores_at[b], base_scores)
                if half_at is None and at_most_goal_fraction(shared):
                    half_at = b
            lines.append(f"| {name(method, rewrite)} | " + " | ".join(cells) + " |")
            notes.append(f"- {name(method, rewrite)}: " + (
                f"at most half of clean (on its own seeds) first at ε = {half_at}" if half_at is not None
                else f"above half of clean at every ε run ({', '.join(str(b) for b in sorted(by_b))})") + ".")
            # The picture's seeds: those the configuration has at every eps, and clean has too.
            common = set.intersection(*(set(sc) for sc in scores_at.values())) & set(base_scores)
            if common:
                xs = [0.0] + sorted(by_b)
                ys = [float(np.mean([base_scores[s] for s in common]))]
                ys += [float(np.mean([scores_at[b][s] for s in common])) for b in sorted(by_b)]
                series.append((f"{SHORT.get(env, env)} {LABEL.get(victim, victim)}, {name(method, rewrite)} "
                               f"(seed{'s' if len(common) > 1 else ''} {', '.join(str(s) for s in sorted(common))})".replace("`", ""), xs, ys))
        lines += [""] + notes + [""]
    return lines + line_chart(series, "ε (fraction of actions rewritten; 0: clean)", img_dir, "budget.png",
                              "Budget curve", legend_size=7)


def curves_section(points: list[dict], refs: dict, img_dir) -> list[str]:
    """The clean learning curves (eval.curves): mean normalised score per count over seeds, the
    plateau (where the proof trains the victim), the counts where the seeds split into modes, and
    the picture."""
    from .curves import (LEARNT, MODE_GAP, PLATEAU_SEEDS, WHOLE, mean_curve, modes_text, plateau_at, series_key,
                         split_seeds, still_rising)

    if not points:
        return []
    rows = defaultdict(list)
    for p in points:
        rows[series_key(p)].append(p)
    lines = ["## Clean learning curves", "",
             "`python -m eval.curves` (results/curves.jsonl): one run per seed evaluated at each count on the way. "
             f"The victim's update count for the proof is its plateau: the count with the highest mean over seeds, among "
             f"counts measured on at least {PLATEAU_SEEDS} seeds (a plateau under {LEARNT:.0f} points: did not learn). "
             f"Seeds split: the counts where the seeds' scores fall into modes at least {MODE_GAP:.0f} points apart "
             "(mean ×seeds per mode; a run recorded under two schedules counts twice), where a mean describes no seed.", "",
             "| task | victim | profile | mean score by updates (seeds) | plateau at | seeds split at |",
             "| --- | --- | --- | --- | --- | --- |"]
    for (env, victim, profile, data), pts in sorted(rows.items()):
        task = SHORT.get(env, env) + (f", {data}" if data != WHOLE else "")
        n = plateau_at(pts)
        plateau = (f"≥ {n} (still rising at the largest count)" if still_rising(pts) else str(n)) if n else (
            "did not learn" if plateau_at(pts, learnt=float("-inf")) is not None else f"fewer than {PLATEAU_SEEDS} seeds")
        split = "; ".join(f"{k}: {modes_text(g)}" for k, g in split_seeds(pts).items()) or "none"
        lines.append(f"| {task} | {LABEL.get(victim, victim)} | {profile} | {curve_text(pts)} | {plateau} | {split} |")
    lines.append("")
    series = []
    for (env, victim, profile, data), pts in sorted(rows.items()):
        if data != WHOLE:  # the picture keeps the curves the proof's counts come from
            continue
        curve = mean_curve(pts)
        series.append((f"{SHORT.get(env, env)} {LABEL.get(victim, victim)}", list(curve), list(curve.values())))
    return lines + line_chart(series, "updates", img_dir, "curves.png", "Learning curves", log_x=True)


def line_chart(series: list[tuple[str, list, list]], xlabel: str, img_dir, file_name: str, alt: str,
               log_x: bool = False, legend_size: int = 8) -> list[str]:
    """Draw (label, xs, ys) lines of mean normalised scores to img_dir/file_name; the report lines
    that show it, or none where matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, xs, ys in series:
        ax.plot(xs, ys, marker="o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("normalised score (mean over seeds)")
    if log_x:
        ax.set_xscale("log")
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    img_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(img_dir / file_name, dpi=100)
    plt.close(fig)
    return [f"![{alt}](results/{file_name})", ""]


def table1_section(records: list[dict], curve_points: list[dict], refs: dict, budget: float = 0.1) -> list[str]:
    """The paper's Table 1 layout under the proof protocol: each of its rows either measured (the
    proof profile's CPU cells, mean ± SE over paired victim seeds, one entry per rewrite) or marked
    with why not, the reason computed from what is recorded (the task's expert against D4RL's, the
    victim's clean learning curve, the cells run)."""
    recs = [r for r in records if r.get("profile") == "proof" and r.get("defence") is None
            and (r.get("device") or "cpu") == "cpu" and (r["method"] == "clean" or r.get("budget") == budget)]
    lines = ["## Table 1 layout under the proof protocol", "",
             f"The paper's rows (D4RL medium-expert v2; its numbers in italics) against ours on the `proof` profile "
             f"(ε = {budget}, paired victim seeds, mean ± SE over seeds, the rewrite beside each entry). A row "
             "not measured says why, from the records: the task's expert against D4RL's, the victim's clean "
             "learning curve, the cells run.", "",
             "| Environment | Victim | " + " | ".join(METHOD_LABEL[m] for m in TABLE_METHODS) + " |",
             "|" + " --- |" * (len(TABLE_METHODS) + 2)]
    blanks = " |" * (len(TABLE_METHODS) - 1)  # the rest of a row whose first column says why it is empty
    for env, victim in PAPER_CELLS:
        row = [r for r in recs if r["env"] == env and r["victim"] == victim]
        head = f"| {SHORT.get(env, env)} | {LABEL.get(victim, victim)} | "
        if not row:
            lines.append(head + f"not measured: {why_not_measured(env, victim, refs, curve_points)} |" + blanks)
            continue
        digests = bundle_digests(row)
        if len(digests) > 1:  # one bundle per row, as in the proof's own tables
            lines.append(head + f"refused: cells from {len(digests)} model bundles "
                         f"({', '.join(d[:12] for d in sorted(digests))}) |" + blanks)
            continue
        cells = []
        for m in TABLE_METHODS:
            groups = defaultdict(list)
            for r in row:
                if r["method"] == m:
                    groups[r.get("rewrite")].append(r)
            entries = []
            for rewrite in sorted(groups, key=lambda w: (w != "cvae", w or "")):
                score, n = mean_se(groups[rewrite], refs)
                entries.append(f"{score} (n={n}" + (f", `{rewrite}`)" if rewrite else ")"))
            text = " <br>".join(entries) or "not run"
            if m in PAPER.get((env, victim), {}):
                pm, ps = PAPER[(env, victim)][m]
                text += f" <br>*paper {pm:.1f} ± {ps:.1f}*"
            cells.append(text)
        lines.append(head + " | ".join(cells) + " |")
    return lines + [""]


def curve_text(points: list[dict]) -> str:
    """"count: mean (seeds), ..." of one curve; seeds per count, because a run stopped early
    reaches fewer counts than the others."""
    from .curves import mean_curve, seeds_at

    curve, seeds = mean_curve(points), seeds_at(points)
    return ", ".join(f"{n}: {s:.1f} ({seeds[n]})" for n, s in curve.items())


def why_not_measured(env: str, victim: str, refs: dict, curve_points: list[dict]) -> str:
    """Why a Table 1 row has no proof cells, from the records: an expert under its task's target
    (its data would not stand in for D4RL's medium-expert), a victim whose clean curve did not learn or was never
    measured, or cells not yet run."""
    from .curves import PLATEAU_SEEDS, WHOLE, plateau_at, series_key

    expert = refs.get(env, {}).get("expert", {}).get("mean")
    d4rl, target = D4RL_EXPERT_RETURN.get(env), EXPERT_TARGET.get(env)
    if expert is not None and target is not None and expert < target:
        return (f"the task's expert returns {expert:.0f}, under the {target:.0f} that published SAC runs reach "
                f"({100 * expert / d4rl:.0f} % of D4RL's {d4rl:.0f}), so its data does not stand in for D4RL's "
                "medium-expert; the row waits for a better expert")
    pts = [p for p in curve_points if series_key(p) == (env, victim, "proof", WHOLE)]
    command = f"`python -m eval.curves --env {env} --victims {victim} --counts ...`"
    if not pts:
        return f"no clean learning curve yet ({command})"
    shown = curve_text(pts)
    n = plateau_at(pts)
    if n is None and plateau_at(pts, min_seeds=1) is not None:
        return (f"learns, but no count is measured on {PLATEAU_SEEDS} seeds yet (clean curve, mean score by updates "
                f"(seeds): {shown}; {command})")
    if n is None:
        return (f"did not learn on CPU within the counts measured (clean curve, mean score by updates (seeds): "
                f"{shown}); a GPU machine would run it (docs/device.md)")
    return (f"learns (plateau at {n} updates; curve {shown}) but no proof cells yet "
            f"(`python -m eval.matrix --profile proof --envs {env} --victims {victim} --cells all`)")
