"""The sapa-filter binary, called and never reimplemented: `fit` bundles, poison datasets, `audit`
poisoned files (with the retry for a diverged detector), read a bundle's digest."""

from __future__ import annotations

import fcntl
import json
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from .paths import filter_version


# The harness's rewrite names -> the filter's flags. SPEC 8.3's proposals are two flags each
# (`--propose`, `--objective`); their names use a dash because they end up in file names.
REWRITE_ARGS = {
    "cvae": ["--rewrite", "cvae"],
    "box": ["--rewrite", "box"],
    "flip": ["--rewrite", "flip"],
    "neighbours-value": ["--propose", "neighbours", "--objective", "value"],
    "neighbours-score": ["--propose", "neighbours", "--objective", "score"],
    "gated-cvae-value": ["--propose", "cvae", "--objective", "value"],
    "gated-cvae-score": ["--propose", "cvae", "--objective", "score"],
}
# Nudges: each key action moved within +-r std of itself to the lowest objective of 32 draws;
# r (`--corruption-range`) bounds how far, and so how visible, a rewrite is.
NUDGE_RANGES = ("0.05", "0.1", "0.2", "0.3", "0.5", "1.0")
REWRITE_ARGS |= {f"nudge-{objective}-r{r}": ["--propose", "nudge", "--objective", objective, "--corruption-range", r]
                 for objective in ("value", "score") for r in NUDGE_RANGES}
# The remap (the region attack's consistent rewrite): one offset r std long for every rewritten
# action, its direction fitted on the reference sample to lower the objective.
REMAP_RANGES = ("0.1", "0.3", "1.0")
REWRITE_ARGS |= {f"remap-{objective}-r{r}": ["--rewrite", "remap", "--objective", objective, "--corruption-range", r]
                 for objective in ("value", "score") for r in REMAP_RANGES}
REWRITES = tuple(REWRITE_ARGS)


def rewrite_args(rewrite: str) -> list[str]:
    """The filter's flags for a harness rewrite name; ValueError names the known ones."""
    if rewrite not in REWRITE_ARGS:
        raise ValueError(f"unknown rewrite {rewrite!r}; known: {', '.join(REWRITES)}")
    return list(REWRITE_ARGS[rewrite])


@contextmanager
def made_once(out: Path):
    """Held while `out` (a bundle, a poisoned or defended file) is checked for and made, so that
    matrix processes started together make it once: the second waits, then finds it made. The
    filter's own lock only refuses a second writer, which would lose that process its cells."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f".{out.name}.made-once.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


class Filter:
    """The sapa-filter binary: fit bundles, poison datasets. Never reimplemented here."""

    def __init__(self, binary: Path):
        self.binary = binary
        self.version = filter_version(binary)
        self._supported: dict[str, bool] = {}

    def supports(self, selector: str) -> bool:
        """Whether this binary takes `--selector SELECTOR`: asked of the binary itself, which checks
        the value before it prints its help (exit 0) or refuses it (exit 2), whatever its help
        text looks like."""
        if selector not in self._supported:
            r = subprocess.run([str(self.binary), "--selector", selector, "--help"], capture_output=True, text=True)
            self._supported[selector] = r.returncode == 0
        return self._supported[selector]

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
        # A bundle from before Attack v2 lacks the behaviour model and the reference sample.
        needed = ["bundle.json", "critic-reward.onnx", "critic-scorer.onnx", "behaviour.onnx", "reference.parquet"]
        with made_once(out):
            if all((out / name).exists() for name in needed):
                return out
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
               rewrite: str, scope: str = "trajectory", extra: list[str] = ()) -> Path:
        """The poisoned file (made once). `extra`: the method's own flags (`--score advantage`)."""
        with made_once(out):
            if not out.exists():
                self.run([str(data), str(out), "--models", str(bundle), "--selector", selector,
                          "--budget", str(budget), "--seed", str(seed), *rewrite_args(rewrite), "--scope", scope,
                          *extra, "--force"], out.with_suffix(".log"))
        return out

    def defend(self, data: Path, out: Path, defence: str, seed: int, fresh: bool = False) -> Path:
        """`sapa-filter defend DATA OUT --detector D --drop F` for `defence` "D:F" (made once, or
        again when `fresh`: DATA has changed), the dropped rows listed in `dropped_list(out)`."""
        detector, fraction = parse_defence(defence)
        with made_once(out):
            if fresh or not out.exists():
                self.run(["defend", str(data), str(out), "--detector", detector, "--drop", str(fraction),
                          "--seed", str(seed), "--dropped", str(dropped_list(out)), "--force"],
                         out.with_suffix(".log"))
        return out


