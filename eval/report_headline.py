"""The report's opening: one table per body (HalfCheetah, Hopper, Walker2d) in the layout of the
paper's Table 1 (rows victims, columns attacks) from the `proof` profile's paired victim seeds,
and one computed paragraph per body that reads it against the paper: which attack is strongest
per victim (by its paired interval against clean), SAPA against TSS and RS, and SAPA's share of
clean beside the paper's. The detailed tables follow in eval/report_proof.py."""

from __future__ import annotations

from .cells import extra_attack_seed
from .paired import means_on_shared_seeds, paired, pooled_over_attack_seeds, seed_scores
from .report_proof import largest_damage, mean_se, name, separation_text, separations
from .report_tables import PAPER, SHORT
from .victims import LABEL

BODIES = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")
HEADLINE_VICTIMS = ("iql", "td3bc", "bc")
# The columns: clean, the paper's attack (`--preset paper`), the four selectors with neighbour
# transplants chosen by value (the rewrite that separates them, eval/NOTES.md), RIQL's adversarial
# corruption, and the region attack (`--preset region`).
HEADLINE_COLUMNS = (("clean", None), ("sapa", "cvae"), ("sapa", "neighbours-value"), ("tss", "neighbours-value"),
                    ("rs", "neighbours-value"), ("rfas", "neighbours-value"), ("riql-adversarial", None),
                    ("region", "remap-value-r1.0"))
COLUMN_TITLE = {("clean", None): "clean", ("sapa", "cvae"): "SAPA, the paper's (`--preset paper`)",
                ("sapa", "neighbours-value"): "SAPA + transplants", ("tss", "neighbours-value"): "TSS + transplants",
                ("rs", "neighbours-value"): "RS + transplants",
                ("rfas", "neighbours-value"): "RFAS + transplants (`--preset transplant`)",
                ("riql-adversarial", None): "RIQL adversarial", ("region", "remap-value-r1.0"): "region (`--preset region`)"}


def headline_records(records: list[dict], budget: float, every_attack_seed: bool = False) -> list[dict]:
    """The proof profile's undefended CPU cells at `budget` (clean at any), of its attack seed
    unless `every_attack_seed`: the seeds that pair."""
    return [r for r in records if r.get("profile") == "proof" and r.get("defence") is None
            and (r.get("device") or "cpu") == "cpu" and (r["method"] == "clean" or r.get("budget") == budget)
            and (every_attack_seed or extra_attack_seed(r) is None)]


def configuration_of(rec: dict) -> tuple[str, str | None]:
    # RIQL's corruption brings its own rewrite: its records' rewrite field is not part of the key.
    return (rec["method"], None) if rec["method"] in ("clean", "riql-adversarial") else (rec["method"], rec.get("rewrite"))


def cell(groups: dict, key: tuple, refs: dict) -> str:
    g = groups.get(key)
    if not g:
        return "not run"
    score, n = mean_se(g, refs)
    text = f"{score} (n={n})"
    if key != ("clean", None) and groups.get(("clean", None)):
        p = paired(g, groups[("clean", None)], refs)
        if p is not None:
            text += f" <br>− clean {p.markdown()}"
    return text


def headline_section(records: list[dict], refs: dict, budget: float = 0.1) -> list[str]:
    recs = headline_records(records, budget)
    lines = ["## The attack on three bodies", "",
             f"Profile `proof`, ε = {budget}, medium-expert data of each body's own expert (references below): "
             "mean ± SE over paired victim seeds (n seeds), and the paired difference against clean with its "
             "95 % t-interval, **bold** where it excludes 0. Transplants: each rewritten action replaced by the "
             "real action, at one of the 20 nearest reference states of another trajectory, with the lowest "
             "reward-free value Q_F. The paper's own numbers (D4RL v2 data) are in the Table 1 layouts below.", ""]
    for env in BODIES:
        by_victim = {v: {} for v in HEADLINE_VICTIMS}
        for r in recs:
            if r["env"] == env and r["victim"] in by_victim:
                by_victim[r["victim"]].setdefault(configuration_of(r), []).append(r)
        lines += [f"### {SHORT[env]}", ""]
        if not any(by_victim.values()):
            expert = refs.get(env, {}).get("expert")
            lines += [f"Not measured yet: the proof profile has no cells here (the expert's return "
                      f"{expert['mean']:.0f}, {expert.get('policy', 'its policy')})." if expert else
                      "Not measured yet: the proof profile has no cells here.", ""]
            continue
        lines += ["| victim | " + " | ".join(COLUMN_TITLE[k] for k in HEADLINE_COLUMNS) + " |",
                  "|" + " --- |" * (len(HEADLINE_COLUMNS) + 1)]
        for victim, groups in by_victim.items():
            if groups:
                lines.append(f"| {LABEL.get(victim, victim)} | "
                             + " | ".join(cell(groups, k, refs) for k in HEADLINE_COLUMNS) + " |")
        lines += [""] + [verdict(env, by_victim, refs), ""]
    return lines


