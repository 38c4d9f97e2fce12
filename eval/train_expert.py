"""Train the online expert of a MuJoCo task with stable-baselines3, resumably; export policies.

  python -m eval.train_expert --env Hopper-v5 --steps 1000000          # train / resume
  python -m eval.train_expert --env Hopper-v5 --export                 # pick + export + measure

Training saves a checkpoint (policy + optimiser state) every --checkpoint-every steps into
$SAPA_EVAL_DATA/checkpoints/ENV/ALGO-sSEED/ (default ~/.cache/sapa-filter/eval-data/...), with the
replay buffer of the latest checkpoint beside it, and evaluates each checkpoint (deterministic,
--eval-episodes episodes) into progress.jsonl. A killed run resumes from its latest checkpoint
(the episode in progress at the kill is dropped; everything else continues as it was).

--export follows D4RL's recipe: the expert is the final checkpoint (or --expert-step N), the
"medium" policy the earlier checkpoint whose evaluated return is nearest one third of the way from
the random policy's return to the expert's. Both go to eval/policies/ENV-{expert,medium}.onnx, and their returns
(10 episodes, deterministic ONNX policy), with the random policy's, to references.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .envs import MUJOCO_ENVS, episode_stats, make_env, measure_random, resolve, save_reference
from .paths import POLICY_DIR, checkpoint_dir

SB3_KW = {  # rl-zoo's MuJoCo settings where they differ from SB3's defaults
    "sac": {"learning_starts": 10_000},
    "td3": {"learning_starts": 10_000},
}


def run_dir(env_id: str, algo: str, seed: int) -> Path:
    d = checkpoint_dir(env_id) / f"{algo}-s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def checkpoints(d: Path) -> list[tuple[int, Path]]:
    out = []
    for p in d.glob("step_*.zip"):
        out.append((int(p.stem.split("_")[1]), p))
    return sorted(out)


def _algo_class(algo: str):
    import stable_baselines3 as sb3

    return {"sac": sb3.SAC, "td3": sb3.TD3}[algo]


def eval_sb3(model, env_id: str, episodes: int, seed: int) -> list[float]:
    from .rollout import evaluate_policy

    return evaluate_policy(env_id, lambda o, r: model.predict(o, deterministic=True)[0], episodes,
                           seed=seed, stream=7)


def train(env_id: str, algo: str, steps: int, every: int, seed: int, threads: int, eval_episodes: int) -> None:
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(threads)
    d = run_dir(env_id, algo, seed)
    cls = _algo_class(algo)
    env = make_env(env_id)
    done = checkpoints(d)
    if done:
        step, path = done[-1]
        model = cls.load(path, env=env, device="cpu")
        buf = d / "replay_buffer.pkl"
        if buf.exists():
            model.load_replay_buffer(buf)
        print(f"resuming {env_id} {algo} from step {step} ({path.name})", flush=True)
    else:
        kw = dict(SB3_KW[algo])
        if algo == "td3":
            from stable_baselines3.common.noise import NormalActionNoise

            n = env.action_space.shape[0]
            kw["action_noise"] = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
        model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kw)
        (d / "config.json").write_text(json.dumps({"env": env_id, "algo": algo, "seed": seed,
                                                   "kwargs": {k: str(v) for k, v in kw.items()}}, indent=2))
    start, start_step = time.time(), model.num_timesteps

    class Checkpoint(BaseCallback):
        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            if n % every == 0 or n >= steps:
                save(self.model, n)
            return True

    def save(m, n: int) -> None:
        final = d / f"step_{n:08d}.zip"
        if final.exists():
            return
        tmp = d / "tmp_checkpoint.zip"
        m.save(tmp)
        tmpb = d / "replay_buffer.tmp.pkl"
        m.save_replay_buffer(tmpb)
        tmpb.replace(d / "replay_buffer.pkl")
        train_wall = time.time() - start  # before the evaluation below
        rets = eval_sb3(m, env_id, eval_episodes, seed)
        tmp.replace(final)
        rec = {"step": n, "return_mean": float(np.mean(rets)), "return_std": float(np.std(rets)),
               "episodes": len(rets), "wall_s_this_run": round(train_wall, 1),
               "steps_per_s_this_run": round((n - start_step) / max(train_wall, 1e-9), 1)}
        with open(d / "progress.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)

    remaining = steps - model.num_timesteps
    if remaining > 0:
        model.learn(total_timesteps=remaining, reset_num_timesteps=False, callback=Checkpoint())
    save(model, model.num_timesteps)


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


def export(env_id: str, algo: str, seed: int, episodes: int = 10, expert_step: int | None = None) -> None:
    from .policy import OnnxPolicy, export_sb3
    from .rollout import evaluate_policy

    d = run_dir(env_id, algo, seed)
    cps = dict(checkpoints(d))
    recs = [r for r in progress(d) if r["step"] in cps]
    if not recs:
        raise SystemExit(f"no checkpoints in {d}: train first")
    if expert_step is None:
        expert_rec = recs[-1]
    else:  # when the final checkpoint is unstable (e.g. it falls over in some episodes)
        expert_rec = next((r for r in recs if r["step"] == expert_step), None)
        if expert_rec is None:  # before anything is measured or written
            raise SystemExit(f"no evaluated checkpoint at step {expert_step} in {d}")
    cls = _algo_class(algo)
    rand = measure_random(env_id, episodes, seed)
    save_reference(env_id, "random", rand)
    earlier = [r for r in recs if r["step"] < expert_rec["step"]] or [expert_rec]
    roles = {"expert": expert_rec, "medium": pick_medium(earlier, rand["mean"], expert_rec["return_mean"])}
    for role, rec in roles.items():
        model = cls.load(cps[rec["step"]], device="cpu")
        out = POLICY_DIR / f"{env_id}-{role}.onnx"
        export_sb3(model, out, {"env_id": env_id, "role": role, "train_step": rec["step"], "seed": seed})
        pol = OnnxPolicy(out)
        obs = np.stack([make_env(env_id).observation_space.sample() for _ in range(64)]).astype(np.float32)
        ref = model.predict(obs, deterministic=True)[0]
        err = float(np.abs(pol(obs) - ref).max())
        if err > 1e-4:
            raise SystemExit(f"ONNX export of {role} disagrees with SB3 by {err}")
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
    ap.add_argument("--export", action="store_true", help="pick expert/medium, export ONNX, measure references")
    ap.add_argument("--expert-step", type=int,
                    help="with --export: this checkpoint is the expert instead of the final one")
    args = ap.parse_args(argv)
    env_id = resolve(args.env)
    if args.export:
        export(env_id, args.algo, args.seed, expert_step=args.expert_step)
    else:
        print(f"checkpoints: {run_dir(env_id, args.algo, args.seed)}", flush=True)
        train(env_id, args.algo, args.steps, args.checkpoint_every, args.seed, args.threads, args.eval_episodes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