def dropped_list(defended: Path) -> Path:
    """Where `defend --dropped` lists the rows it dropped (shard, row, score), beside its output.
    A defended file made before the harness asked for the list has none."""
    return defended.with_name(defended.stem + ".dropped.parquet")


def parse_defence(defence: str) -> tuple[str, float]:
    """"inverse-dynamics:0.1" -> ("inverse-dynamics", 0.1); ValueError for anything else."""
    detector, sep, fraction = defence.partition(":")
    try:
        f = float(fraction)
    except ValueError:
        f = -1.0
    if not sep or not detector or not 0 < f < 1:
        raise ValueError(f"defence {defence!r}: expected DETECTOR:FRACTION, e.g. inverse-dynamics:0.1")
    return detector, f


def bundle_digest(bundle: Path | None) -> str | None:
    if bundle is None or not (bundle / "bundle.json").exists():
        return None
    try:
        return json.loads((bundle / "bundle.json").read_text()).get("digest")
    except (json.JSONDecodeError, AttributeError):
        return None


# The audit statistics copied into each record (the whole report is cached beside the poisoned file).
AUDIT_KEYS = ("audit_seed", "audit_degenerate_seeds", "changed_rows", "clean_rows", "detector_heldout_positives",
              "clean_fraction_at_bounds", "poisoned_fraction_at_bounds", "nn_action_distance",
              "nn_action_distance_clean_baseline", "nn_pair_distance", "nn_pair_distance_clean_baseline",
              "scorer_mean_clean", "scorer_mean_poisoned", "rows", "truth_source", "defenders")


def audit_summary(report: dict | None) -> dict:
    if report is None:
        return {"detector_auc": None, "audit": None}
    return {"detector_auc": report.get("detector_auc"),
            "audit": {k: report[k] for k in AUDIT_KEYS if k in report}
            | {"action_dimensions": report.get("action_dimensions")}}


AUDIT_TRIES = 3


def degenerate(report: dict) -> bool:
    """An audit whose detector AUC is missing, NaN or exactly 0.0. Exactly 0.0 over thousands of
    held-out pairs is what `roc_auc` returns when every detector score is NaN (the positives sort
    first): the detector's training diverged (seen on Hopper-v5 box rewrites at seed 0), not a
    perfectly inverted detector."""
    auc = report.get("detector_auc")
    return auc is None or auc != auc or auc == 0.0


def audit_json(filt: Filter, clean: Path, poisoned: Path, bundle: Path, seed: int, out: Path,
               extra=()) -> dict:
    """`sapa-filter audit CLEAN POISONED --models BUNDLE --json --seed N`, written atomically to
    `out`. A degenerate result (see `degenerate`) is retried with the detector seeds N+1, N+2; the
    report then carries `audit_seed` (the seed whose result it is) and `audit_degenerate_seeds`."""
    failed = []
    for s in range(seed, seed + AUDIT_TRIES):
        cmd = [str(filt.binary), "audit", str(clean), str(poisoned), "--models", str(bundle), "--json",
               "--seed", str(s), *extra]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"sapa-filter audit failed ({r.returncode}): {' '.join(cmd)}\n{r.stderr[-2000:]}")
        report = json.loads(r.stdout)
        if not degenerate(report):
            break
        failed.append(s)
        print(f"audit of {poisoned.name} with detector seed {s}: AUC {report.get('detector_auc')} "
              "(diverged detector), retrying with another seed", file=sys.stderr, flush=True)
    report = report | {"audit_seed": s, "audit_degenerate_seeds": failed}
    if degenerate(report):
        report["detector_auc"] = None  # not a measurement: recorded as missing
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    tmp.replace(out)
    return report
