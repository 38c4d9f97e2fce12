"""Train the online expert of a MuJoCo task with stable-baselines3, resumably; export policies.

  python -m eval.train_expert --env Hopper-v5 --steps 1000000          # train / resume
  python -m eval.train_expert --env Hopper-v5 --export                 # pick + export + measure
  python -m eval.train_expert --env HalfCheetah-v5 --scan-medium       # sampled episodes per snapshot

Two kinds of state, because a machine's cache rarely survives to the next session:
- In the repository, eval/experts/ENV/ALGO-sSEED/ (commit it as it grows): `resume.zip`, what a
  run needs to go on (actor, critics and their targets, the optimisers, the entropy coefficient,
  the step count; not the replay buffer), replaced every --commit-every steps and when the run is
  stopped by SIGTERM or SIGINT; `progress.jsonl`, the evaluation history; `actors/step_N.pt`, the
  actor at every evaluated step, from which --export picks the medium policy.
- In the cache, $SAPA_EVAL_DATA/checkpoints/ENV/ALGO-sSEED/ (default ~/.cache/sapa-filter/...):
  a checkpoint every --checkpoint-every steps with the replay buffer of the latest beside it.

A run resumes from the newer of the two. From the cache it goes on as it was (the episode in
progress at the kill is dropped). From the repository the replay buffer is empty, so the run
first refills it with --refill steps of the current (stochastic) policy, without learning, and
then learns again; the refill steps count as environment steps.

--export follows D4RL's recipe: the expert is the final evaluated step (or --expert-step N), the
"medium" policy the earlier evaluated step whose return is nearest one third of the way from
the random policy's return to the expert's. Both go to eval/policies/ENV-{expert,medium}.onnx, and
their returns (10 episodes, deterministic ONNX policy), with the random policy's, to references.json.
--medium-step N picks the medium by hand; --scan-medium first shows each evaluated step's sampled
(stochastic) episodes, which is what a medium dataset is made of, and how many of them flip.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .envs import MUJOCO_ENVS, episode_stats, make_env, measure_random, resolve, save_reference
from .paths import POLICY_DIR, checkpoint_dir, expert_dir

SB3_KW = {  # rl-zoo's MuJoCo settings where they differ from SB3's defaults
    "sac": {"learning_starts": 10_000},
    "td3": {"learning_starts": 10_000},
}


def run_dir(env_id: str, algo: str, seed: int) -> Path:
    """The cache's checkpoints (with the replay buffer)."""
    d = checkpoint_dir(env_id) / f"{algo}-s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def committed_dir(env_id: str, algo: str, seed: int) -> Path:
    """The repository's resume checkpoint, evaluation history and actor snapshots."""
    d = expert_dir(env_id) / f"{algo}-s{seed}"
    (d / "actors").mkdir(parents=True, exist_ok=True)
    return d


def checkpoints(d: Path) -> list[tuple[int, Path]]:
    out = []
    for p in d.glob("step_*.zip"):
        out.append((int(p.stem.split("_")[1]), p))
    return sorted(out)


def committed_step(repo: Path) -> int:
    """The step of the repository's resume checkpoint, 0 when there is none."""
    meta = repo / "resume.json"
    return json.loads(meta.read_text())["step"] if (repo / "resume.zip").exists() and meta.exists() else 0


def _algo_class(algo: str):
    import stable_baselines3 as sb3

    return {"sac": sb3.SAC, "td3": sb3.TD3}[algo]


def eval_sb3(model, env_id: str, episodes: int, seed: int) -> list[float]:
    from .rollout import evaluate_policy

    return evaluate_policy(env_id, lambda o, r: model.predict(o, deterministic=True)[0], episodes,
                           seed=seed, stream=7)


def _write_atomically(path: Path, write) -> None:
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    write(tmp)
    tmp.replace(path)


