"""The expert's committed resume state: a run goes on from the repository on a new machine."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ENV = "Hopper-v5"
SHORT = dict(every=100, threads=1, eval_episodes=1, commit_every=200, refill=50, learning_starts=100)


@pytest.fixture
def expert_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("SAPA_EXPERT_DIR", str(tmp_path / "experts"))
    from eval.train_expert import committed_dir, run_dir

    return run_dir(ENV, "sac", 0), committed_dir(ENV, "sac", 0)


def _committed(repo: Path) -> dict:
    return json.loads((repo / "resume.json").read_text())


def _progress_steps(repo: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (repo / "progress.jsonl").read_text().splitlines()]


def test_a_run_resumes_from_the_repository_after_the_cache_is_lost(expert_dirs, capsys):
    import stable_baselines3 as sb3
    import torch

    from eval.train_expert import train

    cache, repo = expert_dirs
    train(ENV, "sac", 300, seed=0, **SHORT)
    first = _committed(repo)
    assert first["step"] == 300
    # SB3 learns once per step after learning_starts: steps 101..300
    assert first["n_updates"] == 200
    saved = sb3.SAC.load(repo / "resume.zip", device="cpu")
    assert saved.num_timesteps == 300
    log_ent_coef = saved.log_ent_coef.detach().clone()
    critic = {k: v.clone() for k, v in saved.critic.state_dict().items()}
    assert sorted(p.name for p in (repo / "actors").glob("*.pt")) == [
        "step_00000100.pt", "step_00000200.pt", "step_00000300.pt"]

    shutil.rmtree(cache)  # a new machine: only the repository's state is left
    cache.mkdir(parents=True)
    capsys.readouterr()
    train(ENV, "sac", 400, seed=0, **SHORT)
    assert "from the repository at step 300" in capsys.readouterr().out
    second = _committed(repo)
    assert second["step"] == 400
    # the refill collects 50 steps (301..350) without learning, then it learns at 351..400
    assert second["n_updates"] == 200 + 50
    assert _progress_steps(repo) == [100, 200, 300, 400]
    # what resumed was the committed state: the critics and the entropy coefficient went on from it
    resumed = sb3.SAC.load(repo / "resume.zip", device="cpu")
    assert not torch.equal(resumed.log_ent_coef, log_ent_coef)
    drift = max(float((resumed.critic.state_dict()[k] - v).abs().max()) for k, v in critic.items())
    assert 0 < drift < 1.0, drift

    # with the cache's newer checkpoint (and its replay buffer) there, the cache wins; it was
    # saved at step 400 before that step's update (249), and learns at 401..500
    capsys.readouterr()
    train(ENV, "sac", 500, seed=0, **SHORT)
    assert "from the cache at step 400" in capsys.readouterr().out
    assert sb3.SAC.load(cache / "step_00000400.zip", device="cpu")._n_updates == 249
    assert _committed(repo)["n_updates"] == 249 + 100


def test_a_terminated_run_commits_its_state_before_it_exits(expert_dirs, tmp_path):
    _, repo = expert_dirs
    env = dict(os.environ, SAPA_EXPERT_DIR=os.environ["SAPA_EXPERT_DIR"])
    cmd = [sys.executable, "-m", "eval.train_expert", "--env", ENV, "--steps", "100000",
           "--checkpoint-every", "100", "--eval-episodes", "1", "--learning-starts", "100"]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 120
    for line in proc.stdout:  # the first evaluation: the run is learning
        if line.startswith('{"step": 200'):
            break
        assert time.time() < deadline, "no evaluation within 120 s"
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "stopped by signal" in out
    step = _committed(repo)["step"]
    assert 200 <= step < 100_000
    import stable_baselines3 as sb3

    assert sb3.SAC.load(repo / "resume.zip", device="cpu").num_timesteps == step


def test_the_medium_scan_rolls_out_every_snapshot_and_records_it(expert_dirs):
    from eval.train_expert import export, scan_medium, train

    _, repo = expert_dirs
    train(ENV, "sac", 300, seed=0, **SHORT)
    rows = scan_medium(ENV, "sac", 0, episodes=2)
    assert [r["step"] for r in rows] == [100, 200, 300]
    saved = json.loads((repo / "medium-scan.json").read_text())
    assert saved["rows"] == rows and saved["episodes"] == 2
    for r in rows:
        assert r["episodes"] == 2 and r["flipped"] in (0, 1, 2)
        assert r["stochastic_min"] <= r["stochastic_mean"]
    # the same snapshots, the same sampled episodes: the scan is reproducible
    assert scan_medium(ENV, "sac", 0, episodes=2) == rows
    # a medium step with no snapshot is refused before anything is measured or written
    with pytest.raises(SystemExit, match="no evaluated checkpoint at step 250"):
        export(ENV, "sac", 0, medium_step=250)
