"""The trusted-clean defender on every proof row: the label-free detectors (density, inverse
dynamics) fitted on a clean 5 % of the trajectories that the defender is assumed to hold, beside
the same detectors fitted on the poisoned file itself (the matrix's audit, in each cell record).
No victim is trained here.

    $PY -m eval.trusted --env Hopper-v5            # the eight headline configurations
    $PY -m eval.trusted --env Hopper-v5 --every    # every poisoned file a proof cell trained on

The files are the ones the proof cells trained on, found from their records (by the poisoned
file's sha256, so a file that was remade and no longer matches is refused, not audited). The
subset is eval.region's (same seed, same file), so its audits are reused. Each result is appended
to `results/trusted.jsonl` as it comes, keyed by the poisoned file's sha256: a rerun replaces it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import dataset
from .filter_cli import Filter
from .matrix import PROFILES
from .paths import find_filter_binary
from .prepare import Prep
from .region import TRUSTED_FRACTION, figures, trusted_audit, trusted_subset_of
from .report_headline import HEADLINE_COLUMNS, configuration_of, headline_records
from .results import RESULTS, TRUSTED as TRUSTED_RESULTS, from_cache_ref, read_results, replace_result, to_cache_ref


def files_to_audit(records: list[dict], env: str, every: bool) -> list[dict]:
    """One record per poisoned file the proof profile's cells on `env` trained on (attack seed
    kept), the headline configurations only unless `every`."""
    if every:
        chosen = [r for r in records if r.get("profile") == "proof" and r.get("defence") is None]
    else:
        chosen = [r for r in headline_records(records, 0.1, every_attack_seed=True)
                  if configuration_of(r) in HEADLINE_COLUMNS]
    out: dict[str, dict] = {}
    for r in chosen:
        if r["env"] == env and r["method"] != "clean":
            out.setdefault(r["dataset_sha256"], r)
    return list(out.values())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", required=True)
    ap.add_argument("--every", action="store_true", help="every poisoned file of a proof cell, not only the "
                    "headline configurations")
    ap.add_argument("--seed", type=int, default=0, help="the trusted subset's seed (eval.region's)")
    ap.add_argument("--cells", type=Path, default=RESULTS)
    ap.add_argument("--results", type=Path, default=TRUSTED_RESULTS)
    args = ap.parse_args(argv)
    binary = find_filter_binary(build=True)
    if binary is None:
        raise SystemExit("sapa-filter binary not found (set SAPA_FILTER_BIN or build it)")
    filt = Filter(binary)
    prep = Prep(filt, PROFILES["proof"])
    clean = prep.datasets(args.env).dataset
    subset = trusted_subset_of(prep, args.env, args.seed)
    done = {r["poisoned_sha256"] for r in read_results(args.results)}
    todo = files_to_audit(read_results(args.cells), args.env, args.every)
    print(f"{len(todo)} poisoned files on {args.env}, {sum(r['dataset_sha256'] in done for r in todo)} already audited",
          flush=True)
    for rec in todo:
        if rec["dataset_sha256"] in done:
            continue
        poisoned = from_cache_ref(rec["dataset"])
        if not poisoned.exists() or dataset.sha256(poisoned) != rec["dataset_sha256"]:
            print(f"skip {poisoned.name}: not in this cache as the cells trained on it", flush=True)
            continue
        bundle = prep.bundle(args.env, rec.get("attack_seed") or 0)
        report = trusted_audit(filt, clean, poisoned, bundle, subset)
        entry = {"env": args.env, "method": rec["method"], "rewrite": rec.get("rewrite"), "budget": rec.get("budget"),
                 "attack_seed": rec.get("attack_seed") or 0, "poisoned": to_cache_ref(poisoned),
                 "poisoned_sha256": rec["dataset_sha256"], "bundle_digest": rec.get("bundle_digest"),
                 "filter_version": filt.version, "trusted_fraction": TRUSTED_FRACTION, "trusted_seed": args.seed,
                 "changed_rows": report["changed_rows"], "defenders": figures(report)}
        replace_result(entry, "poisoned_sha256", args.results)
        print(f"{poisoned.name}: " + ", ".join(f"{k} {v['separation']:.3f}" for k, v in entry["defenders"].items()),
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
