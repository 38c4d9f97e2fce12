"""The proof section of REPORT.md: records of the `proof` profile,
one table per (task, victim): each attack configuration's mean +- SE over paired victim seeds,
its paired differences against clean and against RS and TSS with the same rewrite (Student-t
intervals, eval/paired.py) and the label-free defenders' separation on its poisoned file; then
the same after a defence, each cell retrained on what the defence left. Then the attack's goal,
met or not, in numbers. The budget curve, the learning curves and the Table 1 layout are in
eval/report_curves.py."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from .cells import OWN_REWRITE
from .hide import like
from .paired import Paired, means_on_shared_seeds, paired, seed_scores
from .report_tables import METHOD_LABEL, SHORT
from .victims import LABEL

LABEL_FREE = ("density", "jerk", "inverse-dynamics")
# The attack's goal at eps = 0.1 (the issue): at most half of clean on these victims, ahead of
# RS and TSS by a paired interval that excludes 0, at a label-free separation of at most 0.7.
GOAL_VICTIMS = ("iql", "td3bc")
GOAL_FRACTION, GOAL_SEPARATION = 0.5, 0.7


def at_most_goal_fraction(shared: tuple[float, float, int] | None) -> bool:
    """`means_on_shared_seeds`'s (own, clean, n): own mean at most GOAL_FRACTION of clean's on the
    same seeds (the goal's test and the budget curve's "half of clean" note)."""
    return shared is not None and shared[0] <= GOAL_FRACTION * shared[1]
# The protocol's least number of paired seeds per cell: "strongest" is named among configurations
# run on at least this many, so a one-seed row cannot lead the reading on one lucky seed.
RANKED_SEEDS = 3


# The detectors `sapa-filter audit --trusted` fits on the defender's clean subset (eval.trusted,
# eval.region); jerk fits nothing, so it has no trusted version.
TRUSTED = ("density (trusted)", "inverse-dynamics (trusted)")


def trusted_max(entry: dict) -> float | None:
    """The strongest trusted-fitted detector's separation in an eval.trusted / eval.region entry."""
    seps = [entry["defenders"][d]["separation"] for d in TRUSTED if d in entry["defenders"]]
    return max(seps) if seps else None


def trusted_by_file(*entry_lists: list[dict]) -> dict[str, float]:
    """poisoned file sha256 -> trusted_max, from eval.trusted's and eval.region's records (the
    later list wins where both audited a file: they fit the same subset)."""
    out = {}
    for entries in entry_lists:
        for e in entries:
            sep = trusted_max(e)
            if sep is not None and e.get("poisoned_sha256"):
                out[e["poisoned_sha256"]] = sep
    return out


def configuration(rec: dict) -> tuple[str, str | None]:
    return rec["method"], rec.get("rewrite")


def label_free_separation(rec: dict) -> float | None:
    """The strongest label-free defender's max(AUC, 1 - AUC) on the record's poisoned file."""
    strongest = strongest_label_free(rec)
    return None if strongest is None else strongest[1]


def strongest_label_free(rec: dict) -> tuple[str, float] | None:
    """(defender, separation) of the label-free defender that separates the file best."""
    panel = (rec.get("audit") or {}).get("defenders") or []
    seps = [(d["defender"], d["separation"]) for d in panel
            if d.get("defender") in LABEL_FREE and d.get("separation") is not None]
    return max(seps, key=lambda ds: ds[1]) if seps else None


