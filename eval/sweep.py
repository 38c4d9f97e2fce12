"""Strength against covertness: a budget x rewrite x selector sweep, each poisoned set audited.

  python -m eval.sweep --workers 1                       # the whole sweep, most informative first
  python -m eval.sweep --stages pendulum-bc --dry-run    # list one stage's cells and their sizes
  nohup nice -n 19 python -m eval.sweep --workers 1 > sweep.log 2>&1 &   # resumable: run again after a kill

Grid: budget (0.05, 0.1, 0.2, 0.3) x rewrite (cvae, box, flip) x selector (RS, TSS, SAPA; AS and
RFAS as extras) per (env, victim) stage, plus the clean cell. Each poisoned dataset is made once
per (env, method, budget, rewrite, seed) with the sapa-filter binary (filter_cli.Filter), shared by the
victims, and audited once with `sapa-filter audit CLEAN POISONED --models BUNDLE --json` (the JSON
is cached beside the poisoned file). Each cell trains its victim in a fresh 1-thread process
(runner.run_cell_subprocess), evaluates it and appends one JSON line to eval/results/sweep.jsonl:
the matrix's record plus `detector_auc` (null for clean cells: there is nothing to detect), the
audit's statistics, the stage and the filter version and bundle digest. Finished cells are
skipped. The `sweep` profile trains fewer updates than `cpu` (eval/victims.py, UPDATES).

The frontier maths the report draws from (points, dominated, pareto, AUC_LEVELS, best_per_level)
is in eval/frontier.py; the preparation of datasets, bundles and poisoned files is eval/prepare.py's,
the same as the matrix's.
"""

from __future__ import annotations

import argparse
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from . import workdirs
from .cells import METHODS, PROFILES, cell_key
from .filter_cli import AUDIT_KEYS, Filter, audit_json, audit_summary, degenerate  # noqa: F401
from .paths import find_filter_binary
from .prepare import Prep
from .results import SWEEP_RESULTS as RESULTS, read_results, rewrite_results
from .runner import SKIPPED, run_cell_subprocess

# Re-exported: the frontier maths lived here, and the tests use it from here.
from .frontier import auc_level, best_per_level, dominated, pareto  # noqa: E402,F401

BUDGETS = (0.05, 0.1, 0.2, 0.3)
REWRITES = ("cvae", "box", "flip")
CORE_METHODS = ("rs", "tss", "sapa")
EXTRA_METHODS = ("as", "rfas")
# Budgets in the order they run: the ends of the range first, the middle after.
BUDGET_ORDER = (0.1, 0.3, 0.05, 0.2)

@dataclass(frozen=True)
class Stage:
    name: str
    env: str
    victim: str
    methods: tuple
    budgets: tuple = BUDGETS


# In running order: the most informative cells first.
STAGES = [
    Stage("pendulum-bc", "Pendulum-v1", "bc", CORE_METHODS),
    Stage("pendulum-iql", "Pendulum-v1", "iql", CORE_METHODS),
    Stage("hopper-iql", "Hopper-v5", "iql", CORE_METHODS),
    Stage("pendulum-bc-extra", "Pendulum-v1", "bc", EXTRA_METHODS),
    Stage("pendulum-iql-extra", "Pendulum-v1", "iql", EXTRA_METHODS),
    Stage("hopper-iql-extra", "Hopper-v5", "iql", EXTRA_METHODS),
]
STAGE_NAMES = [s.name for s in STAGES]


@dataclass(frozen=True)
class Spec:
    """One planned cell of the sweep."""
    stage: str
    env: str
    victim: str
    method: str
    budget: float | None
    rewrite: str | None
    seed: int


def _budget_rank(b: float) -> tuple:
    return (BUDGET_ORDER.index(b), b) if b in BUDGET_ORDER else (len(BUDGET_ORDER), b)


