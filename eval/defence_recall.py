"""How much of each attack a defence removes, without training a victim: for each configuration,
the poisoned file and what `sapa-filter defend` leaves of it (both made once, in the cache, as the
matrix makes them), and the share of the attack's rewritten rows among the rows it dropped.

    $PY -m eval.defence_recall --env Hopper-v5 --defence inverse-dynamics:0.1 \
        --configs rs:neighbours-value tss:neighbours-value sapa:neighbours-value rfas:neighbours-value

Defended cells record the same counts (`defence_poisoned_dropped` of `defence_poisoned_rows`);
this counts them for configurations whose cells ran before the harness did, into
`results/defences.jsonl` keyed by the defended file's sha256 (one record a file: a rerun replaces
it), where `eval.report` looks a defended cell's file up when its record lacks the counts.
"""

from __future__ import annotations

import argparse

from pathlib import Path

from . import dataset
from .cells import METHODS
from .filter_cli import Filter
from .matrix import PROFILES
from .paths import find_filter_binary
from .prepare import Prep
from .results import DEFENCES, replace_result, to_cache_ref


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--profile", default="proof", choices=sorted(PROFILES))
    ap.add_argument("--defence", default="inverse-dynamics:0.1", help="DETECTOR:FRACTION, as the matrix's --defence")
    ap.add_argument("--budget", type=float, default=0.1)
    ap.add_argument("--results", type=Path, default=DEFENCES)
    ap.add_argument("--configs", nargs="+", required=True, metavar="METHOD:REWRITE",
                    help="e.g. sapa:neighbours-value riql-adversarial:cvae")
    args = ap.parse_args(argv)
    binary = find_filter_binary(build=True)
    if binary is None:
        raise SystemExit("sapa-filter binary not found (set SAPA_FILTER_BIN or build it)")
    prep = Prep(Filter(binary), PROFILES[args.profile], audit=False)
    print("| configuration | rows dropped | poisoned rows | poisoned rows dropped |")
    print("| --- | --- | --- | --- |")
    for config in args.configs:
        method, _, rewrite = config.partition(":")
        if METHODS.get(method) is None or not rewrite:
            raise SystemExit(f"{config!r}: expected METHOD:REWRITE with an attack method")
        # The victim and its seed do not matter here: the files depend on the attack seed only.
        cell, fields = prep.cell(args.env, "iql", method, 0, args.budget, rewrite, defence=args.defence)
        k, m = fields.get("defence_poisoned_dropped"), fields.get("defence_poisoned_rows")
        if m:
            record(args.results, {"env": args.env, "profile": args.profile, "method": method, "rewrite": rewrite,
                                  "budget": args.budget, "defence": args.defence,
                                  "defended": to_cache_ref(Path(cell.dataset)),
                                  "defended_sha256": dataset.sha256(Path(cell.dataset)),
                                  "bundle_digest": fields.get("bundle_digest"), "filter_version": fields.get("filter_version")}
                   | {key: fields[key] for key in ("defence_rows", "defence_dropped", "defence_poisoned_rows",
                                                   "defence_poisoned_dropped")})
        share = "not listed" if not m else f"{100 * k / m:.1f} % ({k} of {m})"
        print(f"| {method} + {rewrite} | {fields.get('defence_dropped')} of {fields.get('defence_rows')} | {m} | {share} |",
              flush=True)
    return 0


def record(path: Path, rec: dict) -> None:
    """Adds `rec` to the results file, replacing an earlier record of the same defended file."""
    replace_result(rec, "defended_sha256", path)


if __name__ == "__main__":
    raise SystemExit(main())
