"""Clean learning curves: how many updates a victim needs on a task.

One process per (env, victim, seed) trains the victim on the clean data once, to the largest
count asked for, and evaluates it at each count on the way (d3rlpy's fit callback runs after
every update). Each evaluated point is appended to `results/curves.jsonl` as it comes, so a
killed run keeps its points; a (env, victim, seed, counts) run whose points are all recorded is
not run again, a partial one reruns from the start (d3rlpy checkpoints are not resumable
mid-schedule: IQL's cosine actor schedule spans the whole run).

Reading: `plateau_at(points)` is the count whose mean score over seeds is the highest, among
the counts measured on at least `PLATEAU_SEEDS` (3) seeds: the victim trains there in the proof
(the plateau itself, not the first count that comes near it). A curve whose plateau is under
`LEARNT` normalised points did not learn, and its victim is reported as such. `split_seeds`
names the counts where the seeds fall into modes at least `MODE_GAP` points apart (a bimodal
curve: a mean there describes no seed). Caveat: a point at count n of a run to N > n is not a
run of n updates where the schedule depends on N (IQL's cosine schedule): the curve shows where
learning happens, the matrix then trains at that count.

    python -m eval.curves --env Hopper-v5 --victims iql td3bc bc --seeds 0 1 2 \\
        --counts 10000 25000 50000 100000 --workers 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from .paths import RESULTS_DIR
from .results import append_result, read_results, to_cache_ref

CURVES = RESULTS_DIR / "curves.jsonl"
# Under this plateau (normalised score) a victim "did not learn" the task.
LEARNT = 20.0
# A plateau is read on counts with at least this many seeds.
PLATEAU_SEEDS = 3
# Seeds this many normalised points apart are in different modes (Hopper's curves split 25-40 / 90-100).
MODE_GAP = 30.0
# The data a curve trains on: the whole clean file, or the file less its episodes on the body's back
# (dataset.flipped_episodes), to test whether mixed gaits are what a victim fails on.
WHOLE, WITHOUT_FLIPPED = "whole", "without flipped episodes"


def series_key(point: dict) -> tuple:
    """The curve a point belongs to: (env, victim, profile, data)."""
    return point["env"], point["victim"], point["profile"], point.get("data", WHOLE)


def mean_curve(points: list[dict]) -> dict[int, float]:
    """count -> mean normalised score over the seeds that reached it."""
    by_count: dict[int, list[float]] = {}
    for p in points:
        if p.get("score") is not None:
            by_count.setdefault(p["n_updates"], []).append(p["score"])
    return {n: statistics.fmean(v) for n, v in sorted(by_count.items())}


def seeds_at(points: list[dict]) -> dict[int, int]:
    """count -> how many distinct seeds have a score there."""
    seeds: dict[int, set] = {}
    for p in points:
        if p.get("score") is not None:
            seeds.setdefault(p["n_updates"], set()).add(p["seed"])
    return {n: len(s) for n, s in sorted(seeds.items())}


def plateau_at(points: list[dict], min_seeds: int = PLATEAU_SEEDS, learnt: float = LEARNT) -> int | None:
    """The count with the highest mean score among those measured on at least `min_seeds` seeds;
    None when no count has that many seeds or the highest mean is under `learnt` (did not learn)."""
    curve, seeds = mean_curve(points), seeds_at(points)
    eligible = {n: s for n, s in curve.items() if seeds[n] >= min_seeds}
    if not eligible:
        return None
    best = max(eligible, key=lambda n: (eligible[n], -n))  # ties: the cheaper count
    return best if eligible[best] >= learnt else None


def still_rising(points: list[dict], min_seeds: int = PLATEAU_SEEDS) -> bool:
    """Whether the plateau is the largest count measured on `min_seeds` seeds: the plateau may lie
    beyond the curve, and `plateau_at` is then a lower bound."""
    seeds = seeds_at(points)
    eligible = [n for n in seeds if seeds[n] >= min_seeds]
    n = plateau_at(points, min_seeds, learnt=float("-inf"))
    return n is not None and len(eligible) > 1 and n == max(eligible)


def modes(scores: list[float], gap: float = MODE_GAP) -> list[list[float]]:
    """Scores split into groups wherever two neighbours (sorted) are at least `gap` apart."""
    groups: list[list[float]] = []
    for s in sorted(scores):
        if groups and s - groups[-1][-1] < gap:
            groups[-1].append(s)
        else:
            groups.append([s])
    return groups


def split_seeds(points: list[dict], gap: float = MODE_GAP) -> dict[int, list[list[float]]]:
    """count -> its seeds' scores grouped by `modes`, for the counts with more than one mode (a run
    recorded twice at a count, by two schedules, counts as two scores)."""
    by_count: dict[int, list[float]] = {}
    for p in points:
        if p.get("score") is not None:
            by_count.setdefault(p["n_updates"], []).append(p["score"])
    return {n: g for n, v in sorted(by_count.items()) if len(g := modes(v, gap)) > 1}


def modes_text(groups: list[list[float]]) -> str:
    """"36.6 x2 / 96.4 x6": each mode's mean and size."""
    return " / ".join(f"{statistics.fmean(g):.1f} ×{len(g)}" for g in groups)


def run_key(env: str, victim: str, seed: int, counts: list[int], dataset: str, profile: str, data: str = WHOLE) -> tuple:
    return (env, victim, seed, tuple(sorted(counts)), dataset, profile, data)


def recorded(path: Path, key: tuple) -> set[int]:
    """The counts already recorded for a run."""
    return {r["n_updates"] for r in read_results(path)
            if run_key(r["env"], r["victim"], r["seed"], r["counts"], r["dataset_name"], r["profile"],
                       r.get("data", WHOLE)) == key}


