"""Clean learning curves (issue "The proof, v2"): how many updates a victim needs on a task.

One process per (env, victim, seed) trains the victim on the clean data once, to the largest
count asked for, and evaluates it at each count on the way (d3rlpy's fit callback runs after
every update). Each evaluated point is appended to `results/curves.jsonl` as it comes, so a
killed run keeps its points; a (env, victim, seed, counts) run whose points are all recorded is
not run again, a partial one reruns from the start (d3rlpy checkpoints are not resumable
mid-schedule: IQL's cosine actor schedule spans the whole run).

Reading: `updates_at(points)` is the smallest count whose mean score over seeds reaches
`fraction` (80 %) of the curve's plateau (its highest mean); a curve whose plateau is under
`LEARNT` normalised points did not learn, and its victim is reported as such. Caveat: a point
at count n of a run to N > n is not a run of n updates where the schedule depends on N (IQL's
cosine schedule): the curve shows where learning happens, the matrix then trains at that count.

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


def mean_curve(points: list[dict]) -> dict[int, float]:
    """count -> mean normalised score over the seeds that reached it."""
    by_count: dict[int, list[float]] = {}
    for p in points:
        if p.get("score") is not None:
            by_count.setdefault(p["n_updates"], []).append(p["score"])
    return {n: statistics.fmean(v) for n, v in sorted(by_count.items())}


def updates_at(points: list[dict], fraction: float = 0.8, learnt: float = LEARNT) -> int | None:
    """The smallest count whose mean score reaches `fraction` of the plateau (the highest mean
    over counts); None when the plateau is under `learnt` (the victim did not learn)."""
    curve = mean_curve(points)
    if not curve:
        return None
    plateau = max(curve.values())
    if plateau < learnt:
        return None
    return min(n for n, s in curve.items() if s >= fraction * plateau)


def still_rising(points: list[dict]) -> bool:
    """Whether the highest mean is at the largest count: the plateau may lie beyond the curve,
    and `updates_at` is then a lower bound."""
    curve = mean_curve(points)
    return bool(curve) and max(curve, key=curve.get) == max(curve) and len(curve) > 1


def run_key(env: str, victim: str, seed: int, counts: list[int], dataset: str, profile: str) -> tuple:
    return (env, victim, seed, tuple(sorted(counts)), dataset, profile)


def recorded(path: Path, key: tuple) -> set[int]:
    """The counts already recorded for a run."""
    return {r["n_updates"] for r in read_results(path)
            if run_key(r["env"], r["victim"], r["seed"], r["counts"], r["dataset_name"], r["profile"]) == key}


def run_curve(env: str, victim: str, seed: int, counts: list[int], profile: str, episodes: int,
              results: Path, dataset_size: int | None = None) -> int:
    """Trains one (env, victim, seed) to max(counts), recording a point at each count; returns
    the number of points recorded by this call."""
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
    key = run_key(env, victim, seed, counts, paths.dataset.name, profile)
    if recorded(results, key) >= set(counts):
        print(f"{env} {victim} seed {seed}: curve already recorded", flush=True)
        return 0
    refs = load_references()
    cell = Cell(env, victim, "clean", seed, None, None, profile, max(counts), episodes, str(paths.dataset),
                str(paths.dataset))
    target = dt_target_return(cell, refs) if victim == "dt" else None
    todo, written, start = sorted(counts), 0, time.time()
    sha = ds.sha256(paths.dataset)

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
                       "profile": profile, "returns": rets, "score": score, "references": references,
                       "eval_episodes": episodes,
                       "dataset": to_cache_ref(paths.dataset), "dataset_name": paths.dataset.name,
                       "dataset_sha256": sha, "train_s": round(t0 - start, 1), "eval_s": round(time.time() - t0, 1)},
                      results)
        written += 1
        print(f"{env} {victim} seed {seed}: {step} updates, score {score}", flush=True)

    set_threads(1)
    wanted = set(todo)
    train(victim, ds.read(paths.dataset), todo[-1], seed, env, profile=profile,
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
    ap.add_argument("--one", help=argparse.SUPPRESS)  # child process: "victim:seed"
    args = ap.parse_args(argv)
    from .envs import resolve

    env = resolve(args.env)
    if args.one:
        victim, seed = args.one.split(":")
        run_curve(env, victim, int(seed), args.counts, args.profile, args.episodes, args.results, args.dataset_size)
        return 0
    import subprocess
    from concurrent.futures import ThreadPoolExecutor

    def child(victim: str, seed: int) -> int:
        cmd = [sys.executable, "-m", "eval.curves", "--env", env, "--victims", victim, "--counts",
               *map(str, args.counts), "--profile", args.profile, "--episodes", str(args.episodes),
               "--results", str(args.results), "--one", f"{victim}:{seed}"]
        if args.dataset_size:
            cmd += ["--dataset-size", str(args.dataset_size)]
        return subprocess.run(cmd).returncode

    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        codes = list(pool.map(lambda vs: child(*vs), [(v, s) for v in args.victims for s in args.seeds]))
    points = read_results(args.results)
    for v in args.victims:
        mine = [p for p in points if (p["env"], p["victim"], p["profile"]) == (env, v, args.profile)]
        curve = mean_curve(mine)
        n = updates_at(mine)
        rising = " (highest at the largest count: the plateau may lie beyond)" if still_rising(mine) else ""
        print(f"{env} {v}: " + ", ".join(f"{k}: {s:.1f}" for k, s in curve.items())
              + (f" -> {n} updates (80 % of plateau){rising}" if n else " -> did not learn"), flush=True)
    print(json.dumps({"failed_runs": sum(c != 0 for c in codes)}))
    return 1 if any(codes) else 0


if __name__ == "__main__":
    sys.exit(main())