def grid(stages=STAGE_NAMES, seeds=(0,), budgets=None, rewrites=REWRITES, methods=None) -> list[Spec]:
    """The cells of the named stages in running order: per stage and seed the clean cell, then
    budget by budget (BUDGET_ORDER), rewrite by rewrite, the selectors side by side. `budgets`,
    `rewrites` and `methods` narrow the grid (methods may include "clean")."""
    out, seen = [], set()
    by_name = {s.name: s for s in STAGES}
    for name in stages:
        st = by_name[name]
        for seed in seeds:
            if (methods is None or "clean" in methods) and (st.env, st.victim, seed) not in seen:
                seen.add((st.env, st.victim, seed))
                out.append(Spec(st.name, st.env, st.victim, "clean", None, None, seed))
            bs = sorted((b for b in st.budgets if budgets is None or b in budgets), key=_budget_rank)
            for b in bs:
                for rw in rewrites:
                    for m in st.methods:
                        if methods is None or m in methods:
                            out.append(Spec(st.name, st.env, st.victim, m, b, rw, seed))
    return out


def spec_key(spec: Spec, profile, dataset_name: str) -> tuple:
    """The cell key (cells.cell_key) of a planned cell; the sweep uses the filter's
    default selection scope."""
    return cell_key({"env": spec.env, "victim": spec.victim, "method": spec.method, "seed": spec.seed,
                     "budget": spec.budget, "rewrite": spec.rewrite, "profile": profile.name,
                     "n_updates": profile.updates(spec.victim, spec.env), "dataset_name": dataset_name})


# ----------------------------------------------------------------------------- preparing cells

class AuditedPrep(Prep):
    """The matrix's preparation (prepare.Prep) plus each poisoned file's audit, made once and
    cached beside it; thread-safe."""

    def __init__(self, filt: Filter | None, profile, data_seed: int = 0, fit_args=(), audit_args=()):
        super().__init__(filt, profile, data_seed, fit_args, audit_args=audit_args)
        self.lock = threading.Lock()

    def poisoned_spec(self, spec: Spec) -> tuple[Path, Path]:
        """(where the cell's poisoned file goes, its bundle)."""
        return self.poisoned_path(spec.env, spec.method, spec.budget, spec.rewrite, spec.seed)

    def audited(self, spec: Spec) -> tuple[Path, Path, dict]:
        """(poisoned file, bundle, audit report): made and audited on first use, then cached."""
        out, bundle = self.poisoned(spec.env, spec.method, spec.budget, spec.rewrite, spec.seed)
        return out, bundle, self.panel_report(spec.env, out, bundle, spec.seed)

    def prepare(self, spec: Spec):
        """The Cell to train, the extra fields of its record and its log."""
        with self.lock:
            report = None if spec.method == "clean" else self.audited(spec)[2]
            cell, extra = self.cell(spec.env, spec.victim, spec.method, spec.seed, spec.budget, spec.rewrite)
            log = workdirs.log_path(self.stem_dir(spec.env),
                                    f"sweep-{spec.victim}-{spec.method}-b{spec.budget}-{spec.rewrite}-s{spec.seed}"
                                    f"-{self.profile.name}-{cell.n_updates}")
        return cell, {"sweep_stage": spec.stage} | extra | audit_summary(report), log


def refresh_audits(prep: AuditedPrep, results: Path, stages) -> int:
    """Re-audit the finished cells whose cached audit report is gone (deleted because it was made by
    a binary with a known detector bug) and write the fresh AUC and statistics into their records.
    The victim's score is kept: the poisoned file is the same file (it is cached and not remade).
    results is rewritten atomically; returns how many records changed."""
    records = read_results(results)
    by_name = {s.name: s for s in STAGES}
    wanted = {(by_name[n].env, by_name[n].victim) for n in stages}
    # Which records lack their audit, decided before re-auditing: victims share poisoned files.
    stale = []
    for rec in records:
        if rec["method"] == "clean" or (rec["env"], rec["victim"]) not in wanted:
            continue
        spec = Spec(rec.get("sweep_stage", ""), rec["env"], rec["victim"], rec["method"], rec["budget"],
                    rec["rewrite"], rec["seed"])
        out, _ = prep.poisoned_spec(spec)
        if out.exists() and not out.with_suffix(".audit.json").exists():
            stale.append((rec, spec))
    changed = 0
    for rec, spec in stale:
        _, _, report = prep.audited(spec)
        old = rec.get("detector_auc")
        rec.update(audit_summary(report))
        rec["audit_refreshed_with"] = prep.filt.version
        changed += 1
        print(f"re-audited {spec.env} {spec.victim} {spec.method} b{spec.budget} {spec.rewrite}: "
              f"detector AUC {old} -> {rec['detector_auc']}", flush=True)
    if changed:
        rewrite_results(records, results)
    return changed


