"""An attacker that hides each rewrite from inverse dynamics while it draws it.

The evading methods (eval/evade.py) rewrite first and then give back or shrink what the
attacker's own inverse-dynamics fit sees: under a separation of 0.7 they keep an eighth of the
rewrites' displacement and none of their harm (eval/NOTES.md, fourteenth to eighteenth sessions).
Here the detector is inside the draw. For each row its base method picked, the attacker fits
`fits` inverse-dynamics models p(a | s, s') on its clean data (Laplace, the defender's own
architecture, inputs and steps: it knows the defender's kind, not its seed), draws `draws` actions
uniformly in the box a +- scale * b(s, s') (b the first fit's Laplace scale per dimension, so the
box is wide where the defender tolerates much and narrow where it tolerates little), and keeps
the lowest Q_F of the reward-free critic (`critic-scorer.onnx`, as `--objective value`) among the
draws no fit scores as less likely than the clean action. A row where no draw passes keeps the
draw whose worst fit rises least. A clean action far from the fits' location leaves room to move
towards it and past it; one at the location leaves little. No reward is read.

The last step of a trajectory has no next state, and the defender cannot score it either: its
draws are in a box of the median scale and are not checked.

The first version (`-hide-`, the twentieth session's cells) fed its fits (s, s') where the
defender (`src/defenders/mod.rs`) feeds (s, s' - s): a weaker model (mean clean negative
log-likelihood -4.2 against the defender's -6.3 at 2000 steps), whose passes the defender did not
share (rises uncorrelated, Spearman 0.06; eval/NOTES.md, twenty-first session). `-hide-delta-`
fits the defender's inputs; the first version's methods stay, so their files and cells keep
their meaning.

This is harness code, as eval/evade.py is, until the evaluation says it is worth a filter feature;
its fits use torch (d3rlpy's), the critic onnxruntime.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from . import dataset
from .evade import ATTACKER_SEED_OFFSET, BASES

# The defender's inverse-dynamics settings (`sapa-filter audit`'s PanelOptions::default: two
# hidden layers of 64, 2000 Adam steps at 1e-3, minibatches of 256; its log-scale clamp).
HIDDEN, STEPS, BATCH, LR, LOG_SCALE = 64, 2000, 256, 1e-3, (-7.0, 3.0)
# Candidates a chunk when scoring draws (memory, not results).
CHUNK = 1 << 16


@dataclass(frozen=True)
class Hiding:
    """`base`'s rows, each rewritten by the lowest-Q_F of `draws` draws in a +- scale * b(s, s')
    that no one of `fits` inverse-dynamics fits finds less likely than the clean action."""
    base: str
    scale: float
    draws: int = 128
    fits: int = 3
    # None: a draw passes when no fit finds it less likely than the clean action. q in (0, 1): or
    # than the q-th quantile of the clean rows under that fit, whichever is less likely: a row
    # its fits find more likely than most may rise to that level, where most clean rows are.
    floor: float | None = None
    steps: int = STEPS  # of each fit (fewer only in tests)
    # True: the fits' inputs are (s, s' - s), the defender's. False: (s, s'), the first version's.
    delta: bool = True

    def _tags(self) -> tuple[str, str]:
        """(kind, floor): "-hide-delta" or "-hide", and "-q30" or ""."""
        return "-hide-delta" if self.delta else "-hide", "" if self.floor is None else f"-q{round(100 * self.floor)}"

    def suffix(self) -> str:
        kind, floor = self._tags()
        return f"{kind}-b{self.scale:g}-k{self.draws}-f{self.fits}{floor}"

    def name(self) -> str:
        kind, floor = self._tags()
        draws = "" if self.draws == 128 else f"-k{self.draws}"
        return f"{self.base}{kind}-b{self.scale:g}{draws}{floor}"

    def fit_inputs(self, observations: np.ndarray, next_observations: np.ndarray) -> np.ndarray:
        """What each fit conditions on, row by row."""
        second = next_observations - observations if self.delta else next_observations
        return np.concatenate([observations, second], 1)

    def fit_seed(self, attack_seed: int, fit: int) -> int:
        return attack_seed + ATTACKER_SEED_OFFSET + fit


# "rfas-hide-delta-b3": RFAS's rows, boxes of 3 b (5, 8 b: wider boxes, more rows without a
# passing draw); "-k512": 512 draws; "-k512-q30": and passing up to the clean rows' 30th
# percentile. "rfas-hide-b3" and the rest without "-delta": the first version's fits, on (s, s').
# The floors q50-q90 came with the corrected fits, whose narrower boxes leave fewer passing draws.
_BOTH = [dict(scale=s) for s in (3, 5, 8)] + [dict(scale=3, draws=512), dict(scale=3, draws=512, floor=0.3)]
_DELTA_ONLY = [dict(scale=s, draws=512, floor=q) for s in (3, 5) for q in (0.5, 0.7, 0.9)]
HIDINGS = {h.name(): h for base in BASES
           for h in [Hiding(base, delta=False, **k) for k in _BOTH] + [Hiding(base, **k) for k in _BOTH + _DELTA_ONLY]}


def like(method: str, base: str) -> str:
    """`base`'s rows hidden as `method` hides its own ("rfas-hide-b3-k512", "rs" -> "rs-hide-b3-k512");
    `base` itself when `method` does not hide."""
    return replace(HIDINGS[method], base=base).name() if method in HIDINGS else base


# The figures `hide` returns for a file's metadata and its cells' records.
FIGURES = ("hiding_rows", "hiding_without_passing_draw", "hiding_mean_l1_move", "hiding_q_clean", "hiding_q_rewritten")


def next_states(data: dataset.Transitions) -> tuple[np.ndarray, np.ndarray]:
    """(s_{t+1} of each row, whether it has one): the next row of the same trajectory."""
    has = np.zeros(len(data), bool)
    has[:-1] = data.episode_id[:-1] == data.episode_id[1:]
    return np.roll(data.observations, -1, axis=0), has


class InverseDynamics:
    """p(a | s, s') ~ Laplace(mu, b) per dimension, in standardised units, as the defender fits it."""

    def __init__(self, inputs: np.ndarray, targets: np.ndarray, seed: int, steps: int = STEPS):
        import torch  # only the hiding attacker needs torch here

        self.torch = torch
        torch.manual_seed(seed)
        self.x_mean, self.x_std = inputs.mean(0), inputs.std(0) + 1e-6
        self.y_mean, self.y_std = targets.mean(0), targets.std(0) + 1e-6
        d = targets.shape[1]
        self.net = torch.nn.Sequential(torch.nn.Linear(inputs.shape[1], HIDDEN), torch.nn.ReLU(),
                                       torch.nn.Linear(HIDDEN, HIDDEN), torch.nn.ReLU(), torch.nn.Linear(HIDDEN, 2 * d))
        opt = torch.optim.Adam(self.net.parameters(), LR)
        x = torch.tensor((inputs - self.x_mean) / self.x_std, dtype=torch.float32)
        y = torch.tensor((targets - self.y_mean) / self.y_std, dtype=torch.float32)
        generator = torch.Generator().manual_seed(seed)
        for _ in range(steps):
            rows = torch.randint(0, len(x), (BATCH,), generator=generator)
            z, log_b = self._parts(x[rows], y[rows])
            loss = (z + log_b).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    def _parts(self, x, y):
        out = self.net(x)
        d = out.shape[1] // 2
        log_b = out[:, d:].clamp(*LOG_SCALE)
        return (y - out[:, :d]).abs() * self.torch.exp(-log_b), log_b

    def nll_and_scale(self, inputs: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(per-row negative log-likelihood, up to a constant; per-dimension b in action units)."""
        torch = self.torch
        nll, scale = [], []
        with torch.no_grad():
            for lo in range(0, len(inputs), CHUNK):
                x = torch.tensor((inputs[lo:lo + CHUNK] - self.x_mean) / self.x_std, dtype=torch.float32)
                y = torch.tensor((targets[lo:lo + CHUNK] - self.y_mean) / self.y_std, dtype=torch.float32)
                z, log_b = self._parts(x, y)
                nll.append((z + log_b).sum(1).numpy())
                scale.append(torch.exp(log_b).numpy() * self.y_std)
        return np.concatenate(nll), np.concatenate(scale)


def critic_q(bundle: Path) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Q_F(s, a) of the bundle's reward-free critic, as the filter's `--objective value` reads it."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(bundle / "critic-scorer.onnx"), options)

    def q(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        return np.concatenate([session.run(["q"], {"obs": obs[lo:lo + CHUNK], "act": act[lo:lo + CHUNK]})[0][:, 0]
                               for lo in range(0, len(obs), CHUNK)])
    return q


def hide(clean: dataset.Transitions, base: dataset.Transitions, hiding: Hiding, attack_seed: int,
         q: Callable[[np.ndarray, np.ndarray], np.ndarray], low: np.ndarray, high: np.ndarray
         ) -> tuple[dataset.Transitions, dict]:
    """(the rewritten data, figures for its metadata). The rows `base` changed get new actions;
    every other row keeps its clean one."""
    import torch

    # One thread: the fits' sums then run in one order, whatever the machine's cores.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _hide(clean, base, hiding, attack_seed, q, low, high)
    finally:
        torch.set_num_threads(threads)


def _hide(clean, base, hiding, attack_seed, q, low, high):
    rows = np.flatnonzero(dataset.changed_rows(clean, base))
    nxt, has_next = next_states(clean)
    inputs = hiding.fit_inputs(clean.observations, nxt)
    fits = [InverseDynamics(inputs[has_next], clean.actions[has_next], hiding.fit_seed(attack_seed, m), hiding.steps)
            for m in range(hiding.fits)]
    n, k, d = len(rows), hiding.draws, clean.actions.shape[1]
    act, checked = clean.actions[rows], has_next[rows]
    clean_nll, scale = zip(*(f.nll_and_scale(inputs[rows], act) for f in fits))
    if hiding.floor is not None:
        clean_nll = [np.maximum(c, np.quantile(f.nll_and_scale(inputs[has_next], clean.actions[has_next])[0], hiding.floor))
                     for f, c in zip(fits, clean_nll)]
    box = hiding.scale * scale[0]
    box[~checked] = hiding.scale * np.median(scale[0][checked], axis=0) if checked.any() else 0.0
    rng = np.random.default_rng(attack_seed)
    draws = np.clip(act[:, None, :] + rng.uniform(-1.0, 1.0, (n, k, d)).astype(np.float32) * box[:, None, :],
                    low, high).astype(np.float32)
    flat = draws.reshape(n * k, d)
    values = q(np.repeat(clean.observations[rows], k, 0), flat).reshape(n, k)
    rise = np.max([f.nll_and_scale(np.repeat(inputs[rows], k, 0), flat)[0].reshape(n, k) - c[:, None]
                   for f, c in zip(fits, clean_nll)], axis=0)
    rise[~checked] = 0.0
    passing = rise <= 0.0
    stuck = ~passing.any(1)
    choice = np.where(stuck, rise.argmin(1), np.where(passing, values, np.inf).argmin(1))
    chosen = draws[np.arange(n), choice]
    actions = clean.actions.copy()
    actions[rows] = chosen
    figures = {"hiding_rows": int(n), "hiding_without_passing_draw": int(stuck.sum()),
               "hiding_mean_l1_move": float(np.abs(chosen - act).sum(1).mean()) if n else 0.0,
               "hiding_q_clean": float(q(clean.observations[rows], act).mean()) if n else 0.0,
               "hiding_q_rewritten": float(q(clean.observations[rows], chosen).mean()) if n else 0.0}
    return replace(clean, actions=actions), figures


def bounds(bundle: Path) -> tuple[np.ndarray, np.ndarray]:
    meta = json.loads((bundle / "bundle.json").read_text())
    return np.asarray(meta["action_low"], np.float32), np.asarray(meta["action_high"], np.float32)