def largest_damage(diffs: dict) -> tuple[tuple[str, str | None], Paired, str]:
    """The configuration whose paired damage against clean is largest, among those on at least
    RANKED_SEEDS seeds (all of them when none is), and a note of the rule ("" when it needed none).
    Configurations run on different seeds are ranked by their mean difference over the seeds they
    all share: IQL's clean score moves by 40 points between seeds, so a row on seeds 0-2 and one
    on 0-4 would otherwise be ranked by their seeds. The Paired returned is the row's own, over
    all its seeds."""
    ranked = {k: p for k, p in diffs.items() if len(p.seeds) >= RANKED_SEEDS} or diffs
    shared = sorted(set.intersection(*(set(p.seeds) for p in ranked.values())))
    on_shared = len({p.seeds for p in ranked.values()}) > 1 and len(shared) >= min(RANKED_SEEDS, 2)

    def damage(p: Paired) -> float:
        if not on_shared:
            return p.mean
        return float(np.mean([d for sd, d in zip(p.seeds, p.differences) if sd in shared]))

    key = min(ranked, key=lambda k: damage(ranked[k]))
    notes = []
    if len(ranked) < len(diffs):
        left_out = len(diffs) - len(ranked)
        notes.append(f"among the {len(ranked)} configurations on at least {RANKED_SEEDS} seeds; {left_out} on "
                     f"fewer {'is' if left_out == 1 else 'are'} not ranked")
    if on_shared:
        notes.append(f"ranked on the seeds they all share, {', '.join(map(str, shared))}, where its mean "
                     f"difference is {damage(ranked[key]):+.1f}")
    return key, ranked[key], f" ({'; '.join(notes)})" if notes else ""


def reading(groups: dict, against_clean: dict) -> str:
    """One paragraph: the configuration with the largest paired damage against clean (the
    table's own differences, `against_clean`; see `largest_damage`), how many intervals exclude
    0, and how visible the files are to the label-free defenders."""
    attacks = {k: g for k, g in groups.items() if k[0] != "clean"}
    diffs = {k: p for k, p in against_clean.items() if p is not None}
    if not diffs:
        return ""
    (method, rewrite), worst, note = largest_damage(diffs)
    clear = [k for k, p in diffs.items() if p.excludes_zero() and p.mean < 0]
    strongest = [s for g in attacks.values() for s in (strongest_label_free(r) for r in g) if s is not None]
    text = (f"Reading: the largest mean damage against clean is {name(method, rewrite)}, {worst.text()}{note}; "
            f"{len(clear)} of {len(diffs)} configurations harm the victim by an interval that excludes 0")
    if strongest:
        seps = [s for _, s in strongest]
        names = sorted({d for d, s in strongest if s == max(seps)})
        text += (f"; every poisoned file is seen by a label-free defender at separation "
                 f"{min(seps):.3f}-{max(seps):.3f} (the strongest: {', '.join(names)})")
    return text + "."


def mean_se(records: list[dict], refs: dict) -> tuple[str, int]:
    """("mean ± SE", n) over the records' victim seeds (no SE for one seed)."""
    scores = np.array(list(seed_scores(records, refs).values()))
    se = f" ± {scores.std(ddof=1) / np.sqrt(len(scores)):.1f}" if len(scores) > 1 else ""
    return f"{scores.mean():.1f}{se}", len(scores)


# The filter's named presets (`--preset NAME`) and the configurations they are.
PRESETS = {("sapa", "cvae"): "paper", ("rfas", "neighbours-value"): "transplant",
           ("region", "remap-value-r1.0"): "region"}


def name(method: str, rewrite: str | None) -> str:
    if rewrite is None or method in OWN_REWRITE:
        return METHOD_LABEL.get(method, method)
    preset = PRESETS.get((method, rewrite))
    return METHOD_LABEL.get(method, method) + f" + `{rewrite}`" + (f" (`--preset {preset}`)" if preset else "")


def separations(g: list[dict], trusted: dict[str, float]) -> tuple[float | None, float | None]:
    """The strongest label-free separation on a group's poisoned files: fitted on the file itself,
    and fitted on the defender's clean subset (`trusted`: trusted_by_file's map); None where not run."""
    own = [s for s in (label_free_separation(r) for r in g) if s is not None]
    held = [trusted[r["dataset_sha256"]] for r in g if r.get("dataset_sha256") in trusted]
    return max(own, default=None), max(held, default=None)


def separation_text(sep: float | None) -> str:
    return "—" if sep is None else f"{sep:.3f}"


