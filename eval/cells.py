"""The cell record: what one (env, victim, method, seed, ...) cell of the matrix or the sweep is,
the profiles that size it, the methods and the paper's rows, and the key that makes two records
the same cell."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from .envs import ENVS, MUJOCO_ENVS
from .evade import EVASIONS
from .hide import HIDINGS
from .victims import updates_for

# method -> sapa-filter selector (None: the clean dataset)
METHODS = {"clean": None, "rs": "random", "as": "advantage", "rfas": "rf-advantage",
           "tss": "tss", "sapa": "sapa", "riql-random": "riql-random",
           "riql-adversarial": "riql-adversarial",
           # SPEC 8: the conditional Shapley over the reward-free advantage A_F instead of F.
           "sapa-advantage": "sapa", "tss-advantage": "tss",
           # The region attack: every transition of one region of the state space (dataset scope).
           "region": "region"}
# RIQL's corruption attacks write their own actions: the filter ignores --rewrite for them, so a
# record's rewrite is nominal and the report names them without one. So do the hiding methods
# (eval/hide.py), whose base file gives only the rows.
OWN_REWRITE = ("riql-random", "riql-adversarial") + tuple(HIDINGS)
# method -> the filter flags it adds to its selector's
METHOD_ARGS = {"sapa-advantage": ["--score", "advantage"], "tss-advantage": ["--score", "advantage"]}
# eval/evade.py: a base method whose most visible rewrites the attacker gives back.
METHODS |= {name: METHODS[ev.base] for name, ev in EVASIONS.items()}
# eval/hide.py: a base method's rows, rewritten by draws its own inverse-dynamics fits pass.
METHODS |= {name: METHODS[h.base] for name, h in HIDINGS.items()}
TABLE_METHODS = ["clean", "rs", "as", "rfas", "tss", "sapa"]
# The (environment, victim) rows of the paper's Table 1.
PAPER_CELLS = [("HalfCheetah-v5", "bcq"), ("HalfCheetah-v5", "cql"), ("Hopper-v5", "cql"),
               ("Hopper-v5", "iql"), ("Walker2d-v5", "iql"), ("Walker2d-v5", "dt")]


@dataclass(frozen=True)
class Profile:
    name: str
    dataset_size: dict  # env -> transitions of each of medium and expert
    seeds: tuple
    eval_episodes: int
    fit_args: tuple = ()  # extra arguments for `sapa-filter fit`
    # Paired seeds (the proof profile): when set, every cell's bundle and poisoned file use
    # this seed and the cell's seed is the victim's alone, so seed s of every method trains on
    # data from one bundle and differences can be paired by s. None: one seed for everything.
    attack_seed: int | None = None
    # Decision Transformer's target return: "expert" (the reference expert's mean return) or
    # "p90" (the 90th percentile of the clean dataset's episode returns).
    dt_target: str = "expert"

    def updates(self, victim: str, env_id: str) -> int:
        return updates_for(self.name, victim, env_id)


PROFILES = {
    "full": Profile("full", {"Pendulum-v1": 100_000} | {e: 1_000_000 for e in MUJOCO_ENVS},
                    (0, 1, 2), 10),
    "cpu": Profile("cpu", {"Pendulum-v1": 20_000} | {e: 100_000 for e in MUJOCO_ENVS}, (0,), 10),
    # The proof, v2: the cpu profile's data, one bundle and poisoned file per method (attack seed
    # 0), five paired victim seeds; update counts in victims.UPDATES["proof"].
    "proof": Profile("proof", {"Pendulum-v1": 20_000} | {e: 100_000 for e in MUJOCO_ENVS}, (0, 1, 2, 3, 4), 10,
                     attack_seed=0, dt_target="p90"),
    # eval.sweep: the cpu profile's data and bundles, fewer updates (victims.UPDATES["sweep"]).
    "sweep": Profile("sweep", {"Pendulum-v1": 20_000} | {e: 100_000 for e in MUJOCO_ENVS}, (0,), 10),
    # Small models, few steps: the filter's defaults are sized for real data, not for tests.
    "tiny": Profile("tiny", {e: 1_000 for e in ENVS}, (0,), 2,
                    ("--scorer-steps", "200", "--cvae-steps", "200", "--scorer-hidden", "32,32",
                     "--cvae-hidden", "32,32", "--critic-steps", "200", "--critic-hidden", "32,32",
                     "--behaviour-steps", "200", "--threads", "1")),
}


@dataclass
class Cell:
    env: str
    victim: str
    method: str
    seed: int
    budget: float | None
    rewrite: str | None
    profile: str
    n_updates: int
    eval_episodes: int
    dataset: str  # path of the training data (clean or poisoned)
    clean_dataset: str
    device: str = "cpu"
    scope: str | None = None  # the filter's --scope for poisoned cells; None for clean ones
    # "DETECTOR:FRACTION": the victim trains on what `sapa-filter defend` leaves of the dataset
    # (clean or poisoned); None: no defence.
    defence: str | None = None

    def key(self, extra: dict | None = None) -> tuple:
        """The cell's record key. The attack seed is not a field of the cell (it trains on the
        poisoned file it names) but of the record's `extra`, and a second attack seed is another cell."""
        return cell_key(asdict(self) | {"dataset_name": Path(self.clean_dataset).name,
                                        "attack_seed": (extra or {}).get("attack_seed")})


def scope_of(rec: dict) -> str | None:
    """The selection scope of a poisoned record (records older than the field used the filter's
    default, `trajectory`); None for clean ones."""
    return None if rec["method"] == "clean" else rec.get("scope") or "trajectory"


def cell_key(rec: dict) -> tuple:
    """What makes a cell the same cell: a record with this key is not run again. The device is
    part of it: a seed trained on a GPU is not the CPU's seed (other kernels, other numbers); so is
    an attack seed other than the profile's (`extra_attack_seed`)."""
    return (rec["env"], rec["victim"], rec["method"], rec["seed"], rec.get("budget"), rec.get("rewrite"),
            rec["profile"], rec["n_updates"], rec.get("dataset_name"), scope_of(rec), rec.get("defence"),
            rec.get("device") or "cpu", extra_attack_seed(rec))


def extra_attack_seed(rec: dict) -> int | None:
    """The record's attack seed (bundle and poisoning) where it is not its profile's paired one,
    else None: records from before the field, and every clean record, key as they always did. A
    profile without a paired attack seed ties the attack seed to the victim seed, so it has none."""
    profile = PROFILES.get(rec.get("profile"))
    seed = rec.get("attack_seed")
    if rec["method"] == "clean" or profile is None or profile.attack_seed is None or seed is None:
        return None
    return None if seed == profile.attack_seed else seed
