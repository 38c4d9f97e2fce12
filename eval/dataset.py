"""Datasets in the D4RL layout, as Parquet: the one format the filter and the harness share.

One row per transition, in trajectory order:
  observations fixed_size_list<float32>[obs_dim], actions fixed_size_list<float32>[act_dim],
  rewards float32, terminals bool, timeouts bool, episode_id int64.
Written with zstd. For a fixed pyarrow version the bytes are a pure function of the arrays, so a
sha256 of the file is a fair check of determinism.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

COLUMNS = ["observations", "actions", "rewards", "terminals", "timeouts", "episode_id"]


def vector_type(dim: int) -> pa.DataType:
    """fixed_size_list<item: float32 not null>[dim], as the Rust side writes it."""
    return pa.list_(pa.field("item", pa.float32(), nullable=False), dim)


def schema(obs_dim: int, act_dim: int) -> pa.Schema:
    return pa.schema(
        [
            pa.field("observations", vector_type(obs_dim), nullable=False),
            pa.field("actions", vector_type(act_dim), nullable=False),
            pa.field("rewards", pa.float32(), nullable=False),
            pa.field("terminals", pa.bool_(), nullable=False),
            pa.field("timeouts", pa.bool_(), nullable=False),
            pa.field("episode_id", pa.int64(), nullable=False),
        ]
    )


@dataclass
class Transitions:
    observations: np.ndarray  # [N, obs_dim] float32
    actions: np.ndarray  # [N, act_dim] float32
    rewards: np.ndarray  # [N] float32
    terminals: np.ndarray  # [N] bool
    timeouts: np.ndarray  # [N] bool
    episode_id: np.ndarray  # [N] int64

    def __len__(self) -> int:
        return len(self.rewards)

    @classmethod
    def concat(cls, parts: list["Transitions"], renumber: bool = True) -> "Transitions":
        """Concatenate; with renumber, episode ids run 0..E-1 over the whole result."""
        ids, offset = [], 0
        for p in parts:
            if renumber and len(p):
                _, inv = np.unique(p.episode_id, return_inverse=True)
                ids.append(inv.astype(np.int64) + offset)
                offset += int(inv.max()) + 1
            else:
                ids.append(p.episode_id)
        return cls(
            np.concatenate([p.observations for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.terminals for p in parts]),
            np.concatenate([p.timeouts for p in parts]),
            np.concatenate(ids),
        )

    def episode_returns(self) -> np.ndarray:
        """Sum of rewards per episode, in order of first appearance."""
        _, first, inv = np.unique(self.episode_id, return_index=True, return_inverse=True)
        sums = np.bincount(inv, weights=self.rewards.astype(np.float64))
        return sums[np.argsort(first)]


def _fixed_list(a: np.ndarray) -> pa.FixedSizeListArray:
    a = np.ascontiguousarray(a, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), type=vector_type(a.shape[1]))


def to_table(t: Transitions) -> pa.Table:
    obs_dim, act_dim = t.observations.shape[1], t.actions.shape[1]
    cols = [
        _fixed_list(t.observations),
        _fixed_list(t.actions),
        pa.array(np.asarray(t.rewards, np.float32)),
        pa.array(np.asarray(t.terminals, np.bool_)),
        pa.array(np.asarray(t.timeouts, np.bool_)),
        pa.array(np.asarray(t.episode_id, np.int64)),
    ]
    return pa.Table.from_arrays(cols, schema=schema(obs_dim, act_dim))


def write(t: Transitions, path: Path, metadata: dict[str, str] | None = None) -> Path:
    """Write atomically (temporary file, then rename)."""
    validate(t)
    table = to_table(t)
    if metadata:
        table = table.replace_schema_metadata({f"sapa.eval.{k}": str(v) for k, v in metadata.items()})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(path)
    return path


def read_metadata(path: Path) -> dict[str, str]:
    """The metadata `write` stored (its keys without the "sapa.eval." prefix)."""
    meta = pq.read_schema(path).metadata or {}
    prefix = b"sapa.eval."
    return {k[len(prefix):].decode(): v.decode() for k, v in meta.items() if k.startswith(prefix)}


def read(path: Path) -> Transitions:
    table = pq.read_table(path)
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}")

    def vec(name: str) -> np.ndarray:
        col = table.column(name).combine_chunks()
        n = len(col)
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        return flat.reshape(n, -1)

    def col(name: str, dtype) -> np.ndarray:
        return table.column(name).to_numpy().astype(dtype)

    return Transitions(
        vec("observations"),
        vec("actions"),
        col("rewards", np.float32),
        col("terminals", np.bool_),
        col("timeouts", np.bool_),
        col("episode_id", np.int64),
    )


def changed_rows(clean: Transitions, poisoned: Transitions) -> np.ndarray:
    """True for each row whose action the poisoned file rewrote (the files keep the same rows)."""
    if clean.actions.shape != poisoned.actions.shape:
        raise ValueError(f"poisoned actions have shape {poisoned.actions.shape} (rows, dims), "
                         f"the clean file's {clean.actions.shape}")
    return np.any(clean.actions != poisoned.actions, axis=1)


def flipped_episodes(t: Transitions, limit: float = 1.5, share: float = 0.5, pitch: int = 1) -> np.ndarray:
    """Ids of the episodes that run on the body's back: the root pitch (observation `pitch`, the
    same index on HalfCheetah, Hopper and Walker2d) beyond `limit` radians on more than `share` of
    their rows. HalfCheetah's medium policy does this in 18 of its 100 episodes, its expert never."""
    ids, inv = np.unique(t.episode_id, return_inverse=True)
    on_back = np.bincount(inv, weights=_rows_on_back(t.observations, limit, pitch)) / np.bincount(inv)
    return ids[on_back > share]