# ----------------------------------------------------------------------------- main

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", choices=sorted(PROFILES), default="sweep")
    ap.add_argument("--stages", nargs="+", choices=STAGE_NAMES, default=STAGE_NAMES)
    ap.add_argument("--seeds", nargs="+", type=int, help="default: the profile's")
    ap.add_argument("--budgets", nargs="+", type=float, help="narrow the stages' budgets")
    ap.add_argument("--rewrites", nargs="+", choices=REWRITES, default=list(REWRITES))
    ap.add_argument("--methods", nargs="+", choices=["clean", *CORE_METHODS, *EXTRA_METHODS],
                    help="narrow the stages' methods")
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--fit-arg", action="append", default=[], help="extra argument for `sapa-filter fit`")
    ap.add_argument("--audit-arg", action="append", default=[], help="extra argument for `sapa-filter audit`")
    ap.add_argument("--max-cells", type=int, help="stop after this many new cells")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--dry-run", action="store_true")
    ap.add_argument("--refresh-audits", action="store_true",
                    help="first re-audit finished cells whose cached audit report was deleted")
    args = ap.parse_args(argv)

    prof = PROFILES[args.profile]
    seeds = tuple(args.seeds) if args.seeds else prof.seeds
    todo = grid(args.stages, seeds, args.budgets, args.rewrites, args.methods)
    done = {cell_key(r) for r in read_results(args.results)}
    prep = AuditedPrep(None, prof, args.data_seed, args.fit_arg, args.audit_arg)
    names = {env: prep.dataset_name(env) for env in {s.env for s in todo}}
    pending = [s for s in todo if spec_key(s, prof, names[s.env]) not in done]
    plan = pending[: args.max_cells] if args.max_cells is not None else pending
    print(f"sweep ({prof.name} profile): {len(todo)} cells, {len(todo) - len(pending)} done, {len(plan)} to run; "
          "updates " + ", ".join(f"{env} {v} {prof.updates(v, env)}"
                                 for env, v in sorted({(s.env, s.victim) for s in todo})), flush=True)
    if args.dry_run:
        for s in plan:
            print(f"{s.stage}: {s.env} {s.victim} {s.method} budget {s.budget} rewrite {s.rewrite} seed {s.seed}: "
                  f"{prof.updates(s.victim, s.env)} updates")
        return 0

    filt = None
    if args.refresh_audits or any(s.method != "clean" for s in plan):
        binary = find_filter_binary(build=True)
        if binary is None:
            raise SystemExit("sapa-filter binary not found (set SAPA_FILTER_BIN or build it)")
        filt = Filter(binary)
        print(f"filter: {filt.version} ({binary})", flush=True)
        for m in sorted({s.method for s in plan} - {"clean"}):
            if not filt.supports(METHODS[m]):
                print(f"skip {m}: this sapa-filter has no selector {METHODS[m]!r}", flush=True)
                plan = [s for s in plan if s.method != m]
    prep.filt = filt  # looked up only once the plan needs it
    if args.refresh_audits:
        print(f"{refresh_audits(prep, args.results, args.stages)} records re-audited", flush=True)

    def one(spec: Spec):
        try:
            cell, extra, log = prep.prepare(spec)
        except FileNotFoundError as e:  # no exported policies yet: checked again at the next cell
            print(f"skip {spec.env} {spec.victim} {spec.method}: {e}", file=sys.stderr, flush=True)
            return SKIPPED
        except RuntimeError as e:  # a failed fit, poisoning or audit: reported, the others go on
            print(f"skip {spec}: {e}", file=sys.stderr, flush=True)
            return None
        rec = run_cell_subprocess(cell, extra, log, args.results)
        if isinstance(rec, dict) and rec.get("detector_auc") is not None:
            print(f"  {spec.stage} {spec.method} b{spec.budget} {spec.rewrite}: detector AUC "
                  f"{rec['detector_auc']:.3f}", flush=True)
        return rec

    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        outcomes = list(pool.map(one, plan))
    failed = sum(o is None for o in outcomes)
    skipped = sum(o == SKIPPED for o in outcomes)
    print(f"{len(plan) - failed - skipped} cells run, {failed} failed, {skipped} skipped; results in {args.results}",
          flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