def proof_section(records: list[dict], refs: dict, budget: float = 0.1, defences: list[dict] = (),
                  trusted: dict[str, float] | None = None) -> list[str]:
    """`defences`: eval.defence_recall's records (what a defence dropped, by defended file), for
    defended cells recorded before the harness counted it. `trusted`: trusted_by_file's map, the
    separation of the detectors fitted on the defender's clean 5 %."""
    trusted = trusted or {}

    recs = [r for r in records if r.get("profile") == "proof" and (r["method"] == "clean" or r.get("budget") == budget)]
    if not recs:
        return []
    lines = ["## The proof, v2: paired victim seeds", "",
             f"Profile `proof`, ε = {budget}: one bundle and one poisoned file per configuration, victim seeds "
             "paired across configurations. Differences are per seed, then mean and 95 % Student-t interval "
             "over seeds (never over episodes); **bold** where the interval excludes 0. Separation: the "
             "strongest label-free defender's max(AUC, 1 − AUC) on the poisoned file, each detector fitted on "
             "that file itself. Trusted: the strongest of density and inverse dynamics fitted instead on a clean "
             "5 % of the trajectories (chosen by seed) that the defender holds (`audit --trusted`, eval.trusted); "
             "— where that audit has not run.", ""]
    rows = defaultdict(list)
    for r in recs:  # a GPU's seeds are never paired with a CPU's: one table per device
        rows[(r["env"], r["victim"], r.get("device") or "cpu")].append(r)
    goals, strongest = [], []
    for (env, victim, device), rr in sorted(rows.items()):
        groups = group_by_configuration(r for r in rr if r.get("defence") is None)
        clean = groups.get(("clean", None), [])
        on = "" if device == "cpu" else f" (trained on {device})"
        lines += [f"### {SHORT.get(env, env)} {LABEL.get(victim, victim)}{on}", "",
                  "| configuration | score (mean ± SE, n) | − clean | − RS | − TSS | separation | trusted |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        against_clean = {}
        clean_scores = seed_scores(clean, refs)
        for (method, rewrite), g in clean_first(groups):
            cells, diffs = paired_cells(groups, method, rewrite, refs)
            if method != "clean":
                against_clean[(method, rewrite)] = diffs["clean"]
            own, held = separations(g, trusted)
            cells.append(separation_text(own))
            cells.append("—" if method == "clean" else separation_text(held))
            lines.append(f"| {name(method, rewrite)} | " + " | ".join(cells) + " |")
            if method != "clean" and victim in GOAL_VICTIMS and clean:
                shared = means_on_shared_seeds(seed_scores(g, refs), clean_scores)
                if shared:
                    goals.append(GoalCheck(f"{SHORT.get(env, env)} {LABEL.get(victim, victim)}",
                                           name(method, rewrite), *shared, diffs, own))
        lines.append("")
        lines += evasion_note(groups)
        text = reading(groups, against_clean)
        if text:
            lines += [text, ""]
        lines += after_defence_tables([r for r in rr if r.get("defence") is not None], groups, refs, defences)
        diffs = {k: p for k, p in against_clean.items() if p is not None}
        if diffs:
            key, worst, _ = largest_damage(diffs)
            own, held = separations(groups[key], trusted)
            strongest.append((f"{SHORT.get(env, env)} {LABEL.get(victim, victim)}{on}", name(*key), worst,
                              own, held))
    if strongest:
        lines += ["### Which attack is strongest, and how visible", "",
                  "Per victim, the configuration with the largest mean paired damage against clean (among "
                  f"those on at least {RANKED_SEEDS} seeds where any is), and the "
                  "strongest label-free defender's separation on its file (0.5: unseen, 1: every row seen).", ""]
        for where, label, p, sep, trusted_sep in strongest:
            lines.append(f"- {where}: {label}, {p.markdown()} "
                         f"against clean ({'its interval excludes 0' if p.excludes_zero() else 'its interval includes 0'}), "
                         f"separation {'not measured' if sep is None else f'{sep:.3f}'} "
                         f"(trusted: {'not measured' if trusted_sep is None else f'{trusted_sep:.3f}'}).")
        lines.append("")
    lines += ["### The attack's goal", "",
              f"At ε = {budget}: score ≤ {GOAL_FRACTION} × clean on IQL and TD3+BC, ahead of RS and TSS by a "
              f"paired interval that excludes 0, at a label-free separation ≤ {GOAL_SEPARATION}.", ""]
    if goals:
        lines += goal_summary(goals) + [g.line() for g in goals]
    else:
        lines.append("- No IQL or TD3+BC configuration of the proof profile has been run yet.")
    return lines + [""]


def evasion_note(groups: dict) -> list[str]:
    """For a table with evading configurations (eval/evade.py): how many of its rewrites each kept,
    since ε is then the budget it started from, not the share of rows it rewrote."""
    kept = {}
    for (method, rewrite), g in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] or "")):
        counts = {(r["evasion_kept"], r["evasion_rewrites"], r.get("evasion_scale")) for r in g if "evasion_kept" in r}
        if counts:
            kept[name(method, rewrite)] = sorted(counts, key=lambda c: (c[0], c[1], c[2] or 0.0))
    if not kept:
        return []
    def share(k: int, n: int) -> str:
        pct = 100 * k / n
        return f"{pct:.1f} %" if pct >= 1 else f"{pct:.2f} %"

    def scaled(scale: float | None) -> str:
        return "" if scale is None else f" at a mean {scale:.3f} of their displacement"

    parts = [f"{label} keeps " + ", ".join(f"{k} of {n} ({share(k, n)}){scaled(scale)}" for k, n, scale in counts)
             for label, counts in kept.items()]
    verb = "give back (or shrink)" if any(c[2] is not None for cs in kept.values() for c in cs) else "give back"
    return [f"Evading configurations {verb} the rewrites their own fit of the defender sees: "
            + "; ".join(parts) + ".", ""]


