"""The attack matrix: poison with the sapa-filter binary, train each victim, evaluate, record.

  python -m eval.matrix --profile cpu                       # the paper's six cells + Pendulum-v1
  python -m eval.matrix --profile cpu --envs hopper --victims iql --methods clean sapa
  python -m eval.matrix --profile full --workers 16 --device cuda
  python -m eval.matrix --profile cpu --dry-run             # list the cells and their sizes

For each environment: the datasets (eval.make_datasets), `sapa-filter fit` once per seed
(dataset + D_E -> model bundle), then one poisoned dataset per method (`sapa-filter IN OUT
--models BUNDLE --selector S --budget B --seed N --rewrite R`), shared by all victims. Each cell
(env, victim, method, seed) trains its victim in a fresh 1-thread process and appends one JSON
line to eval/results/cells.jsonl. Finished cells are skipped, so a killed run resumes where it
stopped; poisoned datasets and bundles in the cache are reused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from . import workdirs
from .cells import METHODS, PAPER_CELLS, PROFILES, TABLE_METHODS, Cell, Profile, cell_key, extra_attack_seed
from .envs import MUJOCO_ENVS, resolve
from .filter_cli import REWRITES, Filter, parse_defence
from .paths import find_filter_binary
from .prepare import Prep
from .results import RESULTS, read_results
from .runner import SKIPPED, run_cell, run_cell_subprocess
from .victims import VICTIMS

# Re-exported: these lived here before the cell record, the results file, the filter wrapper and
# the runner got modules of their own, and callers (the tests among them) still import them from here.
from dataclasses import asdict  # noqa: E402,F401
from .cells import scope_of  # noqa: E402,F401
from .results import append_result, from_cache_ref, to_cache_ref  # noqa: E402,F401
from .runner import claim_cell  # noqa: E402,F401


# ----------------------------------------------------------------------------- the grid

def grid(profile: Profile, envs, victims, methods, seeds, cells: str) -> list[tuple[str, str, str, int]]:
    out = []
    for env in envs:
        for victim in victims:
            if cells == "paper" and env != "Pendulum-v1" and (env, victim) not in PAPER_CELLS:
                continue
            for seed in seeds:
                for m in methods:
                    out.append((env, victim, m, seed))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", choices=sorted(PROFILES), default="cpu")
    ap.add_argument("--envs", nargs="+", default=["Pendulum-v1"] + MUJOCO_ENVS)
    ap.add_argument("--victims", nargs="+", default=VICTIMS)
    ap.add_argument("--methods", nargs="+", default=TABLE_METHODS, choices=list(METHODS))
    ap.add_argument("--cells", choices=["paper", "all"], default="paper",
                    help="paper: Table 1's (env, victim) rows plus every Pendulum-v1 victim; all: every pair")
    ap.add_argument("--seeds", nargs="+", type=int, help="default: the profile's")
    ap.add_argument("--attack-seed", type=int, help="the bundle's and the poisoning's seed, for a profile with "
                    "paired victim seeds (proof: default 0); another seed adds an attack seed beside it, so that "
                    "the attack's own variance can be measured (cells keyed and logged apart)")
    ap.add_argument("--budget", type=float, nargs="+", default=[0.1], help="one or more (a budget sweep)")
    ap.add_argument("--rewrite", choices=list(REWRITES), default="cvae",
                    help="cvae, box, flip, or SPEC 8.3's proposal/objective pairs (neighbours-value, ...)")
    ap.add_argument("--scope", choices=["trajectory", "dataset"], default="trajectory",
                    help="the filter's --scope: the top ε of each trajectory, or of the whole dataset")
    ap.add_argument("--defence", help="DETECTOR:FRACTION (e.g. inverse-dynamics:0.1): every cell, clean ones "
                    "too, trains on what `sapa-filter defend` leaves of its dataset")
    ap.add_argument("--audit", action="store_true",
                    help="run the defender panel (`sapa-filter audit`) on every poisoned file, once, and "
                         "copy its AUCs into the cell records (always on with --profile proof)")
    ap.add_argument("--dataset-size", type=int, help="override the profile's transitions per half")
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--pendulum-source", choices=["python", "rust"], default="python")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--fit-arg", action="append", default=[], help="extra argument for `sapa-filter fit`")
    ap.add_argument("--max-cells", type=int, help="stop after this many new cells")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--dry-run", action="store_true")
    ap.add_argument("--export", type=Path, help="plan and poison, then write the cells to this file (JSON "
                    "lines) instead of running them: eval.device packs them for a GPU machine")
    ap.add_argument("--run-cell", help=argparse.SUPPRESS)
    ap.add_argument("--cell-out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.defence is not None:
        try:
            parse_defence(args.defence)
        except ValueError as e:
            ap.error(str(e))

    if args.run_cell:  # child process of run_cell_subprocess
        from .victims import quiet

        quiet()
        rec = run_cell(Cell(**json.loads(args.run_cell)))
        args.cell_out.write_text(json.dumps(rec))
        return 0

    prof = PROFILES[args.profile]
    if args.attack_seed is not None and prof.attack_seed is None:
        raise SystemExit(f"--attack-seed: profile {prof.name} ties the attack seed to the victim seed")
    envs = [resolve(e) for e in args.envs]
    seeds = tuple(args.seeds) if args.seeds else prof.seeds
    todo = grid(prof, envs, args.victims, args.methods, seeds, args.cells)
    done = {cell_key(r) for r in read_results(args.results)}
    need_filter = any(m != "clean" for _, _, m, _ in todo) or args.defence is not None
    filt = None
    if need_filter and not args.dry_run:
        binary = find_filter_binary(build=True)
        if binary is None:
            raise SystemExit("sapa-filter binary not found (set SAPA_FILTER_BIN or build it); "
                             "only --methods clean runs without it")
        filt = Filter(binary)
        print(f"filter: {filt.version} ({binary})", flush=True)
    prep = Prep(filt, prof, args.data_seed, args.fit_arg, args.dataset_size, args.pendulum_source,
                audit=args.audit or prof.name == "proof")

    pool = ThreadPoolExecutor(max_workers=args.workers)
    futures, submitted, failed_prep = [], 0, 0
    tag = workdirs.scope_tag(args.scope)
    try:
        for env in envs:
            env_cells = [c for c in todo if c[0] == env]
            if not env_cells:
                continue
            plan = []
            for _, victim, method, seed in env_cells:
                budgets = [None] if method == "clean" else args.budget
                for b in budgets:
                    n = prof.updates(victim, env)
                    rewrite = None if method == "clean" else args.rewrite
                    scope = None if method == "clean" else args.scope
                    key = cell_key({"env": env, "victim": victim, "method": method, "seed": seed, "budget": b,
                                    "rewrite": rewrite, "profile": prof.name, "n_updates": n,
                                    "dataset_name": prep.dataset_name(env), "scope": scope,
                                    "defence": args.defence, "device": args.device,
                                    "attack_seed": args.attack_seed})
                    if key not in done:
                        plan.append((victim, method, seed, b, n))
            if args.dry_run:
                for p in plan:
                    print(f"{env} {p[0]} {p[1]} seed {p[2]} budget {p[3]}: {p[4]} updates")
                continue
            if not plan:
                print(f"{env}: all cells done", flush=True)
                continue
            try:
                prep.datasets(env)
            except FileNotFoundError as e:  # no exported policies yet: the other envs go on
                print(f"skip {env}: {e}", file=sys.stderr, flush=True)
                continue
            for victim, method, seed, b, n in plan:
                if args.max_cells is not None and submitted >= args.max_cells:
                    break
                selector = METHODS[method]
                if selector is not None and not filt.supports(selector):
                    print(f"skip {env} {victim} {method}: this sapa-filter has no selector {selector!r}", flush=True)
                    continue
                try:
                    cell, extra = prep.cell(env, victim, method, seed, b, args.rewrite, args.scope, args.device,
                                            args.defence, None if method == "clean" else args.attack_seed)
                except RuntimeError as e:  # a failed fit or poisoning: reported; the other cells go on
                    print(f"skip {env} {victim} {method}: {e}", file=sys.stderr, flush=True)
                    failed_prep += 1
                    continue
                defended = "" if args.defence is None else "-defended-" + args.defence.replace(":", "-")
                attack = "" if extra_attack_seed(extra | {"method": method, "profile": prof.name}) is None \
                    else f"-a{extra['attack_seed']}"
                log = workdirs.log_path(prep.stem_dir(env),
                                        f"{victim}-{method}-b{b}-{args.rewrite}-s{seed}{attack}{tag}{defended}-{prof.name}")
                if args.export is not None:
                    append_result({"cell": asdict(cell), "extra": extra, "log": log.name}, args.export)
                else:
                    futures.append(pool.submit(run_cell_subprocess, cell, extra, log, args.results))
                submitted += 1
        outcomes = [f.result() for f in futures]
        failed = sum(o is None for o in outcomes) + failed_prep
        skipped = sum(o == SKIPPED for o in outcomes)
    finally:
        pool.shutdown(wait=True)
    if args.export is not None:
        print(f"{submitted} cells written to {args.export}", flush=True)
        return 1 if failed_prep else 0
    print(f"{submitted - skipped} cells run, {failed} failed, {skipped} left to other processes; "
          f"results in {args.results}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
