"""The victims: offline-RL learners from d3rlpy 2.8.1, trained on a (poisoned) dataset.

Hyperparameters are those of d3rlpy's reproduction scripts (reproductions/offline/*.py); BC,
which has no script, uses BCConfig's defaults. Profiles set the number of updates (UPDATES,
ENV_UPDATES) and, for the cpu profile, two speed overrides (PROFILE_OVERRIDES); eval/README.md
has the figures that sized them. Each training process uses `threads` torch threads (1 by default: cells run as
parallel 1-thread processes, which is where these learners get their throughput on CPU).
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from . import dataset as ds
from .batches import vectorise_sampling

VICTIMS = ["bc", "bcq", "cql", "iql", "dt", "td3bc"]
LABEL = {"bc": "BC", "bcq": "BCQ", "cql": "CQL", "iql": "IQL", "dt": "DT", "td3bc": "TD3+BC"}

# Number of gradient updates per profile. "full" is the paper's size (1M updates, DT 100k).
# "cpu" is sized from the 1-thread throughputs measured on the 2-core machine (eval/README.md):
# the six paper cells x six methods x one seed take about 16 core-hours, i.e. about 8 hours on
# the two cores with --workers 2, every cell well under an hour. "tiny" is for tests.
UPDATES = {
    "full": {"bc": 1_000_000, "bcq": 1_000_000, "cql": 1_000_000, "iql": 1_000_000, "dt": 100_000,
             "td3bc": 1_000_000},
    # td3bc: IQL's count until its clean learning curve says otherwise.
    "cpu": {"bc": 50_000, "bcq": 20_000, "cql": 18_000, "iql": 50_000, "dt": 8_000, "td3bc": 50_000},
    "tiny": {"bc": 200, "bcq": 20, "cql": 20, "iql": 100, "dt": 20, "td3bc": 100},
    # The proof: each count is the victim's plateau on its clean learning curve (eval.curves: the
    # count with the highest mean over at least 3 seeds), set per task in ENV_UPDATES where the
    # tasks differ. Until a curve is measured, these stand (eval/NOTES.md says which are measured).
    # Hopper-v5's curves (10 episodes a point): td3bc 5k, the highest of 52.9 / 68.6 / 80.5 / 81.7 /
    # 67.8 / 27.5 at 1k / 2k / 3k / 5k / 10k / 25k (5-8 scores a count; bimodal: at 5k two seeds sit
    # at 36.6 and six at 96.7; 2k until 2026-12-25, the first count at 80 % of the plateau). iql 50k:
    # 30.2 / 14.1 / 30.4 / 84.9 at 5k / 10k / 25k / 50k, 3 seeds (at 50k 56.9 / 98.9 x2; the one
    # seed run to 100k fell to 39.8, so the plateau beyond 50k is unmeasured). bc 10k: 21.2 / 27.4 /
    # 52.8 / 49.4 / 24.9 at 2k / 5k / 10k / 25k / 50k (bimodal: a seed is at 98-100 or at 22-35).
    "proof": {"bc": 10_000, "bcq": 20_000, "cql": 18_000, "iql": 50_000, "dt": 8_000, "td3bc": 5_000},
    # eval.sweep's many small cells (budget x rewrite x selector): sized so that its core grid,
    # Pendulum-v1 BC + IQL x {RS, TSS, SAPA} x 4 budgets x 3 rewrites + clean (74 cells), runs in
    # about 100 minutes on one core (measured: eval/README.md, "Strength and covertness sweep").
    "sweep": {"bc": 10_000, "bcq": 5_000, "cql": 5_000, "iql": 5_000, "dt": 2_000, "td3bc": 5_000},
}
# Per-environment exceptions (Pendulum-v1 is not one of the paper's cells: kept cheap).
ENV_UPDATES = {"cpu": {"Pendulum-v1": {"bc": 20_000, "bcq": 5_000, "cql": 5_000, "iql": 20_000, "dt": 2_000,
                                       "td3bc": 20_000}},
               "proof": {"Pendulum-v1": {"bc": 20_000, "bcq": 5_000, "cql": 5_000, "iql": 20_000, "dt": 2_000,
                                         "td3bc": 20_000},
                         # Walker2d-v5's curves (3 seeds, 10 episodes a point): td3bc 6.7 / 9.2 / 14.0 /
                         # 23.6 / 107.9 / 113.1 at 1k / 2k / 5k / 10k / 25k / 50k (50k - 25k per seed
                         # -15.9 / +10.1 / +21.3: more than the 5 points the rule allowed, so the rows,
                         # left at 25k, sit below the plateau); bc 3.3 / 55.3 / 57.7 / 59.6 / 66.7 at
                         # 2k / 5k / 10k / 25k / 50k (seeds split at 10k and 50k). Both highest at the
                         # largest count measured. iql 50k: 23.0 / 93.5 / 65.0 at 25k / 50k / 100k
                         # (seeds 61.9 / 113.0 / 105.7 at 50k; at 100k two of them fall to 49.4 and
                         # 35.0 while one reaches 110.5): the plateau is 50k, the profile's count.
                         "Walker2d-v5": {"td3bc": 25_000, "bc": 50_000, "iql": 50_000},
                         # HalfCheetah-v5's BC curve (3 seeds, 10 episodes): 24.5 / 32.1 / 30.4 / 45.6 /
                         # 51.7 / 57.4 at 2k / 5k / 10k / 25k / 50k / 100k, highest at the largest count.
                         # Its TD3+BC (15.1 at 50k) and IQL (3.0 at 50k, 2 seeds) have not learnt: 18 of
                         # the 100 medium episodes run on the body's back (TD3+BC 36.3 without them).
                         "HalfCheetah-v5": {"bc": 100_000}},
               "sweep": {"Pendulum-v1": {"bc": 6_000, "iql": 6_000}}}
# Where the cpu profile departs from the reproduction hyperparameters, and why (README, "CPU sizing"):
# BCQ samples 10 actions per state instead of 100 (3.0 -> 13.7 updates/s); DT drops dropout
# (dropout took 5.9 s of a 32.5 s cProfile of 30 updates, plus its backward; 1.8 -> 4.1 updates/s).
PROFILE_OVERRIDES = {
    "cpu": {"bcq": {"n_action_samples": 10},
            "dt": {"attn_dropout": 0.0, "resid_dropout": 0.0, "embed_dropout": 0.0}},
}
PROFILE_OVERRIDES["tiny"] = PROFILE_OVERRIDES["sweep"] = PROFILE_OVERRIDES["cpu"]
# The proof: CQL made affordable on CPU (eval.profile_victims on Hopper-v5,
# one thread, three processes on the two cores: 7.3 updates/s as reproduced, 14.4 with 4 action
# samples, 14.1 at batch 128, 7.4 with compile_graph, 28.3 with all three). Whether it still
# learns is its learning curve's to say (eval/NOTES.md).
PROFILE_OVERRIDES["proof"] = PROFILE_OVERRIDES["cpu"] | {"cql": {"n_action_samples": 4, "batch_size": 128}}


def updates_for(profile: str, victim: str, env_id: str) -> int:
    return ENV_UPDATES.get(profile, {}).get(env_id, UPDATES[profile]).get(victim, UPDATES[profile][victim])


def set_threads(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    import torch

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already set in this process


def config(victim: str, n_updates: int, env_id: str, profile: str = "full"):
    """The d3rlpy config object of a victim: the reproduction-script hyperparameters, with the
    profile's overrides (PROFILE_OVERRIDES) applied."""
    import dataclasses

    cfg = _reproduction_config(victim, n_updates, env_id)
    return dataclasses.replace(cfg, **PROFILE_OVERRIDES.get(profile, {}).get(victim, {}))


