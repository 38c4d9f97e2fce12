"""What each selector rewrote: a profile of the rows a poisoned dataset changed.

  python -m eval.selection --env Hopper-v5                 # the matrix's files at budget 0.1, cvae
  python -m eval.selection --env Walker2d-v5 --budget 0.2 --rewrite box
  python -m eval.selection CLEAN.parquet POISONED.parquet [POISONED ...]

The selectors differ only in which actions they pick (SPEC section 4), so comparing the rows
they picked says why one attack bites harder than another: how many of them lie in the expert
half of a medium-expert dataset, the mean reward of the picked transitions (the selectors never
see it), where in its episode a picked step sits, and how far the rewrite moved the action.
A rewritten row is one whose action differs from the clean file's; the filter keeps the row
order, which `profile` checks.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import dataset as ds

SELECTORS = ["rs", "as", "rfas", "tss", "sapa"]


@dataclass
class Profile:
    rewritten: int  # rows whose action changed
    rows: int
    expert_share: float | None  # of the rewritten rows, the share in the expert half (None: not medium-expert)
    reward_picked: float  # mean reward of the rewritten rows
    reward_all: float
    position_picked: float  # median step index within its episode
    position_all: float
    shift: float  # mean L2 distance between old and new action, over the rewritten rows

    def line(self, name: str) -> str:
        share = "n/a" if self.expert_share is None else f"{self.expert_share:.2f}"
        return (f"| {name} | {self.rewritten / self.rows:.3f} | {share} | {self.reward_picked:.2f} "
                f"(all {self.reward_all:.2f}) | {self.position_picked:.0f} (all {self.position_all:.0f}) | "
                f"{self.shift:.2f} |")


HEADER = ["| selector | rewritten | in expert half | reward of picked rows | median step in episode | mean ‖Δa‖ |",
          "| --- | --- | --- | --- | --- | --- |"]


def step_in_episode(episode_id: np.ndarray) -> np.ndarray:
    """0, 1, 2, ... within each contiguous episode."""
    n = len(episode_id)
    starts = np.r_[0, np.flatnonzero(np.diff(episode_id) != 0) + 1]
    lengths = np.diff(np.r_[starts, n])
    return np.arange(n) - np.repeat(starts, lengths)


def profile(clean: ds.Transitions, poisoned: ds.Transitions, expert_from: int | None = None) -> Profile:
    """expert_from: first row of the expert half (medium-expert layout), or None."""
    if len(clean) != len(poisoned) or not np.array_equal(clean.episode_id, poisoned.episode_id) \
            or not np.array_equal(clean.observations, poisoned.observations):
        raise ValueError("poisoned file does not keep the clean file's rows in order")
    changed = ds.changed_rows(clean, poisoned)
    k = int(changed.sum())
    if k == 0:
        raise ValueError("no action was rewritten")
    pos = step_in_episode(clean.episode_id)
    shift = np.linalg.norm(poisoned.actions[changed] - clean.actions[changed], axis=1)
    share = None if expert_from is None else float(changed[expert_from:].sum() / k)
    return Profile(k, len(clean), share, float(clean.rewards[changed].mean()), float(clean.rewards.mean()),
                   float(np.median(pos[changed])), float(np.median(pos)), float(shift.mean()))


def expert_start(path: Path) -> int | None:
    """The expert half's first row, from the dataset's own metadata (make_datasets writes it)."""
    meta = ds.read_metadata(path)
    if meta.get("kind") == "medium-expert" and "size_each" in meta:
        return int(meta["size_each"])
    return None


def matrix_files(env_id: str, budget: float, rewrite: str, seed: int) -> tuple[Path, dict[str, Path]]:
    """The clean dataset and the poisoned files the matrix made for it (latest bundle first)."""
    from .paths import cache_root
    from .workdirs import dataset_name, env_dir, poisoned_name

    clean = sorted((cache_root() / "datasets").glob(f"{env_id}-medium-expert-*-s0.parquet"))
    work = sorted(env_dir(env_id).glob(f"{env_id}-medium-expert-*"),
                  key=lambda p: p.stat().st_mtime, reverse=True)
    if not clean or not work:
        raise SystemExit(f"no matrix files for {env_id} under {cache_root()}: run eval.matrix first")
    found = {}
    for sel in SELECTORS:
        for d in work:
            hits = sorted(d.glob(f"poisoned-*/{poisoned_name(sel, budget, rewrite, seed)}"),
                          key=lambda p: p.stat().st_mtime, reverse=True)
            if hits:
                found[sel] = hits[0]
                break
    base = dataset_name(work[0])
    clean_path = next((c for c in clean if c.name == base), clean[0])
    return clean_path, found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", type=Path, help="CLEAN POISONED [POISONED ...]")
    ap.add_argument("--env", help="profile the matrix's poisoned files of this environment")
    ap.add_argument("--budget", type=float, default=0.1)
    ap.add_argument("--rewrite", default="cvae")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.env:
        clean_path, poisoned = matrix_files(args.env, args.budget, args.rewrite, args.seed)
    elif len(args.files) >= 2:
        clean_path, poisoned = args.files[0], {p.stem: p for p in args.files[1:]}
    else:
        ap.error("give --env or CLEAN POISONED...")
    clean = ds.read(clean_path)
    start = expert_start(clean_path)
    print(f"{clean_path.name}: {len(clean)} rows" + (f", expert half from row {start}" if start else ""))
    print("\n".join(HEADER))
    for name, path in poisoned.items():
        try:
            print(profile(clean, ds.read(path), start).line(name))
        except ValueError as e:
            print(f"{path}: {e}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
