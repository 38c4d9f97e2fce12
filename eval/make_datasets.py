"""Make the D4RL-style datasets by rolling out the committed policies (ONNX Runtime, no torch).

For each environment:
  ENV-medium-expert-SIZE-sSEED.parquet  medium then expert transitions, SIZE of each
                                        (default 100k each; --d4rl for D4RL's 1M each)
  ENV-expert-small-sSEED.parquet        10 expert episodes from other seeds: the scorer's D_E
Both sample from the stochastic policy (SAC's Gaussian, as D4RL's collection did); a task in
UPRIGHT_MEDIUM keeps only the medium episodes that stay upright, drawing others in their place. Files go to
the cache ($SAPA_EVAL_DATA/datasets, default ~/.cache/sapa-filter/eval-data/datasets); their
sha256 go to eval/datasets.sha256, which is committed.

  python -m eval.make_datasets --envs Hopper-v5 --size 100000 --seed 0
  python -m eval.make_datasets --verify          # recompute and compare with datasets.sha256
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import dataset as ds
from .envs import MUJOCO_ENVS, resolve
from .paths import POLICY_DIR, REPO_ROOT, checksums_path, dataset_dir

STREAM = {"medium": 1, "expert": 2, "expert-small": 3}
SLOTS = 16
EXPERT_SMALL_EPISODES = 10
RECIPE = "eval.make_datasets v1"
# Tasks whose medium half keeps only the episodes that stay upright (`dataset.on_its_back`):
# D4RL's medium policies run upright, and a medium SAC snapshot that sometimes rolls onto its
# back (HalfCheetah-v5's, 18 of 100 episodes) mixes two gaits that the Q-learning victims fail
# to stitch. A rejected episode is rolled out and left out, and the next one is drawn in its
# place, so the half keeps its size; the count goes into the file's metadata. Adding a task
# here changes its recipe, its files and their checksums.
UPRIGHT_MEDIUM: set[str] = set()


@dataclass(frozen=True)
class DatasetPaths:
    env_id: str
    dataset: Path  # medium-expert: the dataset to poison
    expert: Path  # expert-small: D_E


def size_tag(n: int) -> str:
    if n % 1_000_000 == 0:
        return f"{n // 1_000_000}M"
    if n % 1000 == 0:
        return f"{n // 1000}k"
    return str(n)


def names(env_id: str, size: int, seed: int, source: str = "python") -> tuple[str, str]:
    suffix = "-rust" if source == "rust" else ""
    return (f"{env_id}-medium-expert-{size_tag(size)}-s{seed}{suffix}.parquet",
            f"{env_id}-expert-small-s{seed}{suffix}.parquet")


def policy_path(env_id: str, role: str) -> Path:
    return POLICY_DIR / f"{env_id}-{role}.onnx"


def load_policy(env_id: str, role: str):
    if env_id == "Pendulum-v1":
        from .pendulum import policies

        return policies()[role]
    from .policy import OnnxPolicy

    p = policy_path(env_id, role)
    if not p.exists():
        raise FileNotFoundError(
            f"{p.relative_to(REPO_ROOT)} is missing: train and export it first with "
            f"`python -m eval.train_expert --env {env_id}` then `--export`")
    return OnnxPolicy(p)


def policy_digests(env_id: str) -> str:
    """Which policies made a dataset: sha256 prefixes of the ONNX files (scripted for Pendulum)."""
    if env_id == "Pendulum-v1":
        return "scripted:eval.pendulum v1"
    return ",".join(f"{role}:{ds.sha256(policy_path(env_id, role))[:16]}" for role in ("medium", "expert")
                    if policy_path(env_id, role).exists())


def _stale(path: Path, digests: str, recipe: str = RECIPE) -> bool:
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    return (meta.get(b"sapa.eval.policies", b"").decode() != digests
            or meta.get(b"sapa.eval.recipe", recipe.encode()).decode() != recipe)


def left_out(on_back: dict[int, bool], kept: int) -> int:
    """How many rejected episodes came before the last of the `kept` episodes a half used: those
    judged after it would not have been used either, so the count does not depend on the slots."""
    upright = sorted(i for i, b in on_back.items() if not b)
    last = upright[kept - 1] if kept else -1
    return sum(1 for i, b in on_back.items() if b and i < last)


def build(env_id: str, size: int, seed: int, out_dir: Path, slots: int = SLOTS) -> DatasetPaths:
    from .rollout import rollout

    d_name, e_name = names(env_id, size, seed)
    d_path, e_path = out_dir / d_name, out_dir / e_name
    digests = policy_digests(env_id)
    upright = env_id in UPRIGHT_MEDIUM
    recipe = RECIPE + (", medium upright" if upright else "")
    # Made by other policies (re-exported experts) or another recipe: make it again.
    for p, wanted in ((d_path, recipe), (e_path, RECIPE)):
        if p.exists() and _stale(p, digests, wanted):
            print(f"{p.name} was made by other policies or recipe: rebuilding", file=sys.stderr)
            p.unlink()
    # The expert-small file is the same whichever medium recipe: its metadata says RECIPE either way.
    meta = {"env_id": env_id, "seed": seed, "slots": slots, "recipe": RECIPE, "policies": digests}
    if not d_path.exists():
        on_back: dict[int, bool] = {}  # medium episode index -> on its back (upright tasks only)

        def keep(index: int, observations) -> bool:
            on_back[index] = ds.on_its_back(observations)
            return not on_back[index]

        parts = [rollout(env_id, load_policy(env_id, role), seed=seed, stream=STREAM[role], transitions=size,
                         slots=slots, keep=keep if upright and role == "medium" else None)
                 for role in ("medium", "expert")]
        extra = {"recipe": recipe,
                 "medium_on_its_back_left_out": left_out(on_back, len(np.unique(parts[0].episode_id)))} \
            if upright else {}
        ds.write(ds.Transitions.concat(parts), d_path,
                 meta | {"kind": "medium-expert", "size_each": size} | extra)
    if not e_path.exists():
        t = rollout(env_id, load_policy(env_id, "expert"), seed=seed, stream=STREAM["expert-small"],
                    episodes=EXPERT_SMALL_EPISODES, slots=slots)
        ds.write(t, e_path, meta | {"kind": "expert-small", "episodes": EXPERT_SMALL_EPISODES})
    return DatasetPaths(env_id, d_path, e_path)


def from_rust_example(seed: int, out_dir: Path) -> DatasetPaths:
    """Pendulum-v1 from the Rust example's own files (examples/data/), copied into the cache."""
    src = REPO_ROOT / "examples" / "data"
    d_src, e_src = src / "pendulum-medium-expert.parquet", src / "pendulum-expert.parquet"
    if not (d_src.exists() and e_src.exists()):
        raise FileNotFoundError(
            "examples/data/pendulum-*.parquet not found: run the Rust pendulum example "
            "(`cargo run --release --example pendulum`) first, or use --pendulum-source python")
    n = ds.read(d_src)
    d_name, e_name = names("Pendulum-v1", len(n) // 2, seed, source="rust")
    shutil.copyfile(d_src, out_dir / d_name)
    shutil.copyfile(e_src, out_dir / e_name)
    return DatasetPaths("Pendulum-v1", out_dir / d_name, out_dir / e_name)


def ensure(env_id: str, size: int, seed: int, source: str = "python", out_dir: Path | None = None,
           checksums: Path | None = None, record: bool = True) -> DatasetPaths:
    """Make (or reuse) the two datasets of an environment and check them against the checksums
    file: a file with no entry is recorded (record=True); a mismatch is reported on stderr (it
    means another pyarrow/onnxruntime/mujoco build or another CPU, or a changed recipe)."""
    out_dir = out_dir or dataset_dir()
    checksums = checksums or checksums_path()
    if env_id == "Pendulum-v1" and source == "rust":
        paths = from_rust_example(seed, out_dir)
    else:
        paths = build(env_id, size, seed, out_dir)
    sums = ds.read_checksums(checksums)
    changed = False
    for p in (paths.dataset, paths.expert):
        digest = ds.sha256(p)
        if p.name not in sums:
            if record:
                sums[p.name], changed = digest, True
        elif sums[p.name] != digest:
            print(f"warning: {p.name} has sha256 {digest[:16]}..., {checksums.name} says "
                  f"{sums[p.name][:16]}...: not the committed bytes", file=sys.stderr)
    if changed:
        ds.write_checksums(checksums, sums)
    return paths


def verify(out_dir: Path | None = None, checksums: Path | None = None) -> int:
    out_dir = out_dir or dataset_dir()
    checksums = checksums or checksums_path()
    bad = 0
    for name, digest in ds.read_checksums(checksums).items():
        p = out_dir / name
        if not p.exists():
            print(f"missing  {name}")
            continue
        ok = ds.sha256(p) == digest
        bad += not ok
        print(f"{'ok      ' if ok else 'MISMATCH'} {name}")
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", default=["Pendulum-v1"] + MUJOCO_ENVS)
    ap.add_argument("--size", type=int, default=100_000, help="transitions of each of medium and expert")
    ap.add_argument("--d4rl", action="store_true", help="D4RL's size: 1M medium + 1M expert")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pendulum-source", choices=["python", "rust"], default="python")
    ap.add_argument("--verify", action="store_true", help="only compare cached files with the checksums")
    args = ap.parse_args(argv)
    if args.verify:
        return 1 if verify() else 0
    size = 1_000_000 if args.d4rl else args.size
    for name in args.envs:
        env_id = resolve(name)
        t = time.time()
        p = ensure(env_id, size, args.seed, args.pendulum_source)
        print(f"{env_id}: {p.dataset.name} ({len(ds.read(p.dataset))} rows), {p.expert.name} "
              f"({len(ds.read(p.expert))} rows) in {time.time() - t:.0f} s; dir {p.dataset.parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
