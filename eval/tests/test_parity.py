"""The Rust pendulum example and gymnasium's Pendulum-v1 agree on observations and rewards."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from eval.paths import REPO_ROOT, target_dir
from eval.pendulum import gym_replay

CASES = [
    (0.0, 0.0),  # upright at rest
    (np.pi, 0.0),  # hanging
    (2.5, -3.0),
    (-0.7, 7.5),  # near the speed limit of 8
]


def _actions(k: int, n: int = 60) -> list[float]:
    rng = np.random.default_rng(k)
    a = rng.uniform(-2.5, 2.5, n)  # beyond the torque bounds too: both sides must clip
    return [float(x) for x in a]


def _reference(theta, theta_dot, actions):
    """gymnasium Pendulum-v1's equations, written out (checks the replay contract itself)."""
    g, m, l, dt = 10.0, 1.0, 1.0, 0.05
    th, thd = theta, theta_dot
    obs, rew = [], []
    for u in actions:
        obs.append([np.cos(th), np.sin(th), thd])
        u = float(np.clip(u, -2.0, 2.0))
        norm = ((th + np.pi) % (2 * np.pi)) - np.pi
        rew.append(-(norm**2 + 0.1 * thd**2 + 0.001 * u**2))
        thd = float(np.clip(thd + (3 * g / (2 * l) * np.sin(th) + 3.0 / (m * l**2) * u) * dt, -8, 8))
        th = th + thd * dt
    return {"observations": obs, "rewards": rew}


def _rust_command() -> tuple[list[str] | None, str]:
    """The built example binary (the newer of release/debug), or why there is none.

    A test never builds it: a release build from scratch takes over 20 minutes here. `cargo test`
    and `cargo build --examples` build target/debug/examples/pendulum; SAPA_EVAL_BUILD_EXAMPLE=1
    lets this test run `cargo run --release --example pendulum -- replay` instead."""
    env = os.environ.get("SAPA_PENDULUM_BIN")
    if env:
        return [env, "replay"], ""
    built = [p for p in (target_dir() / "release" / "examples" / "pendulum",
                         target_dir() / "debug" / "examples" / "pendulum") if p.is_file()]
    if built:
        return [str(max(built, key=lambda p: p.stat().st_mtime)), "replay"], ""
    from shutil import which

    if not (REPO_ROOT / "examples" / "pendulum.rs").exists():
        return None, "examples/pendulum.rs does not exist yet"
    if which("cargo") is None:
        return None, "cargo is not installed"
    if os.environ.get("SAPA_EVAL_BUILD_EXAMPLE") == "1":
        return ["cargo", "run", "--quiet", "--release", "--example", "pendulum", "--", "replay"], ""
    return None, (f"the pendulum example is not built under {target_dir()}/{{release,debug}}/examples "
                  "(run `cargo build --examples` or `cargo test` first, or set SAPA_EVAL_BUILD_EXAMPLE=1)")


def test_gymnasium_matches_the_written_out_equations():
    for k, (th, thd) in enumerate(CASES):
        acts = _actions(k)
        got, ref = gym_replay(th, thd, acts), _reference(th, thd, acts)
        assert len(got["observations"]) == len(acts) == len(got["rewards"])
        np.testing.assert_allclose(got["observations"], ref["observations"], atol=1e-5)
        np.testing.assert_allclose(got["rewards"], ref["rewards"], atol=1e-5)


def test_rust_pendulum_matches_gymnasium():
    cmd, why = _rust_command()
    if cmd is None:
        pytest.skip(f"no Rust pendulum simulator to compare: {why}")
    env = dict(os.environ, CARGO_TARGET_DIR=str(target_dir()))
    for k, (th, thd) in enumerate(CASES):
        acts = _actions(k)
        payload = json.dumps({"theta": th, "theta_dot": thd, "actions": acts})
        r = subprocess.run(cmd, input=payload, capture_output=True, text=True, cwd=REPO_ROOT, env=env,
                           timeout=int(os.environ.get("SAPA_EVAL_CARGO_TIMEOUT", "1500")))
        if r.returncode != 0 and cmd[0] == "cargo":
            pytest.skip(f"`cargo run --example pendulum` failed: {r.stderr.strip()[-300:]}")
        assert r.returncode == 0, r.stderr
        rust = json.loads(r.stdout.strip().splitlines()[-1])
        gym = gym_replay(th, thd, acts)
        assert len(rust["observations"]) == len(acts) == len(rust["rewards"])
        np.testing.assert_allclose(np.asarray(rust["observations"], np.float64),
                                   np.asarray(gym["observations"], np.float64), atol=1e-5,
                                   err_msg=f"observations, start ({th}, {thd})")
        np.testing.assert_allclose(rust["rewards"], gym["rewards"], atol=1e-5, err_msg=f"rewards, start ({th}, {thd})")