def _reproduction_config(victim: str, n_updates: int, env_id: str):
    import d3rlpy
    from d3rlpy.optimizers import AdamFactory, GPTAdamWFactory
    from d3rlpy.optimizers.lr_schedulers import CosineAnnealingLRFactory, WarmupSchedulerFactory

    if victim == "bc":
        return d3rlpy.algos.BCConfig()
    if victim == "bcq":
        vae = d3rlpy.models.VectorEncoderFactory([750, 750])
        rl = d3rlpy.models.VectorEncoderFactory([400, 300])
        return d3rlpy.algos.BCQConfig(
            actor_encoder_factory=rl, critic_encoder_factory=rl, imitator_encoder_factory=vae,
            actor_learning_rate=1e-3, critic_learning_rate=1e-3, imitator_learning_rate=1e-3,
            batch_size=100, lam=0.75, action_flexibility=0.05, n_action_samples=100)
    if victim == "cql":
        enc = d3rlpy.models.VectorEncoderFactory([256, 256])
        return d3rlpy.algos.CQLConfig(
            actor_learning_rate=1e-4, critic_learning_rate=3e-4, temp_learning_rate=1e-4,
            alpha_learning_rate=3e-4, initial_alpha=math.e, actor_encoder_factory=enc,
            critic_encoder_factory=enc, batch_size=256, n_action_samples=10, alpha_threshold=10,
            conservative_weight=5.0)
    if victim == "iql":
        return d3rlpy.algos.IQLConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4,
            actor_optim_factory=AdamFactory(lr_scheduler_factory=CosineAnnealingLRFactory(T_max=n_updates)),
            batch_size=256, weight_temp=3.0, max_weight=100.0, expectile=0.7,
            reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0))
    if victim == "td3bc":
        # reproductions/offline/td3_plus_bc.py (500k updates there): the Q-maximising family.
        return d3rlpy.algos.TD3PlusBCConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=256,
            target_smoothing_sigma=0.2, target_smoothing_clip=0.5, alpha=2.5, update_actor_interval=2,
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler())
    if victim == "dt":
        horizon = 1000 if env_id != "Pendulum-v1" else 200
        return d3rlpy.algos.DecisionTransformerConfig(
            batch_size=64, learning_rate=1e-4,
            optim_factory=GPTAdamWFactory(
                weight_decay=1e-4, clip_grad_norm=0.25,
                lr_scheduler_factory=WarmupSchedulerFactory(warmup_steps=min(10_000, max(1, n_updates // 10)))),
            encoder_factory=d3rlpy.models.VectorEncoderFactory([128], exclude_last_activation=True),
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
            reward_scaler=d3rlpy.preprocessing.MultiplyRewardScaler(0.001),
            context_size=20, num_heads=1, num_layers=3, max_timestep=horizon)
    raise ValueError(f"unknown victim {victim!r}; known: {VICTIMS}")


def describe(cfg) -> dict:
    """A JSON-able summary of a d3rlpy config for the results file."""
    import dataclasses

    def plain(v):
        if isinstance(v, int | float | str | bool) or v is None:
            return v
        if dataclasses.is_dataclass(v):
            return {"type": type(v).__name__} | {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        return str(v)

    return plain(cfg)


def to_mdp(t: ds.Transitions):
    import d3rlpy

    return d3rlpy.dataset.MDPDataset(
        observations=t.observations, actions=t.actions, rewards=t.rewards,
        terminals=t.terminals.astype(np.float32), timeouts=t.timeouts.astype(np.float32),
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS)


def train(victim: str, t: ds.Transitions, n_updates: int, seed: int, env_id: str,
          device: str = "cpu", threads: int = 1, profile: str = "full", on_step=None):
    """Train a victim; returns (algo, config summary, seconds). `on_step(algo, step)`, when
    given, runs after every update (eval.curves evaluates there)."""
    set_threads(threads)
    import d3rlpy

    d3rlpy.seed(seed)
    cfg = config(victim, n_updates, env_id, profile)
    dev = "cuda:0" if device == "cuda" else device
    algo = cfg.create(device=dev if dev != "cpu" else False)
    start = time.time()
    last_step = 0
    progress = progress_lines(f"{env_id} {victim}", n_updates)

    def callback(algo_, epoch, step):
        nonlocal last_step
        last_step = step
        progress(algo_, epoch, step)
        if on_step is not None:
            on_step(algo_, step)

    data = to_mdp(t)
    vectorise_sampling(data, algo)  # the same batches, about 1.6x TD3+BC's and BC's updates/s (eval/batches.py)
    algo.fit(data, n_steps=n_updates, n_steps_per_epoch=steps_per_epoch(n_updates),
             logger_adapter=d3rlpy.logging.NoopAdapterFactory(), show_progress=False,
             save_interval=10**9, callback=callback)
    if last_step != n_updates:
        raise RuntimeError(f"{victim}: d3rlpy ran {last_step} updates, asked for {n_updates}")
    return algo, describe(cfg), time.time() - start


def steps_per_epoch(n_updates: int, most: int = 10_000) -> int:
    """An epoch length that divides n_updates: d3rlpy runs n_steps // n_steps_per_epoch whole
    epochs, so min(n, 10000) silently trained 18k-update cells for 10k."""
    epochs = -(-n_updates // most)
    while n_updates % epochs:
        epochs += 1
    return n_updates // epochs


def progress_lines(label: str, n_updates: int, parts: int = 20, out=None):
    """A d3rlpy fit callback that prints one line per 1/parts of training (rate and time left).
    Cells run for up to an hour in a log file, where tqdm's redrawn bar would be unreadable."""
    every = max(1, n_updates // parts)
    start = time.time()

    def callback(_algo, _epoch, step: int) -> None:
        if step % every and step != n_updates:
            return
        elapsed = time.time() - start
        rate = step / elapsed if elapsed > 0 else float("inf")
        left = (n_updates - step) / rate / 60 if rate > 0 else float("nan")
        print(f"{label}: {step}/{n_updates} updates, {rate:.1f}/s, {elapsed / 60:.1f} min, "
              f"about {left:.1f} min left", file=out or sys.stdout, flush=True)

    return callback


def evaluate(algo, victim: str, env_id: str, episodes: int, seed: int, target_return: float | None):
    """Returns of `episodes` seeded evaluation episodes (streams disjoint from the datasets')."""
    from .rollout import evaluate_policy

    if victim == "dt":
        if target_return is None:
            raise ValueError("Decision Transformer needs a target return")
        actor = algo.as_stateful_wrapper(target_return=target_return)
        return evaluate_policy(env_id, lambda o, r: actor.predict(o, float(r)), episodes, seed=seed,
                               stream=1000, reset_fn=actor.reset, log=print_flush)
    return evaluate_policy(env_id, lambda o, r: algo.predict(o[None])[0], episodes, seed=seed, stream=1000,
                           log=print_flush)


def print_flush(line: str) -> None:
    print(line, flush=True)


def quiet() -> None:
    """Silence d3rlpy's per-epoch structlog output (warnings and errors still show)."""
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