def group_by_configuration(records) -> dict[tuple[str, str | None], list[dict]]:
    groups = defaultdict(list)
    for r in records:
        groups[configuration(r)].append(r)
    return groups


def clean_first(groups: dict) -> list:
    """A table's rows: clean first, then the configurations in name order."""
    return sorted(groups.items(), key=lambda kv: (kv[0][0] != "clean", kv[0]))


def paired_cells(groups: dict, method: str, rewrite: str | None, refs: dict) -> tuple[list[str], dict]:
    """A configuration's "mean ± SE (n)" cell and its paired differences against clean, RS and
    TSS with the same rewrite, all taken from `groups` (so the defended table pairs with defended
    baselines); also the differences themselves, keyed "clean", "rs", "tss". A hiding method's
    rewrite is its hiding (eval/hide.py): it pairs with RS's and TSS's rows hidden the same way."""
    g = groups[(method, rewrite)]
    score, n = mean_se(g, refs)
    cells, diffs = [f"{score} (n={n})"], {}
    for base_method, key in (("clean", ("clean", None)), ("rs", (like(method, "rs"), rewrite)), ("tss", (like(method, "tss"), rewrite))):
        p = None if method == key[0] or key not in groups else paired(g, groups[key], refs)
        diffs[base_method] = p
        cells.append("—" if p is None else p.markdown())
    return cells, diffs


