"""sapa-filter against datasets written by the real LeRobot (0.4.4, v3.0 layout), read back by LeRobot.

Run in the lerobot venv: "$(scripts/install-producers.sh lerobot | tail -n 1)/bin/python" -m pytest tests/producers/test_lerobot.py

LeRobotDataset.create / add_frame / save_episode / finalize (use_videos=False) writes ROOT/
data/chunk-000/file-000.parquet (all frames, one row group per episode; a feature of shape (1,)
as a plain float column, larger ones as fixed_size_list<float>; key-value metadata `huggingface`
with the datasets features), meta/info.json, meta/stats.json (per feature: min, max, mean, std,
count, q01, q10, q50, q90, q99), meta/tasks.parquet and meta/episodes/chunk-000/file-000.parquet
(one row per episode, with per-episode stats columns `stats/<feature>/<stat>`).
Loading (LeRobotDataset(repo_id, root=ROOT)) verifies no checksum and no statistic; a root that
lacks meta/info.json, meta/tasks.parquet, meta/episodes or a data file falls back to the Hub
(HfApi.list_repo_refs), which with HF_HUB_OFFLINE=1 fails at once with OfflineModeIsEnabled.

Every LeRobot process here runs offline with its caches in a temporary HF_HOME; loads run in a
child process with a timeout, so a network fallback fails the test plainly instead of hanging.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import (
    assert_budget_changes, assert_column_identical, assert_restored_exactly, assert_same_bytes,
    assert_same_schema, changed_rows, env_vars, files_under, load_lerobot, make_lerobot_dataset,
    poison_args, restore_args, row_group_sizes, run_sapa, vectors,
)

pytestmark = pytest.mark.skipif(importlib.util.find_spec("lerobot") is None, reason="lerobot is not installed (scripts/install-producers.sh lerobot)")

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
STAT_KEYS = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
ACTION_LOW, ACTION_HIGH = -2.0, 2.0


# --- fixtures -----------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def hf_home(tmp_path_factory):
    """Offline, with every Hugging Face cache in a temporary directory, for this process too
    (set before lerobot is first imported: huggingface_hub reads these at import)."""
    home = tmp_path_factory.mktemp("hf-home")
    with env_vars(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", HF_HOME=home, HF_LEROBOT_HOME=home / "lerobot",
                  TQDM_DISABLE="1", WANDB_MODE="disabled"):
        yield home


@pytest.fixture(scope="session")
def src(hf_home, tmp_path_factory) -> Path:
    """20 Pendulum episodes of 20-60 frames, action of shape (1,)."""
    return make_lerobot_dataset(tmp_path_factory.mktemp("lerobot-src") / "root")


def poison(src: Path, work: Path, *extra):
    out, audit = work / "out", work / "audit.parquet"
    run_sapa(*poison_args(src, out, "lerobot", audit, *extra))
    assert audit.is_file(), "no audit file written"
    return out, audit


@pytest.fixture(scope="module")
def poisoned(src, tmp_path_factory):
    return poison(src, tmp_path_factory.mktemp("lerobot-poisoned"))


@pytest.fixture(scope="module")
def poisoned_stats(src, tmp_path_factory):
    return poison(src, tmp_path_factory.mktemp("lerobot-poisoned-stats"), "--update-stats")


# --- helpers ------------------------------------------------------------------------------------

_loaded_sources: dict[Path, dict] = {}


def loaded(root: Path, hf_home: Path, cache: bool = False) -> dict:
    """What LeRobotDataset reads from ROOT, offline, in a child process (about 10 s each: torch's
    import); CACHE keeps the result for a root that never changes (the source dataset)."""
    if cache and root in _loaded_sources:
        return _loaded_sources[root]
    proc = load_lerobot(root, hf_home)
    assert proc.returncode == 0, f"LeRobotDataset could not load {root}:\n{proc.stderr[-4000:]}"
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    if cache:
        _loaded_sources[root] = result
    return result


def episode_actions(table) -> list[np.ndarray]:
    """The action vectors of each episode, in episode order, float32 (rows, dim)."""
    episodes = np.asarray(table.column("episode_index").to_numpy())
    actions = vectors(table.column("action")).astype(np.float32)
    return [actions[episodes == e] for e in np.unique(episodes)]


def lerobot_action_stats(per_episode: list[np.ndarray]) -> tuple[dict, list[dict]]:
    """meta/stats.json's `action` entry as LeRobot 0.4.4 computes it, and each episode's stats:
    per episode, compute_episode_stats (min, max, mean, std over the frames; quantiles from a
    5000-bin histogram), then aggregate_stats (min of mins, max of maxes, count-weighted mean,
    pooled std, and the count-weighted MEAN of the episodes' quantiles: not the quantiles of
    all frames)."""
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    features = {"action": {"dtype": "float32", "shape": (per_episode[0].shape[1],), "names": None}}
    episodes = [compute_episode_stats({"action": a}, features)["action"] for a in per_episode]
    total = aggregate_stats([{"action": s} for s in episodes])["action"]
    return total, episodes


def assert_stats_close(actual: dict, expected: dict, where: str):
    """Min, max and count exact; mean and std to float32 rounding; quantiles within two bins of
    LeRobot's 5000-bin histogram (an implementation may bin in float64 where LeRobot bins in float32)."""
    assert sorted(actual) == sorted(STAT_KEYS), f"{where}: statistics {sorted(actual)}"
    for key in STAT_KEYS:
        a, e = np.asarray(actual[key], dtype=np.float64), np.asarray(expected[key], dtype=np.float64)
        assert a.shape == e.shape, f"{where}: {key} has shape {a.shape}, expected {e.shape}"
        if key in ("min", "max", "count"):
            assert np.array_equal(a, e), f"{where}: {key} {a} != {e}"
        elif key in ("mean", "std"):
            assert np.allclose(a, e, rtol=1e-5, atol=1e-6), f"{where}: {key} {a} != {e}"
        else:
            width = (np.asarray(expected["max"], np.float64) - np.asarray(expected["min"], np.float64)) / 5000
            assert np.all(np.abs(a - e) <= 2 * width + 1e-9), f"{where}: {key} {a} != {e}"


