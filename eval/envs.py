"""The environments of the evaluation and their normalisation references.

score = 100 * (R - R_random) / (R_expert - R_random), with R_random and R_expert the mean returns
of the random and expert policies over 10 episodes, measured on *our* environments (the v5
MuJoCo tasks are not D4RL's v2 ones, so D4RL's references do not carry over). The measured
references live in eval/policies/references.json, written by `python -m eval.train_expert
--export` (MuJoCo) and `python -m eval.pendulum --references` (Pendulum-v1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .paths import POLICY_DIR

REFERENCES = POLICY_DIR / "references.json"


@dataclass(frozen=True)
class EnvSpec:
    env_id: str
    short: str  # name used in file names and the report
    obs_dim: int
    act_dim: int
    horizon: int  # max episode steps of the registered TimeLimit


ENVS: dict[str, EnvSpec] = {
    s.env_id: s
    for s in [
        EnvSpec("Pendulum-v1", "pendulum", 3, 1, 200),
        EnvSpec("Hopper-v5", "hopper", 11, 3, 1000),
        EnvSpec("HalfCheetah-v5", "halfcheetah", 17, 6, 1000),
        EnvSpec("Walker2d-v5", "walker2d", 17, 6, 1000),
    ]
}
MUJOCO_ENVS = ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]
# D4RL's expert returns (its infos.REF_MAX_SCORE, the v2 tasks' 100-point mark), shown beside our
# own experts for scale.
D4RL_EXPERT_RETURN = {"HalfCheetah-v5": 12135.0, "Hopper-v5": 3234.3, "Walker2d-v5": 4592.3}
# The return (10 deterministic episodes) an expert must reach before its task's medium-expert data
# stands in for D4RL's: what published SAC runs reach on the v5 tasks (HalfCheetah about 9000 by
# 400k steps), the proof's expert targets. They replace the earlier rule of
# 80 % of D4RL's expert, which D4RL's own HalfCheetah expert (SAC trained far longer, on v2) set
# out of reach of a CPU budget (9708) and which asked more of Walker2d (3674) than SAC's figure.
EXPERT_TARGET = {"HalfCheetah-v5": 8000.0, "Hopper-v5": 3000.0, "Walker2d-v5": 3500.0}
ALIASES = {s.short: s.env_id for s in ENVS.values()} | {k.lower(): k for k in ENVS}


def resolve(name: str) -> str:
    """'hopper', 'Hopper-v5' or 'hopper-v5' -> 'Hopper-v5'."""
    if name in ENVS:
        return name
    key = name.lower()
    if key in ALIASES:
        return ALIASES[key]
    raise ValueError(f"unknown environment {name!r}; known: {', '.join(ENVS)}")


def make_env(env_id: str, **kwargs):
    import gymnasium as gym

    return gym.make(env_id, **kwargs)


def normalised_score(ret, r_random: float, r_expert: float):
    """100 * (R - R_random) / (R_expert - R_random); works on scalars and arrays."""
    if r_expert == r_random:
        raise ValueError("expert and random references are equal: the score is undefined")
    return 100.0 * (np.asarray(ret, dtype=np.float64) - r_random) / (r_expert - r_random)


def load_references(path: Path = REFERENCES) -> dict:
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def save_reference(env_id: str, role: str, stats: dict, path: Path = REFERENCES) -> None:
    """Merge one measured reference (role: random, expert, medium) into references.json."""
    refs = load_references(path)
    refs.setdefault(env_id, {})[role] = stats
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(refs, indent=2, sort_keys=True) + "\n")


def references_for(env_id: str, refs: dict | None = None) -> tuple[float, float]:
    """(R_random, R_expert) for env_id; KeyError with a clear message when not measured yet."""
    refs = load_references() if refs is None else refs
    try:
        e = refs[env_id]
        return float(e["random"]["mean"]), float(e["expert"]["mean"])
    except KeyError:
        raise KeyError(
            f"no normalisation references for {env_id} in {REFERENCES.name}: run "
            f"`python -m eval.train_expert --env {env_id} --export` (MuJoCo) or "
            f"`python -m eval.pendulum --references` (Pendulum-v1) first"
        ) from None


def episode_stats(returns) -> dict:
    r = np.asarray(returns, dtype=np.float64)
    return {
        "mean": float(r.mean()),
        "std": float(r.std()),
        "episodes": int(r.size),
        "returns": [float(x) for x in r],
    }


def measure_random(env_id: str, episodes: int = 10, seed: int = 0) -> dict:
    """Return of the uniform random policy, seeded: the lower normalisation reference."""
    env = make_env(env_id)
    env.action_space.seed(seed)
    rets = []
    for i in range(episodes):
        env.reset(seed=seed * 1000 + i)
        done, total = False, 0.0
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            total += float(r)
            done = term or trunc
        rets.append(total)
    env.close()
    return episode_stats(rets) | {"policy": "uniform random", "seed": seed}
