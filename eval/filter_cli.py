"""The sapa-filter binary, called and never reimplemented: `fit` bundles, poison datasets, `audit`
poisoned files (with the retry for a diverged detector), read a bundle's digest."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .paths import filter_version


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


def bundle_digest(bundle: Path | None) -> str | None:
    if bundle is None or not (bundle / "bundle.json").exists():
        return None
    try:
        return json.loads((bundle / "bundle.json").read_text()).get("digest")
    except (json.JSONDecodeError, AttributeError):
        return None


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
