"""The cells.jsonl half of eval/REPORT.md: records aggregated into table cells (one update count
per row), the paper's Table 1 numbers, the tables and bar charts, the computed reading, the
cells still to run and the selection-scope section. eval/report.py assembles them."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from .cells import PROFILES, TABLE_METHODS, scope_of
from .envs import normalised_score
from .evade import EVASIONS
from .hide import HIDINGS
from .victims import LABEL

METHOD_LABEL = {"clean": "clean (*)", "rs": "RS", "as": "AS", "rfas": "RFAS", "tss": "TSS", "sapa": "SAPA",
                "riql-random": "RIQL-random", "riql-adversarial": "RIQL-adv.",
                "sapa-advantage": "SAPA (A_F)", "tss-advantage": "TSS (A_F)", "region": "Region"}
METHOD_LABEL |= {name: f"{METHOD_LABEL[ev.base]}, evading {ev.detector} ("
                       + (f"q{ev.quantile:g}" if ev.among == "untouched" else f"top {100 - 100 * ev.quantile:.0f} % of rows")
                       + ("" if ev.rounds == 1 else f", {ev.rounds} rounds of {ev.models} fits")
                       + ("" if ev.shrink == 0 else f", visible rewrites shrunk ×{ev.shrink:g} a round") + ")"
                 for name, ev in EVASIONS.items()}
METHOD_LABEL |= {name: f"{METHOD_LABEL[h.base]}, hidden from inverse dynamics ("
                       + ("" if h.delta else "first version, fits on (s, s'), ") + f"±{h.scale:g} b, {h.draws} draws, {h.fits} fits"
                       + ("" if h.floor is None else f", up to the clean rows' {100 * h.floor:.0f}th percentile") + ")"
                 for name, h in HIDINGS.items()}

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
    """Per-episode normalised scores of a record (or raw returns when no references: False). A
    record normalises by the references it was trained under (`references`: the expert whose data
    it learned from), so a later, better expert does not rescale cells of the earlier one's data;
    a record without them takes the current ones."""
    rets = np.asarray(rec["returns"], np.float64)
    own = rec.get("references") or {}
    if "random" in own and "expert" in own:
        return normalised_score(rets, own["random"], own["expert"]), True
    e = refs.get(rec["env"], {})
    if "random" in e and "expert" in e:
        return normalised_score(rets, e["random"]["mean"], e["expert"]["mean"]), True
    return rets, False


def earlier_experts(records: list[dict], refs: dict) -> dict[str, list[float]]:
    """env -> the expert returns of records trained under another expert than the current one."""
    out = {}
    for r in records:
        own, e = r.get("references") or {}, refs.get(r["env"], {}).get("expert")
        if "expert" in own and e is not None and abs(own["expert"] - e["mean"]) > 1e-6:
            out.setdefault(r["env"], set()).add(round(own["expert"], 1))
    return {env: sorted(v) for env, v in out.items()}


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


def proof_at_one_count(records: list[dict]) -> tuple[list[dict], list[dict]]:
    """The records with the proof profile's cells cut to one update count per (env, victim), as
    `one_update_count` does, so that no paired difference sets cells of two counts against each
    other; returns (kept, the proof cells left out)."""
    proof = [r for r in records if r.get("profile") == "proof"]
    kept, left_out = one_update_count(proof, "proof")
    return [r for r in records if r.get("profile") != "proof"] + kept, left_out


def proof_left_out_note(left_out: list[dict]) -> list[str]:
    """One line per (env, victim, count) of proof cells kept out by `proof_at_one_count`."""
    if not left_out:
        return []
    groups = defaultdict(list)
    for r in left_out:
        groups[(r["env"], r["victim"], r["n_updates"])].append(r)
    lines = ["## Proof cells at an earlier update count", "",
             "Kept out of every proof table above, which compare cells of one update count per task and victim "
             "(the profile's count, its clean curve's plateau, once a cell is recorded at it). They stay in "
             "results/cells.jsonl; eval/NOTES.md reads them.", ""]
    for (env, victim, n), recs in sorted(groups.items()):
        now = profile_updates("proof", victim, env)
        configurations = {(r["method"], r.get("rewrite"), r.get("budget"), r.get("defence")) for r in recs}
        lines.append(f"- {SHORT.get(env, env)} {LABEL[victim]} at {n} updates (now {now}): {len(recs)} cells, "
                     f"{len(configurations)} configurations.")
    return lines + [""]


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


# The methods every paper cell must have before the comparison is complete (the comparison's minimum).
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