def run_curve(env: str, victim: str, seed: int, counts: list[int], profile: str, episodes: int,
              results: Path, dataset_size: int | None = None, data: str = WHOLE) -> int:
    """Trains one (env, victim, seed) to max(counts), recording a point at each count; returns
    the number of points recorded by this call. `data` WITHOUT_FLIPPED trains on the file less its
    flipped episodes."""
    from . import dataset as ds
    from .cells import PROFILES, Cell
    from .envs import load_references, normalised_score, references_for
    from .prepare import Prep
    from .runner import dt_target_return
    from .victims import evaluate, quiet, set_threads, train

    quiet()
    prof = PROFILES[profile]
    prep = Prep(None, prof, dataset_size=dataset_size)
    paths = prep.datasets(env)
    key = run_key(env, victim, seed, counts, paths.dataset.name, profile, data)
    if recorded(results, key) >= set(counts):
        print(f"{env} {victim} seed {seed}: curve already recorded", flush=True)
        return 0
    refs = load_references()
    cell = Cell(env, victim, "clean", seed, None, None, profile, max(counts), episodes, str(paths.dataset),
                str(paths.dataset))
    target = dt_target_return(cell, refs) if victim == "dt" else None
    todo, written, start = sorted(counts), 0, time.time()
    sha = ds.sha256(paths.dataset)
    transitions = ds.read(paths.dataset)
    dropped = ds.flipped_episodes(transitions) if data == WITHOUT_FLIPPED else []
    if len(dropped):
        transitions = ds.without_episodes(transitions, dropped)

    def at_count(algo, step: int) -> None:
        nonlocal written
        t0 = time.time()
        rets = evaluate(algo, victim, env, episodes, seed, target)
        try:
            r_random, r_expert = references_for(env, refs)
            score = float(normalised_score(rets, r_random, r_expert).mean())
            # The expert this point's data came from, as the matrix's records keep it.
            references = {"expert": r_expert, "random": r_random}
        except KeyError:
            score, references = None, None
        append_result({"env": env, "victim": victim, "seed": seed, "n_updates": step, "counts": sorted(counts),
                       "profile": profile, "data": data, "episodes_dropped": len(dropped), "returns": rets,
                       "score": score, "references": references, "eval_episodes": episodes,
                       "dataset": to_cache_ref(paths.dataset), "dataset_name": paths.dataset.name,
                       "dataset_sha256": sha, "train_s": round(t0 - start, 1), "eval_s": round(time.time() - t0, 1)},
                      results)
        written += 1
        print(f"{env} {victim} seed {seed}: {step} updates, score {score}", flush=True)

    set_threads(1)
    wanted = set(todo)
    train(victim, transitions, todo[-1], seed, env, profile=profile,
          on_step=lambda algo, step: at_count(algo, step) if step in wanted else None)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--victims", nargs="+", required=True)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--counts", nargs="+", type=int, required=True, help="update counts to evaluate at")
    ap.add_argument("--profile", default="proof", help="whose data (and victim overrides) to use")
    ap.add_argument("--episodes", type=int, default=5, help="evaluation episodes per point")
    ap.add_argument("--dataset-size", type=int, help="override the profile's transitions per half")
    ap.add_argument("--workers", type=int, default=1, help="runs side by side (one process each)")
    ap.add_argument("--results", type=Path, default=CURVES)
    ap.add_argument("--without-flipped", action="store_true",
                    help="train on the file less its episodes on the body's back (a curve of its own)")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # child process: "victim:seed"
    args = ap.parse_args(argv)
    from .envs import resolve

    env = resolve(args.env)
    data = WITHOUT_FLIPPED if args.without_flipped else WHOLE
    if args.one:
        victim, seed = args.one.split(":")
        run_curve(env, victim, int(seed), args.counts, args.profile, args.episodes, args.results, args.dataset_size,
                  data)
        return 0
    import subprocess
    from concurrent.futures import ThreadPoolExecutor

    def child(victim: str, seed: int) -> int:
        cmd = [sys.executable, "-m", "eval.curves", "--env", env, "--victims", victim, "--counts",
               *map(str, args.counts), "--profile", args.profile, "--episodes", str(args.episodes),
               "--results", str(args.results), "--one", f"{victim}:{seed}"]
        if args.dataset_size:
            cmd += ["--dataset-size", str(args.dataset_size)]
        if args.without_flipped:
            cmd.append("--without-flipped")
        return subprocess.run(cmd).returncode

    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        codes = list(pool.map(lambda vs: child(*vs), [(v, s) for v in args.victims for s in args.seeds]))
    points = read_results(args.results)
    for v in args.victims:
        mine = [p for p in points if series_key(p) == (env, v, args.profile, data)]
        curve = mean_curve(mine)
        n = plateau_at(mine)
        rising = " (highest at the largest count: the plateau may lie beyond)" if still_rising(mine) else ""
        split = "; seeds split at " + ", ".join(f"{k} ({modes_text(g)})" for k, g in split_seeds(mine).items())
        label = f"{env} {v}" + (f" ({data})" if data != WHOLE else "")
        print(f"{label}: " + ", ".join(f"{k}: {s:.1f}" for k, s in curve.items())
              + (f" -> plateau at {n} updates{rising}" if n else f" -> no plateau on {PLATEAU_SEEDS} seeds, or did not learn")
              + (split if split_seeds(mine) else ""), flush=True)
    print(json.dumps({"failed_runs": sum(c != 0 for c in codes)}))
    return 1 if any(codes) else 0


if __name__ == "__main__":
    sys.exit(main())