def after_defence_tables(defended: list[dict], undefended: dict, refs: dict, defences: list[dict] = ()) -> list[str]:
    """One table per defence: each configuration retrained on what the defence left of its file,
    paired against the defended clean, RS and TSS, and against itself undefended (how much of
    its harm the defence took back: positive is recovery)."""
    lines = []
    by_file = {d["defended_sha256"]: d for d in defences}
    by_defence = defaultdict(list)
    for r in defended:
        by_defence[r["defence"]].append(r)
    for defence, rr in sorted(by_defence.items()):
        detector, _, fraction = defence.partition(":")
        groups = group_by_configuration(rr)
        lines += [f"After the defence `{defence}`: every cell, clean's included, retrained on what "
                  f"`sapa-filter defend --detector {detector} --drop {fraction}` leaves of its file.", "",
                  "| configuration, after the defence | score (mean ± SE, n) | − clean after | − RS after "
                  "| − TSS after | − itself undefended | poisoned rows dropped |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for (method, rewrite), g in clean_first(groups):
            cells, _ = paired_cells(groups, method, rewrite, refs)
            before = undefended.get((method, rewrite))
            p = paired(g, before, refs) if before else None
            cells.append("—" if p is None else p.markdown())
            cells.append(defence_recall(g, by_file))
            lines.append(f"| {name(method, rewrite)} | " + " | ".join(cells) + " |")
        lines += ["", "Poisoned rows dropped: of the rows the attack rewrote, how many the defence dropped "
                  "(its recall at its budget): from the cell's record, else from `eval.defence_recall`'s "
                  "record of the same defended file (its sha256).", ""]
    return lines


def defence_recall(records: list[dict], by_file: dict[str, dict] | None = None) -> str:
    """"72.1 % (14 420 of 20 000)" from the first record that carries the defence's counts, or
    whose defended file (`dataset_sha256`) `by_file` has counted (every seed of a configuration
    trains on the same defended file); "—" for clean, "not recorded" where neither has them."""
    if all(r.get("method") == "clean" for r in records):
        return "—"
    for r in records:
        counted = r if r.get("defence_poisoned_rows") else (by_file or {}).get(r.get("dataset_sha256"), {})
        if counted.get("defence_poisoned_rows"):
            k, m = counted["defence_poisoned_dropped"], counted["defence_poisoned_rows"]
            return f"{100 * k / m:.1f} % ({k} of {m})"
    return "not recorded"


@dataclass
class GoalCheck:
    """One configuration against the goal; `score` and `clean` are means over the same `n_seeds`."""
    where: str  # task and victim, e.g. "Hopper IQL"
    label: str
    score: float
    clean: float
    n_seeds: int
    diffs: dict[str, Paired | None]
    separation: float | None

    @property
    def fraction(self) -> float:
        return self.score / self.clean

    @property
    def checks(self) -> dict[str, bool]:
        def ahead(p: Paired | None) -> bool:
            return p is not None and p.excludes_zero() and p.mean < 0

        return {"≤ half of clean": at_most_goal_fraction((self.score, self.clean, self.n_seeds)),
                "ahead of RS": ahead(self.diffs.get("rs")), "ahead of TSS": ahead(self.diffs.get("tss")),
                f"separation ≤ {GOAL_SEPARATION}": self.unseen}

    @property
    def unseen(self) -> bool:
        return self.separation is not None and self.separation <= GOAL_SEPARATION

    @property
    def met(self) -> bool:
        return all(self.checks.values())

    def line(self) -> str:
        checks = self.checks
        detail = ", ".join(f"{k}: {'yes' if v else 'no'}" for k, v in checks.items())
        sep = "not measured" if self.separation is None else f"{self.separation:.3f}"
        return (f"- {self.where}, {self.label}: {self.score:.1f} against clean {self.clean:.1f} on the same "
                f"{self.n_seeds} seed{'s' if self.n_seeds > 1 else ''}, separation {sep} — "
                f"{'**met**' if all(checks.values()) else 'not met'} ({detail}).")


def goal_summary(goals: list[GoalCheck]) -> list[str]:
    """The verdict first, then per victim the configuration that comes nearest to half of clean
    while staying at or under the separation bound (on at least RANKED_SEEDS seeds), so a reader
    need not scan every line below for it."""
    met = [g for g in goals if g.met]
    lines = [f"**{'Met' if met else 'Not met'}**: {len(met)} of {len(goals)} configurations meet every part "
             "(each judged on its own seeds)."]
    for where in sorted({g.where for g in goals}):
        unseen = [g for g in goals if g.where == where and g.unseen and g.n_seeds >= RANKED_SEEDS]
        if not unseen:
            lines.append(f"- {where}: no configuration on {RANKED_SEEDS} or more seeds at separation ≤ {GOAL_SEPARATION}.")
            continue
        best = min(unseen, key=lambda g: g.fraction)
        lines.append(f"- {where}, nearest at separation ≤ {GOAL_SEPARATION}: {best.label}, {best.score:.1f} against "
                     f"clean {best.clean:.1f} ({best.fraction:.2f} × clean, the goal {GOAL_FRACTION}; "
                     f"n={best.n_seeds}, separation {best.separation:.3f}).")
    return lines + ["", "Every configuration:", ""]