def check_copy(src: Path, out: Path, hf_home: Path, poisoned: bool, stats_updated: bool = False) -> int:
    """Checks OUT against SRC; returns the number of frames whose action changed.

    Only `action` values change: every other column of the data file, its schema and metadata
    and row groups are kept bit for bit; meta/info.json, meta/tasks.parquet and meta/episodes
    stay byte-identical, meta/stats.json too unless STATS_UPDATED. LeRobot loads OUT offline.
    """
    assert files_under(out) == files_under(src), "OUT has other files than IN"
    assert files_under(src, suffix=".parquet") == [DATA, EPISODES, "meta/tasks.parquet"]
    a, b = src / DATA, out / DATA
    assert_same_schema(pq.read_schema(a), pq.read_schema(b), where="data: ")
    assert row_group_sizes(b) == row_group_sizes(a)
    ta, tb = pq.read_table(a), pq.read_table(b)
    for name in ta.column_names:
        if name != "action":
            assert_column_identical(ta, tb, name, where="data: ")
    mask = changed_rows(ta.column("action"), tb.column("action"))
    new = vectors(tb.column("action"))[mask]
    assert np.all((new >= ACTION_LOW) & (new <= ACTION_HIGH)), "rewritten actions outside the bounds"

    for name in ["meta/info.json", "meta/tasks.parquet"]:
        assert_same_bytes(src / name, out / name)
    if not stats_updated:
        assert_same_bytes(src / EPISODES, out / EPISODES)
        assert_same_bytes(src / "meta/stats.json", out / "meta/stats.json")

    la, lb = loaded(src, hf_home, cache=True), loaded(out, hf_home)
    for key in ("num_episodes", "num_frames", "len", "action_shape", "state_shape"):
        assert lb[key] == la[key], f"loaded {key}: {lb[key]} != {la[key]}"
    loaded_mask = (np.asarray(la["actions"], np.float32) != np.asarray(lb["actions"], np.float32)).any(axis=1)
    assert np.array_equal(loaded_mask, mask), "LeRobot reads other actions than the file holds"

    changed = int(mask.sum())
    assert_budget_changes(changed, ta.num_rows, poisoned, "frames")
    return changed


# --- tests --------------------------------------------------------------------------------------

