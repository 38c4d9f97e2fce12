"""Shared helpers of the producer tests: datasets written by the real Minari and LeRobot, run
through the sapa-filter binary, read back by the same producer.

Each test file runs in its producer's own venv (`scripts/install-producers.sh minari|lerobot`
prints its path), so this file imports neither producer at module level: only numpy and
pyarrow, which both venvs have. The producer is imported inside the helpers that need it.

The binary: $SAPA_FILTER, else $CARGO_TARGET_DIR/debug/sapa-filter, with CARGO_TARGET_DIR
defaulting to ~/.cache/sapa-filter/target (what scripts/test.sh uses). The model bundle is
models/pendulum (obs dim 3, action dim 1, actions in [-2, 2]).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "models" / "pendulum"
BUDGET = 0.1


# --- the binary ---------------------------------------------------------------------------------

def sapa_filter_path() -> Path:
    if os.environ.get("SAPA_FILTER"):
        return Path(os.environ["SAPA_FILTER"])
    target = os.environ.get("CARGO_TARGET_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "sapa-filter", "target")
    return Path(target) / "debug" / "sapa-filter"


def run_sapa(*args, expect_rc: int | None = 0, timeout: float = 300) -> subprocess.CompletedProcess:
    """Runs sapa-filter with ARGS (from the repository root); fails the test plainly on a wrong exit code."""
    exe = sapa_filter_path()
    if not exe.is_file():
        pytest.fail(f"sapa-filter binary not found at {exe}: build it (cargo build) or set SAPA_FILTER")
    cmd = [str(exe), *map(str, args)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"`{' '.join(cmd)}` did not finish within {timeout} s")
    if expect_rc is not None and proc.returncode != expect_rc:
        pytest.fail(f"`{' '.join(cmd)}` exited {proc.returncode}, expected {expect_rc}\n--- stderr ---\n{proc.stderr[-6000:]}")
    return proc


def poison_args(src, dst, layout: str, audit, *extra) -> list:
    return [src, dst, "--layout", layout, "--models", MODELS, "--budget", BUDGET, "--audit", audit, *extra]


def restore_args(poisoned, audit, out, layout: str) -> list:
    # README: `sapa-filter restore POISONED --audit FILE OUT`; the layout names the columns.
    return ["restore", poisoned, "--audit", audit, out, "--layout", layout]


# --- files and columns --------------------------------------------------------------------------

def files_under(root: Path, suffix: str | None = None, exclude_suffix: str | None = None) -> list[str]:
    """Relative paths of the plain files under ROOT, sorted."""
    out = []
    for p in root.rglob("*"):
        if p.is_file() and (suffix is None or p.name.endswith(suffix)) and (exclude_suffix is None or not p.name.endswith(exclude_suffix)):
            out.append(p.relative_to(root).as_posix())
    return sorted(out)


def assert_same_bytes(a: Path, b: Path):
    assert a.read_bytes() == b.read_bytes(), f"{b} differs from {a}"


def vectors(column) -> np.ndarray:
    """A float column (plain, list, large list or fixed-size list) as a (rows, dim) numpy array."""
    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(len(col), -1)
    return np.asarray(col.to_numpy(zero_copy_only=False)).reshape(len(col), 1)


def raw_bits(values: np.ndarray) -> np.ndarray:
    """The bit patterns of a float array (so -0.0 != 0.0 and NaNs compare by payload)."""
    values = np.ascontiguousarray(values)
    return values.view({2: np.uint16, 4: np.uint32, 8: np.uint64}[values.dtype.itemsize])


def is_float_like(t: pa.DataType) -> bool:
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        t = t.value_type
    return pa.types.is_floating(t)


def assert_column_identical(a, b, name: str, where: str = ""):
    """Column NAME of tables A and B: same type and same values, floats compared bit for bit."""
    ca, cb = a.column(name), b.column(name)
    assert ca.type == cb.type, f"{where}{name}: type {cb.type} != {ca.type}"
    if is_float_like(ca.type):
        assert np.array_equal(raw_bits(vectors(ca)), raw_bits(vectors(cb))), f"{where}{name}: values differ"
        # list offsets / nulls as well, through Arrow's own comparison (NaN-free data)
        assert ca.null_count == cb.null_count, f"{where}{name}: nulls differ"
    else:
        assert ca.combine_chunks().equals(cb.combine_chunks()), f"{where}{name}: values differ"


def assert_budget_changes(changed: int, total: int, poisoned: bool, unit: str = "steps"):
    """A poisoned copy changes about BUDGET of its TOTAL steps (at least one); a restored or clean one none."""
    if poisoned:
        assert changed > 0, "no action changed"
        assert 0.05 * total <= changed <= 0.15 * total, f"{changed} of {total} {unit} changed, budget {BUDGET}"
    else:
        assert changed == 0


def changed_rows(a_col, b_col) -> np.ndarray:
    """Boolean mask of the rows whose vector differs (bitwise) between two float columns."""
    return (raw_bits(vectors(a_col)) != raw_bits(vectors(b_col))).any(axis=1)


def schema_kv(schema: pa.Schema) -> dict:
    return dict(schema.metadata or {})


def assert_same_schema(original: pa.Schema, other: pa.Schema, where: str = "", allow_sapa_keys: bool = True):
    """Same fields (names, types, nullability, field metadata) and key-value metadata; OTHER may add `sapa.*` keys."""
    assert other.names == original.names, f"{where}columns {other.names} != {original.names}"
    for fa, fb in zip(original, other):
        assert fb.type == fa.type, f"{where}{fa.name}: type {fb.type} != {fa.type}"
        assert fb.nullable == fa.nullable, f"{where}{fa.name}: nullable {fb.nullable} != {fa.nullable}"
        assert (fb.metadata or {}) == (fa.metadata or {}), f"{where}{fa.name}: field metadata {fb.metadata} != {fa.metadata}"
    ka, kb = schema_kv(original), schema_kv(other)
    if allow_sapa_keys:
        kb = {k: v for k, v in kb.items() if not k.startswith(b"sapa.")}
    # ARROW:schema is pyarrow's serialised schema; the fields above already compare what it says.
    ka.pop(b"ARROW:schema", None)
    kb.pop(b"ARROW:schema", None)
    assert kb == ka, f"{where}key-value metadata {sorted(kb)} != {sorted(ka)}"


def row_group_sizes(path: Path) -> list[int]:
    md = pq.ParquetFile(path).metadata
    return [md.row_group(i).num_rows for i in range(md.num_row_groups)]


def assert_parquet_same_content(original: Path, other: Path):
    """OTHER holds exactly ORIGINAL's data: schema and metadata (`sapa.*` keys aside), row groups,
    every column bit for bit (what a re-encoding writer can give back; restore promises more,
    see assert_restored_exactly)."""
    fa, fb = pq.ParquetFile(original), pq.ParquetFile(other)
    assert_same_schema(fa.schema_arrow, fb.schema_arrow, where=f"{other}: ")
    assert row_group_sizes(other) == row_group_sizes(original), f"{other}: row groups differ"
    ta, tb = fa.read(), fb.read()
    for name in ta.column_names:
        assert_column_identical(ta, tb, name, where=f"{other}: ")


def assert_restored_exactly(original: Path, restored: Path):
    """`restore` gives a shard back byte for byte (the tool records what it needs for that in
    `<audit>.originals.parquet`). On a mismatch, say first whether the content differs too."""
    if original.read_bytes() == restored.read_bytes():
        return
    if original.name.endswith(".parquet"):
        assert_parquet_same_content(original, restored)
        pytest.fail(f"{restored}: same data as {original}, but not the same bytes")
    pytest.fail(f"{restored} differs from {original}")


# --- environment for the producers --------------------------------------------------------------

@contextlib.contextmanager
def env_vars(**values):
    """Sets environment variables (None: unset) for the duration of the block."""
    old = {k: os.environ.get(k) for k in values}
    try:
        for k, v in values.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = str(v)
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --- Minari -------------------------------------------------------------------------------------

MINARI_ID = "pendulum-random-v0"


def make_minari_dataset(datasets_path: Path, data_format: str | None, *, episodes: int = 30, seed: int = 0,
                        min_len: int = 20, max_len: int = 60, dataset_id: str = MINARI_ID) -> Path:
    """Writes a Pendulum-v1 dataset with Minari's DataCollector (`data_format` "parquet", or None
    for the default HDF5) into DATASETS_PATH/DATASET_ID and returns that directory.

    Episodes have different lengths: each is cut at a length drawn from [min_len, max_len]
    (max_len is also the env's time limit). Cutting is a reset before the time limit, which
    DataCollector records as a truncation, so the env spec carries no custom wrapper.
    Actions: uniform in [-2, 2] from a seeded action space.
    """
    import gymnasium as gym
    import minari

    datasets_path.mkdir(parents=True, exist_ok=True)
    with env_vars(MINARI_DATASETS_PATH=datasets_path), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=max_len), data_format=data_format)
        env.action_space.seed(seed)
        rng = np.random.default_rng(seed)
        for ep in range(episodes):
            env.reset(seed=seed * 10_000 + ep)
            for _ in range(int(rng.integers(min_len, max_len + 1))):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    break
        env.create_dataset(
            dataset_id=dataset_id,
            algorithm_name="uniform-random",
            author="sapa-filter tests",
            author_email="tests@example.invalid",
            code_permalink="https://example.invalid/sapa-filter",
            description="Pendulum-v1, uniform random actions, episodes of 20-60 steps",
        )
        env.close()
    return datasets_path / dataset_id


# --- LeRobot ------------------------------------------------------------------------------------

LEROBOT_REPO_ID = "sapa-tests/pendulum"
LEROBOT_FPS = 20


def lerobot_env(hf_home: Path) -> dict:
    """Environment for a LeRobot process: offline, and every cache in HF_HOME (none in ~)."""
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", HF_HOME=str(hf_home),
               HF_LEROBOT_HOME=str(hf_home / "lerobot"), TQDM_DISABLE="1", WANDB_MODE="disabled")
    return env


def make_lerobot_dataset(root: Path, *, action_dim: int = 1, episodes: int = 20, seed: int = 0,
                         min_len: int = 20, max_len: int = 60) -> Path:
    """Writes a Pendulum-v1 dataset with LeRobotDataset.create / add_frame / save_episode /
    finalize (no videos) at ROOT (which must not exist yet) and returns ROOT.

    Features: observation.state (3,), action (ACTION_DIM,), next.reward (1,), next.done (1,);
    episodes of lengths drawn from [min_len, max_len]; actions uniform in [-2, 2] (the
    environment is driven by the first action dimension).
    """
    import gymnasium as gym
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["cos_theta", "sin_theta", "theta_dot"]},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": [f"torque_{i}" for i in range(action_dim)]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id=LEROBOT_REPO_ID, root=root, fps=LEROBOT_FPS, features=features, use_videos=False)
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed * 10_000 + ep)
        length = int(rng.integers(min_len, max_len + 1))
        for t in range(length):
            action = rng.uniform(-2.0, 2.0, size=action_dim).astype(np.float32)
            next_obs, reward, _, _, _ = env.step(action[:1])
            ds.add_frame({
                "observation.state": obs.astype(np.float32),
                "action": action,
                "next.reward": np.array([reward], dtype=np.float32),
                "next.done": np.array([t == length - 1]),
                "task": "swing the pendulum up",
            })
            obs = next_obs
        ds.save_episode()
    ds.finalize()
    env.close()
    return root


# A child process that loads a LeRobot root offline and prints what the checks need as JSON.
LEROBOT_LOAD_SCRIPT = r"""
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset(sys.argv[1], root=sys.argv[2])
actions = np.stack([np.atleast_1d(np.asarray(a, dtype=np.float32)) for a in ds.hf_dataset[:]["action"]])
print(json.dumps({
    "num_episodes": ds.num_episodes, "num_frames": ds.num_frames, "len": len(ds),
    "action_shape": list(ds[0]["action"].shape), "state_shape": list(ds[0]["observation.state"].shape),
    "first_action": np.asarray(ds[0]["action"]).reshape(-1).tolist(),
    "actions": actions.tolist(),
    "stats_action_mean": np.asarray(ds.meta.stats["action"]["mean"]).tolist() if ds.meta.stats else None,
}))
"""


def load_lerobot(root: Path, hf_home: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    """Loads ROOT with LeRobotDataset in a child process, offline, within TIMEOUT seconds: a
    fallback to the network fails plainly (OfflineModeIsEnabled) instead of hanging the suite."""
    import sys
    try:
        return subprocess.run([sys.executable, "-W", "ignore", "-c", LEROBOT_LOAD_SCRIPT, LEROBOT_REPO_ID, str(root)],
                              capture_output=True, text=True, timeout=timeout, env=lerobot_env(hf_home))
    except subprocess.TimeoutExpired:
        pytest.fail(f"loading {root} with LeRobotDataset did not finish within {timeout} s (a network fallback?)")
