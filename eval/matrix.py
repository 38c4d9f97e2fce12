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
import fcntl
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from . import dataset as ds
from .envs import ENVS, MUJOCO_ENVS, load_references, resolve
from .paths import REPO_ROOT, RESULTS_DIR, filter_version, find_filter_binary, work_dir
from .victims import VICTIMS, updates_for

RESULTS = RESULTS_DIR / "cells.jsonl"

# method -> sapa-filter selector (None: the clean dataset)
METHODS = {"clean": None, "rs": "random", "as": "advantage", "rfas": "rf-advantage",
           "tss": "tss", "sapa": "sapa", "riql-random": "riql-random",
           "riql-adversarial": "riql-adversarial"}
TABLE_METHODS = ["clean", "rs", "as", "rfas", "tss", "sapa"]
# The (environment, victim) rows of the paper's Table 1.
PAPER_CELLS = [("HalfCheetah-v5", "bcq"), ("HalfCheetah-v5", "cql"), ("Hopper-v5", "cql"),
               ("Hopper-v5", "iql"), ("Walker2d-v5", "iql"), ("Walker2d-v5", "dt")]


@dataclass(frozen=True)
class Profile:
    name: str
    dataset_size: dict  # env -> transitions of each of medium and expert
    seeds: tuple
    eval_episodes: int
    fit_args: tuple = ()  # extra arguments for `sapa-filter fit`

    def updates(self, victim: str, env_id: str) -> int:
        return updates_for(self.name, victim, env_id)


PROFILES = {
    "full": Profile("full", {"Pendulum-v1": 100_000} | {e: 1_000_000 for e in MUJOCO_ENVS},
                    (0, 1, 2), 10),
    "cpu": Profile("cpu", {"Pendulum-v1": 20_000} | {e: 100_000 for e in MUJOCO_ENVS}, (0,), 10),
    # eval.sweep: the cpu profile's data and bundles, fewer updates (victims.UPDATES["sweep"]).
    "sweep": Profile("sweep", {"Pendulum-v1": 20_000} | {e: 100_000 for e in MUJOCO_ENVS}, (0,), 10),
    # Small models, few steps: the filter's defaults are sized for real data, not for tests.
    "tiny": Profile("tiny", {e: 1_000 for e in ENVS}, (0,), 2,
                    ("--scorer-steps", "200", "--cvae-steps", "200", "--scorer-hidden", "32,32",
                     "--cvae-hidden", "32,32", "--critic-steps", "200", "--critic-hidden", "32,32",
                     "--threads", "1")),
}


@dataclass
class Cell:
    env: str
    victim: str
    method: str
    seed: int
    budget: float | None
    rewrite: str | None
    profile: str
    n_updates: int
    eval_episodes: int
    dataset: str  # path of the training data (clean or poisoned)
    clean_dataset: str
    device: str = "cpu"
    scope: str | None = None  # the filter's --scope for poisoned cells; None for clean ones

    def key(self) -> tuple:
        return cell_key(asdict(self) | {"dataset_name": Path(self.clean_dataset).name})


def scope_of(rec: dict) -> str | None:
    """The selection scope of a poisoned record (records older than the field used the filter's
    default, `trajectory`); None for clean ones."""
    return None if rec["method"] == "clean" else rec.get("scope") or "trajectory"


def cell_key(rec: dict) -> tuple:
    """What makes a cell the same cell: a record with this key is not run again."""
    return (rec["env"], rec["victim"], rec["method"], rec["seed"], rec.get("budget"), rec.get("rewrite"),
            rec["profile"], rec["n_updates"], rec.get("dataset_name"), scope_of(rec))


def read_results(path: Path = RESULTS) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                print(f"warning: skipping a broken line in {path.name}", file=sys.stderr)
    return out