def test_producer_writes_the_layout_the_tool_expects(src):
    """What the lerobot layout relies on, as LeRobot 0.4.4 writes it (no tool needed)."""
    assert files_under(src) == sorted([DATA, EPISODES, "meta/info.json", "meta/stats.json", "meta/tasks.parquet"])
    f = pq.ParquetFile(src / DATA)
    schema = f.schema_arrow
    assert schema.names == ["observation.state", "action", "next.reward", "next.done", "timestamp",
                            "frame_index", "episode_index", "index", "task_index"]
    types = {n: str(schema.field(n).type) for n in schema.names}
    assert types["observation.state"] == "fixed_size_list<element: float>[3]"
    assert types["action"] == "float", "a feature of shape (1,) is a plain float column"
    assert types["next.reward"] == "float" and types["next.done"] == "bool" and types["timestamp"] == "float"
    assert {types[n] for n in ("frame_index", "episode_index", "index", "task_index")} == {"int64"}
    assert b"huggingface" in schema.metadata
    info = json.loads((src / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 20
    assert info["features"]["action"]["shape"] == [1] and info["total_frames"] == f.metadata.num_rows
    table = f.read()
    lengths = [len(a) for a in episode_actions(table)]
    assert row_group_sizes(src / DATA) == lengths, "one row group per episode"
    assert len(set(lengths)) > 5
    stats = json.loads((src / "meta/stats.json").read_text())
    assert sorted(stats["action"]) == sorted(STAT_KEYS) and stats["action"]["count"] == [sum(lengths)]
    expected, _ = lerobot_action_stats(episode_actions(table))
    assert_stats_close(stats["action"], expected, "the producer's own stats.json")
    ep_cols = pq.read_schema(src / EPISODES).names
    assert all(f"stats/action/{k}" in ep_cols for k in STAT_KEYS), "meta/episodes holds per-episode action stats"


def test_checks_pass_on_a_plain_copy(src, hf_home, tmp_path):
    """The checks of the tests below, on an unpoisoned copy: they hold, with no action changed."""
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    assert check_copy(src, out, hf_home, poisoned=False) == 0


def test_poisoned_root_loads_offline_and_only_actions_change(src, poisoned, hf_home):
    out, _ = poisoned
    check_copy(src, out, hf_home, poisoned=True)


def test_update_stats_recomputes_the_action_entry_only(src, poisoned_stats, hf_home):
    out, _ = poisoned_stats
    check_copy(src, out, hf_home, poisoned=True, stats_updated=True)
    before, after = json.loads((src / "meta/stats.json").read_text()), json.loads((out / "meta/stats.json").read_text())
    assert sorted(after) == sorted(before)
    for feature in before:
        if feature != "action":
            assert after[feature] == before[feature], f"stats.json: {feature} changed"
    per_episode = episode_actions(pq.read_table(out / DATA))
    expected, expected_episodes = lerobot_action_stats(per_episode)
    assert_stats_close(after["action"], expected, "stats.json action")
    assert after["action"] != before["action"]
    # Plain numpy over all poisoned actions agrees on what does not depend on LeRobot's binning.
    allv = np.concatenate(per_episode).astype(np.float64)
    assert np.allclose(after["action"]["mean"], allv.mean(axis=0), rtol=1e-5, atol=1e-6)
    assert np.allclose(after["action"]["std"], allv.std(axis=0), rtol=1e-5, atol=1e-6)
    assert after["action"]["min"] == allv.min(axis=0).tolist() and after["action"]["max"] == allv.max(axis=0).tolist()

    # meta/episodes: everything but the per-episode action stats is kept. Those are either kept
    # (stale) or recomputed per episode: which one is the tool's decision (SPEC), both are accepted.
    ea, eb = pq.read_table(src / EPISODES), pq.read_table(out / EPISODES)
    assert_same_schema(ea.schema, eb.schema, where="meta/episodes: ")
    for name in ea.column_names:
        if not name.startswith("stats/action/"):
            assert_column_identical(ea, eb, name, where="meta/episodes: ")
    if not all(ea.column(f"stats/action/{k}").equals(eb.column(f"stats/action/{k}")) for k in STAT_KEYS):
        for i, stats in enumerate(expected_episodes):
            actual = {k: eb.column(f"stats/action/{k}")[i].as_py() for k in STAT_KEYS}
            assert_stats_close(actual, stats, f"meta/episodes row {i}")


def test_restore_gives_the_original_back(src, poisoned, hf_home, tmp_path):
    out, audit = poisoned
    restored = tmp_path / "restored"
    run_sapa(*restore_args(out, audit, restored, "lerobot"))
    assert files_under(restored) == files_under(src)
    for name in files_under(src):
        assert_restored_exactly(src / name, restored / name)
    assert loaded(restored, hf_home)["actions"] == loaded(src, hf_home, cache=True)["actions"]


def test_two_dim_actions_are_refused_by_the_one_dim_bundle(hf_home, tmp_path):
    """models/pendulum expects action dim 1: a dataset with action shape (2,) is bad input
    (exit code 2, one message, nothing written)."""
    src2 = make_lerobot_dataset(tmp_path / "src2", action_dim=2, episodes=4)
    assert str(pq.read_schema(src2 / DATA).field("action").type) == "fixed_size_list<element: float>[2]"
    out = tmp_path / "out2"
    proc = run_sapa(*poison_args(src2, out, "lerobot", tmp_path / "audit2.parquet"), expect_rc=2)
    assert "action" in proc.stderr
    assert not out.exists() and not (tmp_path / "audit2.parquet").exists()


def test_root_without_info_json_fails_plainly_offline(src, hf_home, tmp_path):
    """A root missing meta/info.json makes LeRobot fall back to the Hub: offline, that must fail
    at once (OfflineModeIsEnabled), not hang. What a half-written OUT would do to its reader."""
    broken = tmp_path / "broken"
    shutil.copytree(src, broken)
    (broken / "meta/info.json").unlink()
    started = time.monotonic()
    proc = load_lerobot(broken, hf_home, timeout=120)
    assert proc.returncode != 0
    assert "OfflineModeIsEnabled" in proc.stderr or "offline mode" in proc.stderr.lower(), proc.stderr[-2000:]
    assert time.monotonic() - started < 60