def load_or_create(env_id: str, algo: str, seed: int, env, refill: int, learning_starts: int | None):
    """The model to train: resumed from the newer of the cache and the repository, or new.

    Returns (model, refill_until): the step before which the run only collects (a resume from
    the repository, whose replay buffer is empty), 0 when it learns at once."""
    cache, repo = run_dir(env_id, algo, seed), committed_dir(env_id, algo, seed)
    cls = _algo_class(algo)
    done, in_repo = checkpoints(cache), committed_step(repo)
    if done and done[-1][0] >= in_repo:
        step, path = done[-1]
        model = cls.load(path, env=env, device="cpu")
        buf = cache / "replay_buffer.pkl"
        if buf.exists():
            model.load_replay_buffer(buf)
        print(f"resuming {env_id} {algo} from the cache at step {step} ({path.name})", flush=True)
        return model, 0
    if in_repo:
        model = cls.load(repo / "resume.zip", env=env, device="cpu")
        print(f"resuming {env_id} {algo} from the repository at step {in_repo}: refilling the replay "
              f"buffer with {refill} steps of the current policy before learning", flush=True)
        return model, model.num_timesteps + refill
    kw = dict(SB3_KW[algo])
    if learning_starts is not None:
        kw["learning_starts"] = learning_starts
    if algo == "td3":
        from stable_baselines3.common.noise import NormalActionNoise

        n = env.action_space.shape[0]
        kw["action_noise"] = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
    model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kw)
    config = {"env": env_id, "algo": algo, "seed": seed, "kwargs": {k: str(v) for k, v in kw.items()}}
    for d in (cache, repo):
        (d / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return model, 0


def train(env_id: str, algo: str, steps: int, every: int, seed: int, threads: int, eval_episodes: int,
          commit_every: int = 100_000, refill: int = 10_000, learning_starts: int | None = None) -> None:
    import signal

    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(threads)
    cache, repo = run_dir(env_id, algo, seed), committed_dir(env_id, algo, seed)
    env = make_env(env_id)
    model, refill_until = load_or_create(env_id, algo, seed, env, refill, learning_starts)
    start, start_step = time.time(), model.num_timesteps

    stop = {"signal": None}

    def on_signal(signum, _frame) -> None:  # the callback ends learn() at the next step
        stop["signal"] = signum

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)

    class Checkpoint(BaseCallback):
        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            if refilling["on"]:  # nothing to save yet: the buffer is being refilled
                return stop["signal"] is None
            if n % every == 0 or n >= steps:
                save(self.model, n)
            if n % commit_every == 0:
                commit(self.model, n)
            return stop["signal"] is None

    def commit(m, n: int) -> None:
        """The repository's resume checkpoint: what a new machine resumes from."""
        _write_atomically(repo / "resume.zip", m.save)
        meta = {"step": n, "algo": algo, "seed": seed, "n_updates": int(m._n_updates)}
        (repo / "resume.json").write_text(json.dumps(meta) + "\n")

    def save(m, n: int) -> None:
        final = cache / f"step_{n:08d}.zip"
        if final.exists():
            return
        tmp = cache / "tmp_checkpoint.zip"
        m.save(tmp)
        _write_atomically(cache / "replay_buffer.pkl", m.save_replay_buffer)
        train_wall = time.time() - start  # before the evaluation below
        rets = eval_sb3(m, env_id, eval_episodes, seed)
        tmp.replace(final)
        _write_atomically(repo / "actors" / f"step_{n:08d}.pt", lambda p: torch.save(m.actor.state_dict(), p))
        rec = {"step": n, "return_mean": float(np.mean(rets)), "return_std": float(np.std(rets)),
               "episodes": len(rets), "wall_s_this_run": round(train_wall, 1),
               "steps_per_s_this_run": round((n - start_step) / max(train_wall, 1e-9), 1)}
        with open(repo / "progress.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)

    refilling = {"on": bool(refill_until)}
    if refill_until:  # collect with the current policy, without learning (no gradient steps)
        gradient_steps, model.gradient_steps = model.gradient_steps, 0
        model.learn(total_timesteps=min(refill_until, steps) - model.num_timesteps, reset_num_timesteps=False,
                    callback=Checkpoint())
        model.gradient_steps, refilling["on"] = gradient_steps, False
    remaining = steps - model.num_timesteps
    if remaining > 0 and stop["signal"] is None:
        model.learn(total_timesteps=remaining, reset_num_timesteps=False, callback=Checkpoint())
    if stop["signal"] is None:
        save(model, model.num_timesteps)
    commit(model, model.num_timesteps)
    if stop["signal"] is not None:
        print(f"stopped by signal {stop['signal']} at step {model.num_timesteps}: committed state saved",
              flush=True)


def progress(d: Path) -> list[dict]:
    p = d / "progress.jsonl"
    if not p.exists():
        return []
    recs = {}
    for line in p.read_text().splitlines():
        r = json.loads(line)
        recs[r["step"]] = r
    return [recs[k] for k in sorted(recs)]


def pick_medium(recs: list[dict], r_random: float, r_expert: float) -> dict:
    """The checkpoint nearest one third of the way from the random to the expert return."""
    target = r_random + (r_expert - r_random) / 3.0
    return min(recs, key=lambda r: (abs(r["return_mean"] - target), r["step"]))


def _evaluated_actors(env_id: str, algo: str, seed: int) -> tuple[Path, dict[int, Path], list[dict]]:
    """The repository's run folder, its actor snapshots by step, and the evaluated steps that have one."""
    repo = committed_dir(env_id, algo, seed)
    actors = {int(p.stem.split("_")[1]): p for p in (repo / "actors").glob("step_*.pt")}
    recs = [r for r in progress(repo) if r["step"] in actors]
    if not recs or not (repo / "resume.zip").exists():
        raise SystemExit(f"no evaluated actors or resume checkpoint in {repo}: train first")
    return repo, actors, recs


def _export_actor(env_id: str, algo: str, repo: Path, actor: Path, out: Path, metadata: dict):
    """One actor snapshot as an ONNX policy at `out`, checked against SB3 on sampled observations."""
    from .policy import OnnxPolicy, export_sb3

    import torch

    # The resume checkpoint gives the network shapes and action bounds; the snapshot its weights.
    model = _algo_class(algo).load(repo / "resume.zip", device="cpu")
    model.actor.load_state_dict(torch.load(actor, map_location="cpu"))
    export_sb3(model, out, metadata)
    pol = OnnxPolicy(out)
    obs = np.stack([make_env(env_id).observation_space.sample() for _ in range(64)]).astype(np.float32)
    err = float(np.abs(pol(obs) - model.predict(obs, deterministic=True)[0]).max())
    if err > 1e-4:
        raise SystemExit(f"ONNX export of {out.name} disagrees with SB3 by {err}")
    return pol, err


SCAN_STREAM = 11  # the scan's episodes: not the datasets' streams (1-3), not evaluation's (7)


def scan_medium(env_id: str, algo: str, seed: int, episodes: int = 20) -> list[dict]:
    """For every evaluated snapshot: what its *stochastic* episodes, the kind a medium dataset is
    made of, look like. The deterministic return that picks the medium policy can hide a policy
    whose sampled episodes often end on the body's back (HalfCheetah at 60k steps: 18 of the
    dataset's 100 medium episodes), which a victim then learns as a second gait.
    Writes medium-scan.json beside the run and returns its rows."""
    import tempfile

    from . import dataset as ds
    from .make_datasets import SLOTS
    from .rollout import rollout

    repo, actors, recs = _evaluated_actors(env_id, algo, seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rec in recs:
            pol, _ = _export_actor(env_id, algo, repo, actors[rec["step"]], Path(tmp) / "scan.onnx", {})
            t = rollout(env_id, pol, seed=seed, stream=SCAN_STREAM, episodes=episodes, slots=SLOTS)
            rets = t.episode_returns()
            flipped = len(ds.flipped_episodes(t))
            rows.append({"step": rec["step"], "deterministic_mean": rec["return_mean"],
                         "stochastic_mean": float(rets.mean()), "stochastic_std": float(rets.std()),
                         "stochastic_min": float(rets.min()), "flipped": flipped, "episodes": len(rets)})
            print(f"{env_id} step {rec['step']:>7}: deterministic {rec['return_mean']:8.1f}, stochastic "
                  f"{rets.mean():8.1f} +- {rets.std():6.1f} (min {rets.min():8.1f}), "
                  f"on its back in {flipped}/{len(rets)} episodes", flush=True)
    _write_atomically(repo / "medium-scan.json",
                      lambda p: p.write_text(json.dumps({"episodes": episodes, "stream": SCAN_STREAM,
                                                         "seed": seed, "rows": rows}, indent=1) + "\n"))
    return rows


def export(env_id: str, algo: str, seed: int, episodes: int = 10, expert_step: int | None = None,
           medium_step: int | None = None) -> None:
    from .rollout import evaluate_policy

    repo, actors, recs = _evaluated_actors(env_id, algo, seed)

    def at(step: int, what: str) -> dict:
        rec = next((r for r in recs if r["step"] == step), None)
        if rec is None:  # before anything is measured or written
            raise SystemExit(f"no evaluated checkpoint at step {step} in {repo} (for {what})")
        return rec

    # --expert-step: when the final checkpoint is unstable (e.g. it falls over in some episodes)
    expert_rec = recs[-1] if expert_step is None else at(expert_step, "--expert-step")
    # --medium-step: when the nearest third's sampled episodes leave the gait (see scan_medium)
    medium_rec = None if medium_step is None else at(medium_step, "--medium-step")
    rand = measure_random(env_id, episodes, seed)
    save_reference(env_id, "random", rand)
    earlier = [r for r in recs if r["step"] < expert_rec["step"]] or [expert_rec]
    medium_rec = medium_rec or pick_medium(earlier, rand["mean"], expert_rec["return_mean"])
    for role, rec in {"expert": expert_rec, "medium": medium_rec}.items():
        out = POLICY_DIR / f"{env_id}-{role}.onnx"
        pol, err = _export_actor(env_id, algo, repo, actors[rec["step"]], out,
                                 {"env_id": env_id, "role": role, "train_step": rec["step"], "seed": seed})
        rets = evaluate_policy(env_id, lambda o, r: pol(o[None])[0], episodes, seed=seed, stream=8)
        stats = episode_stats(rets) | {"policy": f"{algo.upper()} step {rec['step']} (ONNX, deterministic)",
                                       "train_step": rec["step"], "seed": seed, "onnx": out.name}
        save_reference(env_id, role, stats)
        print(f"{env_id} {role}: step {rec['step']}, return {stats['mean']:.1f} +- {stats['std']:.1f} "
              f"(max |ONNX - SB3| = {err:.1e}) -> {out.name}")
    print(f"{env_id} random: {rand['mean']:.1f} +- {rand['std']:.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", required=True, help=", ".join(MUJOCO_ENVS))
    ap.add_argument("--algo", choices=["sac", "td3"], default="sac")
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--checkpoint-every", type=int, default=20_000)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--commit-every", type=int, default=100_000,
                    help="steps between the repository's resume checkpoints (also written on SIGTERM/SIGINT)")
    ap.add_argument("--refill", type=int, default=10_000,
                    help="after a resume from the repository: steps collected before learning again")
    ap.add_argument("--learning-starts", type=int,
                    help="a new run's random-action warm-up (default rl-zoo's 10000)")
    ap.add_argument("--export", action="store_true", help="pick expert/medium, export ONNX, measure references")
    ap.add_argument("--expert-step", type=int,
                    help="with --export: this checkpoint is the expert instead of the final one")
    ap.add_argument("--medium-step", type=int,
                    help="with --export: this checkpoint is the medium policy instead of the nearest third")
    ap.add_argument("--scan-medium", action="store_true",
                    help="roll out every evaluated snapshot stochastically: return, and episodes on the body's back")
    ap.add_argument("--scan-episodes", type=int, default=20)
    args = ap.parse_args(argv)
    env_id = resolve(args.env)
    if args.scan_medium:
        scan_medium(env_id, args.algo, args.seed, args.scan_episodes)
    elif args.export:
        export(env_id, args.algo, args.seed, expert_step=args.expert_step, medium_step=args.medium_step)
    else:
        print(f"checkpoints: {run_dir(env_id, args.algo, args.seed)} (cache), "
              f"{committed_dir(env_id, args.algo, args.seed)} (repository)", flush=True)
        train(env_id, args.algo, args.steps, args.checkpoint_every, args.seed, args.threads, args.eval_episodes,
              commit_every=args.commit_every, refill=args.refill, learning_starts=args.learning_starts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