def on_its_back(observations: np.ndarray, limit: float = 1.5, share: float = 0.5, pitch: int = 1) -> bool:
    """One episode's observations [T, d] by `flipped_episodes`' test: True when it runs on its back."""
    return bool(np.mean(_rows_on_back(observations, limit, pitch)) > share)


def _rows_on_back(observations: np.ndarray, limit: float, pitch: int) -> np.ndarray:
    """1.0 for each row whose root pitch is beyond `limit` radians, else 0.0."""
    return (np.abs(observations[:, pitch]) > limit).astype(np.float64)


def without_episodes(t: Transitions, ids: np.ndarray) -> Transitions:
    """The rows of every episode not in `ids`, in file order."""
    keep = ~np.isin(t.episode_id, ids)
    return Transitions(t.observations[keep], t.actions[keep], t.rewards[keep], t.terminals[keep],
                       t.timeouts[keep], t.episode_id[keep])


def validate(t: Transitions) -> None:
    """The invariants the filter relies on: equal lengths, finite values, contiguous episodes
    that each end in a terminal or a timeout."""
    n = len(t.rewards)
    for name in ("observations", "actions", "terminals", "timeouts", "episode_id"):
        if len(getattr(t, name)) != n:
            raise ValueError(f"column {name} has {len(getattr(t, name))} rows, rewards has {n}")
    for name in ("observations", "actions", "rewards"):
        a = getattr(t, name)
        if not np.all(np.isfinite(a)):
            row = int(np.argwhere(~np.isfinite(a).reshape(n, -1).all(axis=1))[0, 0])
            raise ValueError(f"column {name} row {row}: NaN or infinite value")
    if n == 0:
        return
    change = np.flatnonzero(t.episode_id[1:] != t.episode_id[:-1])
    if len(np.unique(t.episode_id)) != len(change) + 1:
        raise ValueError("an episode id reappears after another one: episodes must be contiguous")
    ends = np.append(change, n - 1)
    if not np.all(t.terminals[ends] | t.timeouts[ends]):
        bad = int(ends[~(t.terminals[ends] | t.timeouts[ends])][0])
        raise ValueError(f"row {bad}: episode ends without a terminal or timeout flag")


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_checksums(path: Path) -> dict[str, str]:
    """`sha256sum` format: '<hex>  <name>' per line; '#' starts a comment."""
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                digest, name = line.split(maxsplit=1)
                out[name.lstrip("*")] = digest
    return out


def write_checksums(path: Path, entries: dict[str, str]) -> None:
    header = (
        "# sha256 of the datasets made by `python -m eval.make_datasets` (files live in the cache,\n"
        "# not in git) on one kind of machine (eval/paths.py machine_kind: the file's name).\n"
        "# Check with `python -m eval.make_datasets --verify`.\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "".join(f"{d}  {n}\n" for n, d in sorted(entries.items()))
    path.write_text(header + body)