def verdict(env: str, by_victim: dict, refs: dict) -> str:
    """One paragraph per body, computed: per victim the strongest attack among the columns (by
    `report_proof.largest_damage`, on at least 3 seeds where any is), whether its interval
    excludes 0, SAPA's paired difference against TSS and RS, and SAPA's share of clean beside the
    paper's where the paper has the row."""
    parts = []
    for victim, groups in by_victim.items():
        clean = groups.get(("clean", None))
        if not clean:
            continue
        diffs = {k: p for k in HEADLINE_COLUMNS[1:] if k in groups
                 for p in [paired(groups[k], clean, refs)] if p is not None}
        if not diffs:
            continue
        key, worst, note = largest_damage(diffs)
        text = (f"{LABEL.get(victim, victim)}: the strongest is {name(*key)}, {worst.text()}{note} against clean "
                f"({'excludes 0' if worst.excludes_zero() else 'includes 0'})")
        text += against_runner_up(groups, diffs, key, refs)
        sapa = groups.get(("sapa", "neighbours-value"))
        for base in ("tss", "rs"):
            other = groups.get((base, "neighbours-value"))
            p = paired(sapa, other, refs) if sapa and other else None
            if p is not None:
                text += f"; SAPA − {base.upper()} {p.text()}{'' if p.excludes_zero() else ', a tie'}"
        text += share_beside_paper(env, victim, groups, clean, refs)
        parts.append(text)
    if not parts:
        return "Reading: no victim has both clean and attacked cells yet."
    return f"Reading ({SHORT[env]}): " + ". ".join(parts) + "."


def against_runner_up(groups: dict, diffs: dict, key: tuple, refs: dict) -> str:
    """"; level with X (-0.3 [-5.4, +4.8] (n=5))" or "; ahead of X (...)": the strongest against
    the next by mean damage, paired on their shared seeds, so that "strongest" is not read as a lead
    the seeds do not show."""
    others = {k: p for k, p in diffs.items() if k != key}
    if not others:
        return ""
    runner, _, _ = largest_damage(others)
    p = paired(groups[key], groups[runner], refs)
    if p is None or p.se is None:
        return ""
    lead = "ahead of" if p.excludes_zero() and p.mean < 0 else "level with"
    return f", {lead} {name(*runner)} ({p.text()})"


def share_beside_paper(env: str, victim: str, groups: dict, clean: list[dict], refs: dict) -> str:
    """"; the paper's attack at 0.52 x clean (n=5; the paper's 0.25)" on the seeds it shares with
    clean, or "" where it was not run."""
    own = groups.get(("sapa", "cvae"))
    shared = means_on_shared_seeds(seed_scores(own, refs), seed_scores(clean, refs)) if own else None
    if shared is None or shared[1] == 0:
        return ""
    text = f"; the paper's attack at {shared[0] / shared[1]:.2f} × clean (n={shared[2]}"
    paper = PAPER.get((env, victim))
    if paper:
        text += f"; the paper's Table 1: {paper['sapa'][0] / paper['clean'][0]:.2f}"
    else:
        text += "; not a row of the paper's Table 1"
    return text + ")"


def attack_seed_section(records: list[dict], refs: dict, budget: float = 0.1,
                        trusted: dict[str, float] | None = None) -> list[str]:
    """Configurations run with a second attack seed (`eval.matrix --attack-seed N`: another bundle
    and poisoning): each attack seed's score, its paired difference against clean and how visible
    its file is (self-fitted / `trusted`, report_proof.trusted_by_file's map), side by side, then
    the difference pooled over attack seeds with an interval that carries the bundles' variance
    (paired.crossed_interval). The other sections hold the profile's attack seed only, since a
    paired difference is one bundle's."""
    trusted = trusted or {}

    def visibility(g: list[dict]) -> str:
        return " / ".join(map(separation_text, separations(g, trusted)))

    recs = headline_records(records, budget, every_attack_seed=True)
    extra = [r for r in recs if extra_attack_seed(r) is not None]
    if not extra:
        return []
    lines = ["## Attack seeds", "",
             f"Profile `proof`, ε = {budget}: configurations with more than one attack seed (bundle and "
             "poisoning), each seed paired with clean on its own, then pooled: the mean difference over every "
             "(attack seed, victim seed) on the victim seeds all share, with a 95 % t-interval whose variance "
             "counts both seeds as random (two-way ANOVA mean squares of the crossed design, (MS_attack + "
             "MS_victim) / (A·S), Satterthwaite's df; n = victim seeds × attack seeds). With two attack seeds "
             "that df falls towards 1 when the bundles disagree. Separation: the strongest label-free "
             "defender's on that seed's file, fitted on the file itself / on a clean 5 % the defender holds "
             "(eval.trusted; — where not run).", "",
             "| task | victim | configuration | attack seed | score (mean ± SE, n) | − clean | separation |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    keys = sorted({(r["env"], r["victim"], configuration_of(r)) for r in extra}, key=lambda k: (k[0], k[1], k[2][0], k[2][1] or ""))
    for env, victim, key in keys:
        here = [r for r in recs if r["env"] == env and r["victim"] == victim]
        clean = [r for r in here if r["method"] == "clean"]
        runs = [r for r in here if configuration_of(r) == key]
        by_seed = {seed: [r for r in runs if r.get("attack_seed", 0) == seed]
                   for seed in sorted({r.get("attack_seed", 0) for r in runs})}
        for seed, g in by_seed.items():
            score, n = mean_se(g, refs)
            p = paired(g, clean, refs) if clean else None
            lines.append(f"| {SHORT.get(env, env)} | {LABEL.get(victim, victim)} | {name(*key)} | {seed} | "
                         f"{score} (n={n}) | {'—' if p is None else p.markdown()} | {visibility(g)} |")
        pooled = pooled_over_attack_seeds(by_seed, clean, refs) if clean else None
        if pooled is not None:
            lines.append(f"| {SHORT.get(env, env)} | {LABEL.get(victim, victim)} | {name(*key)} | pooled "
                         f"({', '.join(map(str, pooled.attack_seeds))}) | — | {pooled.markdown()} | — |")
    return lines + [""]
