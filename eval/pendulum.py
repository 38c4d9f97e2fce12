"""Pendulum-v1: scripted expert and medium policies, their references, and the Rust simulator.

The Rust example (`cargo run --release --example pendulum`) has scripted policies of its own and
writes examples/data/pendulum-{medium-expert,expert}.parquet; `eval.make_datasets --pendulum-source
rust` uses those files. This module's policies are the Python stand-in with the same recipe
(energy-pumping swing-up, then a linear balance controller; "medium" is the expert with
heavy Gaussian torque noise), so the harness and its tests work without cargo.

  python -m eval.pendulum --references   # measure random/expert/medium returns (10 episodes)
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess

import numpy as np

from .paths import REPO_ROOT

ENV_ID = "Pendulum-v1"
MAX_TORQUE = 2.0
G, M, L = 10.0, 1.0, 1.0  # gymnasium's defaults
A = 3 * G / (2 * L)  # angular acceleration from gravity per sin(theta)
B = 3.0 / (M * L**2)  # angular acceleration per unit torque


class ScriptedPendulum:
    """Expert: pump energy towards the upright level, balance with a PD law near the top.

    With theta = 0 upright, E = 0.5 * thdot^2 + A * cos(theta) has dE/dt = B * u * thdot, so
    u = k * (A - E) * thdot drives E to its upright value; near the top u = -(kp * theta + kd * thdot).
    noise > 0 gives the "medium" policy: the expert torque plus N(0, noise * MAX_TORQUE), clipped.
    noise = 2.5 lands near a third of the expert's normalised return, D4RL's "medium" level
    (measured: see eval/policies/references.json).
    """

    def __init__(self, noise: float = 0.0):
        self.noise = noise

    @staticmethod
    def expert_torque(obs: np.ndarray) -> np.ndarray:
        cos, sin, thdot = obs[:, 0], obs[:, 1], obs[:, 2]
        theta = np.arctan2(sin, cos)
        energy = 0.5 * thdot**2 + A * cos
        swing = 0.5 * (A - energy) * thdot
        balance = -(10.0 * theta + 2.0 * thdot)
        u = np.where(cos > 0.85, balance, swing)
        return np.clip(u, -MAX_TORQUE, MAX_TORQUE)[:, None].astype(np.float32)

    def act(self, obs: np.ndarray, eps: np.ndarray | None = None, noise: float = 0.0) -> np.ndarray:
        """Same interface as policy.OnnxPolicy.act: eps is the caller's standard-normal draw."""
        obs = np.asarray(obs, np.float32).reshape(-1, 3)
        u = self.expert_torque(obs)
        sigma = self.noise + noise
        if eps is not None and sigma > 0.0:
            u = u + np.asarray(eps, np.float32).reshape(-1, 1) * (sigma * MAX_TORQUE)
        return np.clip(u, -MAX_TORQUE, MAX_TORQUE).astype(np.float32)


EXPERT = ScriptedPendulum()
MEDIUM = ScriptedPendulum(noise=2.5)


def policies() -> dict[str, ScriptedPendulum]:
    return {"expert": EXPERT, "medium": MEDIUM}


def gym_replay(theta: float, theta_dot: float, actions) -> dict:
    """What gymnasium's Pendulum-v1 gives for a start state and an action sequence, in the Rust
    example's replay format: observations[i] before action i, rewards[i] of action i."""
    from .envs import make_env

    env = make_env(ENV_ID)
    env.reset(seed=0)
    env.unwrapped.state = np.array([theta, theta_dot], dtype=np.float64)
    obs = [env.unwrapped._get_obs()]
    rewards = []
    for a in actions:
        o, r, _, _, _ = env.step(np.array([a], dtype=np.float32))
        obs.append(o)
        rewards.append(float(r))
    env.close()
    return {"observations": [list(map(float, o)) for o in obs[: len(actions)]], "rewards": rewards}


def rust_replay_command() -> list[str] | None:
    if shutil.which("cargo") is None or not (REPO_ROOT / "examples" / "pendulum.rs").exists():
        return None
    return ["cargo", "run", "--quiet", "--release", "--example", "pendulum", "--", "replay"]


def rust_replay(theta: float, theta_dot: float, actions, timeout: float = 1800) -> dict:
    cmd = rust_replay_command()
    if cmd is None:
        raise FileNotFoundError("cargo or examples/pendulum.rs not found")
    payload = json.dumps({"theta": theta, "theta_dot": theta_dot, "actions": list(map(float, actions))})
    out = subprocess.run(cmd, input=payload, capture_output=True, text=True, cwd=REPO_ROOT,
                         timeout=timeout, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure_references(episodes: int = 10, seed: int = 0) -> dict:
    from .envs import episode_stats, measure_random, save_reference
    from .rollout import evaluate_policy

    out = {"random": measure_random(ENV_ID, episodes, seed)}
    rng_streams = {"expert": 0, "medium": 1}
    for role, pol in policies().items():
        rng = np.random.default_rng([seed, rng_streams[role]])

        def act(obs, _r, pol=pol, rng=rng):
            return pol.act(obs[None], rng.standard_normal((1, 1)).astype(np.float32))[0]

        rets = evaluate_policy(ENV_ID, act, episodes, seed=seed, stream=50 + rng_streams[role])
        out[role] = episode_stats(rets) | {"policy": f"eval.pendulum scripted {role}", "seed": seed}
    for role, stats in out.items():
        save_reference(ENV_ID, role, stats)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--references", action="store_true", help="measure and save the references")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.references:
        for role, s in measure_references(args.episodes, args.seed).items():
            print(f"{ENV_ID} {role}: {s['mean']:.1f} +- {s['std']:.1f} over {s['episodes']} episodes")
    else:
        ap.print_help()


if __name__ == "__main__":
    main()
