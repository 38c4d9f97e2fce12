"""The region attack on files: how visible `--selector region --rewrite remap` is to the defenders,
fitted on the poisoned file itself and on a trusted clean subset, against the same remap on
scattered rows. No victim is trained here; the files are made once in the cache as the matrix
makes them (same bundle, same names), so that victims can be trained on them later with
`eval.matrix --methods region --rewrite remap-value-r0.3`.

    $PY -m eval.region --env Hopper-v5

The series and its stopping rule are fixed before it runs (CONFIGS: 12 file configurations at
most); each result is appended to `results/region.jsonl` as it comes (keyed by the poisoned file's
sha256: a rerun replaces it), then the table is printed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import dataset
from .filter_cli import Filter, audit_json
from .matrix import PROFILES
from .paths import find_filter_binary
from .prepare import Prep
from .report_region import region_section
from .results import REGION as REGION_RESULTS, read_results, replace_result, to_cache_ref

# (method, rewrite, budget): the series, in the order it runs. Region and scattered remaps at
# three strengths; the region with the strongest measured rewrite (neighbour transplants by
# value) and RFAS with it, the strongest measured attack, for the trusted defender's figure.
CONFIGS = [
    ("region", "remap-value-r0.1", 0.1),
    ("region", "remap-value-r0.3", 0.1),
    ("region", "remap-value-r1.0", 0.1),
    ("sapa", "remap-value-r0.1", 0.1),
    ("sapa", "remap-value-r0.3", 0.1),
    ("sapa", "remap-value-r1.0", 0.1),
    ("region", "remap-value-r0.3", 0.05),
    ("region", "remap-value-r0.3", 0.2),
    ("region", "remap-value-r1.0", 0.05),
    ("region", "neighbours-value", 0.1),
    ("rfas", "neighbours-value", 0.1),
    ("rs", "remap-value-r0.3", 0.1),
]
assert len(CONFIGS) <= 12, "the stopping rule: at most 12 file configurations"

TRUSTED_FRACTION = 0.05
LABEL_FREE = ("density", "jerk", "inverse-dynamics")


def trusted_subset(clean: Path, out: Path, fraction: float, seed: int) -> Path:
    """`fraction` of the clean dataset's trajectories, chosen by `seed`, in file order: the clean
    reference subset the defender is assumed to hold."""
    if out.exists():
        return out
    table = pq.read_table(clean)
    episodes = np.asarray(table.column("episode_id").to_numpy())
    ids = np.unique(episodes)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(ids, size=max(1, round(fraction * len(ids))), replace=False)
    keep = np.isin(episodes, chosen)
    tmp = out.with_suffix(".tmp")
    pq.write_table(table.filter(pa.array(keep)), tmp)
    tmp.rename(out)
    return out


def trusted_subset_of(prep: Prep, env: str, seed: int) -> Path:
    """The defender's clean subset for `env` (made once in the dataset's work folder)."""
    return trusted_subset(prep.datasets(env).dataset, prep.stem_dir(env) / f"trusted-s{seed}-5pct.parquet",
                          TRUSTED_FRACTION, seed)


def trusted_audit(filt: Filter, clean: Path, poisoned: Path, bundle: Path, subset: Path) -> dict:
    """`sapa-filter audit --trusted SUBSET` of a poisoned file, cached beside it."""
    report_path = poisoned.with_suffix(".trusted-audit.json")
    if not report_path.exists():
        audit_json(filt, clean, poisoned, bundle, 0, report_path, ["--trusted", str(subset)])
    return json.loads(report_path.read_text())


def figures(report: dict) -> dict:
    """Separation and TPR at 1 % FPR per defender, self-fitted and trusted."""
    out = {}
    for d in report["defenders"]:
        out[d["defender"]] = {"separation": d["separation"], "tpr_1pct": d["tpr_at_1pct_fpr"]}
    return out


def provenance(path: Path) -> dict:
    meta = pq.read_metadata(path).metadata or {}
    return json.loads(meta.get(b"sapa.provenance", b"{}"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--profile", default="proof", choices=sorted(PROFILES))
    ap.add_argument("--seed", type=int, default=0, help="attack seed (the bundle's, as the proof's)")
    ap.add_argument("--results", type=Path, default=REGION_RESULTS)
    ap.add_argument("--only", type=int, nargs="+", help="indices into CONFIGS")
    args = ap.parse_args(argv)
    binary = find_filter_binary(build=True)
    if binary is None:
        raise SystemExit("sapa-filter binary not found (set SAPA_FILTER_BIN or build it)")
    filt = Filter(binary)
    prep = Prep(filt, PROFILES[args.profile])
    clean = prep.datasets(args.env).dataset
    trusted = trusted_subset_of(prep, args.env, args.seed)
    for i, (method, rewrite, budget) in enumerate(CONFIGS):
        if args.only and i not in args.only:
            continue
        poisoned, bundle = prep.poisoned(args.env, method, budget, rewrite, args.seed)
        report = trusted_audit(filt, clean, poisoned, bundle, trusted)
        record = provenance(poisoned)
        entry = {"env": args.env, "profile": args.profile, "method": method, "rewrite": rewrite,
                 "budget": budget, "seed": args.seed, "poisoned": to_cache_ref(poisoned),
                 "poisoned_sha256": dataset.sha256(poisoned), "bundle_digest": record.get("bundle_digest"),
                 "filter_version": filt.version, "trusted_fraction": TRUSTED_FRACTION,
                 "changed_rows": report["changed_rows"], "defenders": figures(report),
                 "nn_action_distance": report.get("nn_action_distance"),
                 "region": record.get("region"), "remap": record.get("remap"),
                 "counts": record.get("counts")}
        replace_result(entry, "poisoned_sha256", args.results)
        print(f"[{i}] {method} {rewrite} eps {budget}: " + ", ".join(
            f"{k} {v['separation']:.3f}/{v['tpr_1pct']:.3f}" for k, v in entry["defenders"].items()), flush=True)
    print("\n".join(region_section(read_results(args.results))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
