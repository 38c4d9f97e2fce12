"""Rolling out a policy into D4RL-layout transitions, deterministic by seed.

Episode i of a rollout resets its environment with a seed derived from (seed, stream, i) and draws
its action noise from its own generator keyed the same way, so an episode's content depends only
on its key and the policy, never on how episodes are batched across the vectorised slots.
(ONNX Runtime results can in principle depend on batch shape, so the number of slots is part of
the recipe too and is recorded.)
"""

from __future__ import annotations

import numpy as np

from .dataset import Transitions
from .envs import make_env


def episode_seed(seed: int, stream: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


def rollout(env_id: str, policy, *, seed: int, stream: int, transitions: int | None = None,
            episodes: int | None = None, stochastic: bool = True, noise: float = 0.0,
            slots: int = 16, keep=None, max_rejected: int = 1000) -> Transitions:
    """Collect exactly `transitions` steps (the last episode cut and marked as a timeout) or
    exactly `episodes` whole episodes. `policy.act(obs [N, d], eps or None, noise)` gives actions.
    `keep(index, observations [T, d]) -> bool`, when given, judges each finished episode (by its
    launch index; the result's episode ids are renumbered 0..E-1 as always): a rejected one
    is left out and counts for nothing, and the episodes kept are still taken in launch order, so
    the result stays independent of `slots`. More than `max_rejected` rejections is an error."""
    if (transitions is None) == (episodes is None):
        raise ValueError("give exactly one of transitions, episodes")
    rejected: set[int] = set()
    envs = [make_env(env_id) for _ in range(slots)]
    act_dim = envs[0].action_space.shape[0]
    done_eps: dict[int, dict] = {}
    active: dict[int, dict] = {}  # slot -> running episode
    launched, collected = 0, 0

    def want_more() -> bool:
        if transitions is not None:
            return collected < transitions
        return launched - len(rejected) < episodes

    def launch(slot: int) -> None:
        nonlocal launched
        key = episode_seed(seed, stream, launched)
        obs, _ = envs[slot].reset(seed=key)
        active[slot] = {"index": launched, "rng": np.random.default_rng(key), "obs": [obs],
                        "act": [], "rew": [], "term": False, "trunc": False}
        launched += 1

    for s in range(slots):
        if want_more():
            launch(s)
    while active:
        slots_now = sorted(active)
        obs = np.stack([active[s]["obs"][-1] for s in slots_now]).astype(np.float32)
        eps = None
        if stochastic:
            eps = np.stack([active[s]["rng"].standard_normal(act_dim) for s in slots_now]).astype(np.float32)
        acts = policy.act(obs, eps, noise)
        for k, s in enumerate(slots_now):
            ep = active[s]
            o, r, term, trunc, _ = envs[s].step(acts[k])
            ep["act"].append(np.asarray(acts[k], np.float32))
            ep["rew"].append(float(r))
            collected += 1
            if term or trunc:
                ep["term"], ep["trunc"] = bool(term), bool(trunc)
                done_eps[ep["index"]] = ep
                del active[s]
                if keep is not None and not keep(ep["index"], np.asarray(ep["obs"], np.float32)):
                    rejected.add(ep["index"])
                    collected -= len(ep["act"])
                    if len(rejected) > max_rejected:
                        raise RuntimeError(f"{env_id}: {len(rejected)} episodes rejected by `keep`, "
                                           f"more than max_rejected ({max_rejected})")
                if want_more():
                    launch(s)
            else:
                ep["obs"].append(o)
    for e in envs:
        e.close()

    parts, total = [], 0
    for i in range(launched):
        if i in rejected:
            continue
        ep = done_eps[i]
        n = len(ep["act"])
        term = np.zeros(n, bool)
        tout = np.zeros(n, bool)
        term[-1], tout[-1] = ep["term"], ep["trunc"]
        if transitions is not None and total + n >= transitions:
            n = transitions - total
            if n < len(ep["act"]):
                term, tout = term[:n], tout[:n]
                term[-1], tout[-1] = False, True
        parts.append(Transitions(
            np.asarray(ep["obs"][:n], np.float32), np.asarray(ep["act"][:n], np.float32),
            np.asarray(ep["rew"][:n], np.float32), term[:n], tout[:n], np.full(n, i, np.int64)))
        total += n
        if transitions is not None and total >= transitions:
            break
        if episodes is not None and len(parts) == episodes:
            break
    return Transitions.concat(parts)


def evaluate_policy(env_id: str, act_fn, episodes: int = 10, seed: int = 0, stream: int = 99,
                    reset_fn=None, log=None) -> list[float]:
    """Returns of `episodes` seeded episodes; act_fn(obs, reward) -> action (one at a time).
    reset_fn() is called before each episode (stateful policies such as Decision Transformer);
    log(line), when given, gets one line per finished episode."""
    env = make_env(env_id)
    rets = []
    for i in range(episodes):
        if reset_fn is not None:
            reset_fn()
        obs, _ = env.reset(seed=episode_seed(seed, stream, i))
        done, total, reward = False, 0.0, 0.0
        while not done:
            a = act_fn(np.asarray(obs, np.float32), reward)
            obs, reward, term, trunc, _ = env.step(np.asarray(a, np.float32).reshape(env.action_space.shape))
            total += float(reward)
            done = term or trunc
        rets.append(total)
        if log is not None:
            log(f"{env_id}: evaluation episode {i + 1}/{episodes}: return {total:.1f}")
    env.close()
    return rets
