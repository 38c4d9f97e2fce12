"""Measure victims' updates/s (and evaluation time) on this machine, on synthetic data.

  python -m eval.profile_victims --env Hopper-v5 --victims bc iql cql bcq dt --seconds 60 --threads 1
  python -m eval.profile_victims --victims cql --set n_action_samples=4 --set compile_graph=true

Speed depends on the dimensions and the configs only, so random Hopper-shaped data (episodes of
1000 steps) is enough. Prints one JSON line per victim.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from . import dataset as ds
from .batches import vectorise_sampling
from .envs import ENVS, resolve
from .victims import VICTIMS, config, quiet, set_threads, to_mdp, updates_for


def synthetic(env_id: str, n: int = 20_000, seed: int = 0) -> ds.Transitions:
    spec = ENVS[env_id]
    rng = np.random.default_rng(seed)
    ep = np.arange(n) // spec.horizon
    ends = np.append(ep[1:] != ep[:-1], True)
    return ds.Transitions(rng.standard_normal((n, spec.obs_dim)).astype(np.float32),
                          rng.uniform(-1, 1, (n, spec.act_dim)).astype(np.float32),
                          rng.standard_normal(n).astype(np.float32), np.zeros(n, bool), ends, ep.astype(np.int64))


def parse_settings(pairs: list[str]) -> dict:
    """KEY=VALUE config overrides: integers, floats and true/false become numbers and booleans."""
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set takes KEY=VALUE, got {pair!r}")
        low = text.lower()
        if low in ("true", "false"):
            out[key] = low == "true"
            continue
        try:
            out[key] = int(text)
        except ValueError:
            try:
                out[key] = float(text)
            except ValueError:
                out[key] = text
    return out


def measure(victim: str, env_id: str, seconds: float, threads: int, probe: int, profile: str,
            eval_episodes: int = 0, settings: dict | None = None, sampler: str = "vectorised") -> dict:
    set_threads(threads)
    quiet()
    import d3rlpy

    d3rlpy.seed(0)
    data = to_mdp(synthetic(env_id))
    import dataclasses

    algo = dataclasses.replace(config(victim, 10**6, env_id, profile), **(settings or {})).create(device=False)
    if sampler == "vectorised":
        vectorise_sampling(data, algo)
    kw = dict(logger_adapter=d3rlpy.logging.NoopAdapterFactory(), show_progress=False, save_interval=10**9)
    algo.fit(data, n_steps=probe, n_steps_per_epoch=probe, **kw)  # build + warm up
    t = time.time()
    n = probe
    algo.fit(data, n_steps=n, n_steps_per_epoch=n, **kw)
    dt = time.time() - t
    n = max(probe, int(n * seconds / max(dt, 1e-3)))  # scale to the time budget
    t = time.time()
    algo.fit(data, n_steps=n, n_steps_per_epoch=n, **kw)
    dt = time.time() - t
    out = {"victim": victim, "env": env_id, "config": profile, "settings": settings or {}, "sampler": sampler,
           "threads": threads, "updates": n,
           "seconds": round(dt, 1), "updates_per_s": round(n / dt, 1)}
    if eval_episodes:
        from .victims import evaluate

        t = time.time()
        evaluate(algo, victim, env_id, eval_episodes, 0, target_return=1000.0)
        out["eval_s_per_episode"] = round((time.time() - t) / eval_episodes, 1)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--victims", nargs="+", default=VICTIMS)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--probe", type=int, default=20)
    ap.add_argument("--eval-episodes", type=int, default=0, help="also time this many evaluation episodes")
    ap.add_argument("--config", choices=["full", "cpu"], default="cpu",
                    help="hyperparameters: the reproduction's (full) or the cpu profile's")
    ap.add_argument("--sampler", choices=["vectorised", "d3rlpy"], default="vectorised",
                    help="how mini-batches are drawn: eval/batches.py's (what victims use) or d3rlpy's own loop")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a field of the victim's d3rlpy config (e.g. n_action_samples=4, "
                         "batch_size=128, compile_graph=true)")
    args = ap.parse_args(argv)
    try:
        settings = parse_settings(args.set)
    except ValueError as e:
        ap.error(str(e))
    for v in args.victims:
        env_id = resolve(args.env)
        r = measure(v, env_id, args.seconds, args.threads, args.probe, args.config, args.eval_episodes, settings,
                    args.sampler)
        n = updates_for("cpu", v, env_id)
        r["cpu_profile_updates"] = n
        r["cpu_profile_minutes"] = round(n / r["updates_per_s"] / 60, 1)
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