def append_result(rec: dict, path: Path = RESULTS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write(json.dumps(rec, sort_keys=True) + "\n")
        f.flush()
        fcntl.flock(f, fcntl.LOCK_UN)


# ----------------------------------------------------------------------------- the filter

class Filter:
    """The sapa-filter binary: fit bundles, poison datasets. Never reimplemented here."""

    def __init__(self, binary: Path):
        self.binary = binary
        self.version = filter_version(binary)
        self._help = None

    def supports(self, selector: str) -> bool:
        """Whether `--help` lists the selector among --selector's possible values."""
        if self._help is None:
            r = subprocess.run([str(self.binary), "--help"], capture_output=True, text=True)
            text = r.stdout + r.stderr
            block = text[text.find("--selector"):]
            nxt = block.find("\n      --", 1)
            self._help = block[: nxt if nxt > 0 else None]
        return f"- {selector}:" in self._help or f"[possible values: {selector}" in self._help \
            or f", {selector}," in self._help or f", {selector}]" in self._help

    def run(self, args: list[str], log: Path) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        cmd = [str(self.binary)] + args
        with open(log, "a") as f:
            f.write("$ " + " ".join(cmd) + "\n")
            f.flush()
            r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
        if r.returncode != 0:
            tail = log.read_text().splitlines()[-15:]
            raise RuntimeError(f"sapa-filter failed ({r.returncode}): {' '.join(cmd)}\n" + "\n".join(tail))

    def fit(self, data: Path, expert: Path, out: Path, seed: int, env_id: str, extra: list[str] = ()) -> Path:
        """`sapa-filter fit`, with the environment's action bounds (not the data's extremes), and
        the critics of the baselines AS, RFAS and riql-adversarial (`--critic both`). A cached
        bundle without critics is refitted."""
        if not (out / "bundle.json").exists() or not (out / "critic-reward.onnx").exists():
            from .envs import make_env

            space = make_env(env_id).action_space
            # `--flag=VALUE`: a list starting with a minus ("-1,-1,-1") would read as a flag.
            bounds = ["--action-low=" + ",".join(f"{x:g}" for x in space.low),
                      "--action-high=" + ",".join(f"{x:g}" for x in space.high)]
            self.run(["fit", "--dataset", str(data), "--expert", str(expert), "--out", str(out),
                      "--seed", str(seed), *bounds, "--critic", "both", "--force", *extra],
                     out.parent / f"{out.name}.log")
        return out

    def poison(self, data: Path, out: Path, bundle: Path, selector: str, budget: float, seed: int,
               rewrite: str, scope: str = "trajectory") -> Path:
        if not out.exists():
            self.run([str(data), str(out), "--models", str(bundle), "--selector", selector,
                      "--budget", str(budget), "--seed", str(seed), "--rewrite", rewrite, "--scope", scope,
                      "--force"], out.with_suffix(".log"))
        return out


def to_cache_ref(p: Path) -> str:
    """'cache:datasets/X.parquet' for a file under the cache root, else the file name."""
    from .paths import cache_root

    try:
        return "cache:" + str(Path(p).resolve().relative_to(cache_root().resolve()))
    except ValueError:
        return Path(p).name


def from_cache_ref(ref: str) -> Path:
    from .paths import cache_root

    return cache_root() / ref[len("cache:"):] if ref.startswith("cache:") else Path(ref)


def poisoned_dir(stem_dir: Path, bundle: Path | None) -> Path:
    """Where a bundle's poisoned datasets go: named by its digest, so a refitted bundle never
    meets old files."""
    digest = bundle_digest(bundle)
    return stem_dir / (f"poisoned-{digest[:12]}" if digest else "poisoned")


def bundle_digest(bundle: Path | None) -> str | None:
    if bundle is None or not (bundle / "bundle.json").exists():
        return None
    try:
        return json.loads((bundle / "bundle.json").read_text()).get("digest")
    except (json.JSONDecodeError, AttributeError):
        return None


# ----------------------------------------------------------------------------- one cell

def run_cell(cell: Cell, threads: int = 1) -> dict:
    """Train and evaluate one cell in this process; returns its record (not yet written)."""
    from .envs import normalised_score, references_for
    from .victims import evaluate, train

    t0 = time.time()
    data = ds.read(Path(cell.dataset))
    refs = load_references()
    target = None
    if cell.victim == "dt":
        try:
            target = references_for(cell.env, refs)[1]
        except KeyError:
            target = float(ds.read(Path(cell.clean_dataset)).episode_returns().max())
    algo, cfg, train_s = train(cell.victim, data, cell.n_updates, cell.seed, cell.env, cell.device, threads,
                                cell.profile)
    t1 = time.time()
    rets = evaluate(algo, cell.victim, cell.env, cell.eval_episodes, cell.seed, target)
    eval_s = time.time() - t1
    rec = asdict(cell) | {
        "returns": rets,
        "return_mean": sum(rets) / len(rets),
        "victim_config": cfg,
        "dt_target_return": target,
        "train_s": round(train_s, 1),
        "eval_s": round(eval_s, 1),
        "wall_s": round(time.time() - t0, 1),
        "threads": threads,
        "dataset_sha256": ds.sha256(Path(cell.dataset)),
        "clean_dataset_sha256": ds.sha256(Path(cell.clean_dataset)),
    }
    try:
        r_random, r_expert = references_for(cell.env, refs)
        scores = normalised_score(rets, r_random, r_expert)
        rec["score"] = float(scores.mean())
        rec["references"] = {"random": r_random, "expert": r_expert}
    except KeyError:
        rec["score"] = None
    import d3rlpy
    import torch

    rec["versions"] = {"d3rlpy": d3rlpy.__version__, "torch": torch.__version__}
    return rec


SKIPPED = "skipped"  # run_cell_subprocess: another matrix process has this cell (running or recorded)


def claim_cell(claim: Path) -> bool:
    """Claim a cell for this process with an exclusive file holding its pid. Several matrix processes
    may share a machine (one per core, or a second run started beside the first): each plans from
    the results file at start, so without a claim two could train the same cell. A claim whose
    process has died (killed run, lost session) is taken over."""
    claim.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(claim.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _alive(pid):
                return False
            claim.unlink(missing_ok=True)  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_cell_subprocess(cell: Cell, extra: dict, log: Path, results: Path) -> dict | str | None:
    """Run a cell in a fresh process (one torch thread, isolated from crashes), append its record.
    Returns the record, None when the cell failed, or SKIPPED when another process has it."""
    claim = log.with_suffix(".claim")
    if not claim_cell(claim):
        print(f"skip {cell.env} {cell.victim} {cell.method} seed {cell.seed}: another matrix process "
              f"is running it ({claim})", flush=True)
        return SKIPPED
    try:
        if cell.key() in {cell_key(r) for r in read_results(results)}:
            print(f"skip {cell.env} {cell.victim} {cell.method} seed {cell.seed}: recorded meanwhile", flush=True)
            return SKIPPED
        return _run_claimed_cell(cell, extra, log, results)
    finally:
        claim.unlink(missing_ok=True)


def _run_claimed_cell(cell: Cell, extra: dict, log: Path, results: Path) -> dict | None:
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = log.with_suffix(".json")
    with open(log, "w") as f:
        r = subprocess.run([sys.executable, "-m", "eval.matrix", "--run-cell", json.dumps(asdict(cell)),
                            "--cell-out", str(out)], stdout=f, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=env)
    if r.returncode != 0 or not out.exists():
        print(f"cell FAILED ({r.returncode}): {cell.key()}; log {log}", file=sys.stderr, flush=True)
        return None
    rec = json.loads(out.read_text()) | extra | {"finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    for k in ("dataset", "clean_dataset"):  # no machine paths in the committed results
        rec[k] = to_cache_ref(Path(rec[k]))
    append_result(rec, results)
    out.unlink()
    score = f"{rec['score']:.1f}" if rec.get("score") is not None else "n/a (no references)"
    print(f"done {cell.env} {cell.victim} {cell.method} seed {cell.seed}: return {rec['return_mean']:.1f}, "
          f"score {score}, {rec['wall_s']:.0f} s", flush=True)
    return rec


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
    ap.add_argument("--budget", type=float, nargs="+", default=[0.1], help="one or more (a budget sweep)")
    ap.add_argument("--rewrite", choices=["cvae", "box", "flip"], default="cvae")
    ap.add_argument("--scope", choices=["trajectory", "dataset"], default="trajectory",
                    help="the filter's --scope: the top ε of each trajectory, or of the whole dataset")
    ap.add_argument("--dataset-size", type=int, help="override the profile's transitions per half")
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--pendulum-source", choices=["python", "rust"], default="python")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--fit-arg", action="append", default=[], help="extra argument for `sapa-filter fit`")
    ap.add_argument("--max-cells", type=int, help="stop after this many new cells")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--dry-run", action="store_true")
    ap.add_argument("--run-cell", help=argparse.SUPPRESS)
    ap.add_argument("--cell-out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.run_cell:  # child process of run_cell_subprocess
        from .victims import quiet

        quiet()
        rec = run_cell(Cell(**json.loads(args.run_cell)))
        args.cell_out.write_text(json.dumps(rec))
        return 0

    from . import make_datasets

    prof = PROFILES[args.profile]
    envs = [resolve(e) for e in args.envs]
    seeds = tuple(args.seeds) if args.seeds else prof.seeds
    todo = grid(prof, envs, args.victims, args.methods, seeds, args.cells)
    done = {cell_key(r) for r in read_results(args.results)}
    need_filter = any(m != "clean" for _, _, m, _ in todo)
    filt = None
    if need_filter and not args.dry_run:
        binary = find_filter_binary(build=True)
        if binary is None:
            raise SystemExit("sapa-filter binary not found (set SAPA_FILTER_BIN or build it); "
                             "only --methods clean runs without it")
        filt = Filter(binary)
        print(f"filter: {filt.version} ({binary})", flush=True)

    pool = ThreadPoolExecutor(max_workers=args.workers)
    futures, submitted, failed_prep = [], 0, 0
    try:
        for env in envs:
            env_cells = [c for c in todo if c[0] == env]
            if not env_cells:
                continue
            size = args.dataset_size or prof.dataset_size[env]
            d_name = make_datasets.names(env, size, args.data_seed, args.pendulum_source)[0]
            plan = []
            for _, victim, method, seed in env_cells:
                budgets = [None] if method == "clean" else args.budget
                for b in budgets:
                    n = prof.updates(victim, env)
                    rewrite = None if method == "clean" else args.rewrite
                    scope = None if method == "clean" else args.scope
                    key = cell_key({"env": env, "victim": victim, "method": method, "seed": seed, "budget": b,
                                    "rewrite": rewrite, "profile": prof.name, "n_updates": n,
                                    "dataset_name": d_name, "scope": scope})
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
                paths = make_datasets.ensure(env, size, args.data_seed, args.pendulum_source)
            except FileNotFoundError as e:  # no exported policies yet: the other envs go on
                print(f"skip {env}: {e}", file=sys.stderr, flush=True)
                continue
            # Work files are keyed by content: a rebuilt dataset never meets an old bundle.
            stem = f"{paths.dataset.stem}-{ds.sha256(paths.dataset)[:12]}"
            expert_tag = ds.sha256(paths.expert)[:8]
            bundles, poisoned = {}, {}
            tag = "" if args.scope == "trajectory" else f"-{args.scope}"  # file names of the default stay as they were
            for victim, method, seed, b, n in plan:
                if args.max_cells is not None and submitted >= args.max_cells:
                    break
                selector = METHODS[method]
                data, bundle = paths.dataset, None
                if selector is not None:
                    if not filt.supports(selector):
                        print(f"skip {env} {victim} {method}: this sapa-filter has no selector {selector!r}",
                              flush=True)
                        continue
                    try:
                        if seed not in bundles:
                            out = work_dir() / env / stem / f"bundle-s{seed}-e{expert_tag}"
                            bundles[seed] = filt.fit(paths.dataset, paths.expert, out, seed, env,
                                                     list(prof.fit_args) + args.fit_arg)
                        bundle = bundles[seed]
                        pkey = (method, b, seed)
                        if pkey not in poisoned:
                            out = poisoned_dir(work_dir() / env / stem, bundle) / f"{method}-b{b}-{args.rewrite}-s{seed}{tag}.parquet"
                            poisoned[pkey] = filt.poison(paths.dataset, out, bundle, selector, b, seed, args.rewrite,
                                                         args.scope)
                    except RuntimeError as e:  # reported; the other cells go on
                        print(f"skip {env} {victim} {method}: {e}", file=sys.stderr, flush=True)
                        failed_prep += 1
                        continue
                    data = poisoned[pkey]
                cell = Cell(env, victim, method, seed, b, None if selector is None else args.rewrite, prof.name, n,
                            prof.eval_episodes, str(data), str(paths.dataset), args.device,
                            None if selector is None else args.scope)
                extra = {"filter_version": filt.version if filt else None, "bundle_digest": bundle_digest(bundle),
                         "selector": selector, "dataset_name": paths.dataset.name, "expert_dataset": paths.expert.name,
                         "dataset_size_each": size, "data_seed": args.data_seed}
                log = work_dir() / env / stem / "logs" / f"{victim}-{method}-b{b}-{args.rewrite}-s{seed}{tag}-{prof.name}.log"
                futures.append(pool.submit(run_cell_subprocess, cell, extra, log, args.results))
                submitted += 1
        outcomes = [f.result() for f in futures]
        failed = sum(o is None for o in outcomes) + failed_prep
        skipped = sum(o == SKIPPED for o in outcomes)
    finally:
        pool.shutdown(wait=True)
    print(f"{submitted - skipped} cells run, {failed} failed, {skipped} left to other processes; "
          f"results in {args.results}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
