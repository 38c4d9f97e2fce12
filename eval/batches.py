"""Mini-batches for d3rlpy's Q-learning victims, drawn with one vectorised index instead of a
Python loop over the batch.

Why by hand: d3rlpy 2.8's `ReplayBuffer.sample_transition_batch` calls `sample_transition()`
once per row (a `np.random.randint`, a `BasicTransitionPicker` call and a `Transition` object
each) and then stacks the rows, about 4 ms of a 256-row batch on this machine's cores: a quarter
of a TD3+BC update on Walker2d. d3rlpy has no vectorised sampler. This one lays the buffer's
transitions out once as flat arrays and gathers a batch by fancy indexing.

It changes no number. `np.random.randint(n, size=B)` draws the same integers from the global
stream as B calls of `np.random.randint(n)` (legacy RandomState; checked by
tests/test_batches.py), every row is what `BasicTransitionPicker` builds (zero next observation
and next action at a terminal step), and the arrays are float32 as `from_transitions` casts them,
so a victim trains to the same bits. Victims that need returns-to-go (Cal-QL) or trajectories
(Decision Transformer) keep d3rlpy's own sampler.
"""

from __future__ import annotations

import types

import numpy as np


class TransitionTable:
    """The buffer's transitions as flat arrays, in the buffer's own index order."""

    def __init__(self, dataset):
        observations, actions, rewards = [], [], []
        next_observations, next_actions, terminals = [], [], []
        for i in range(dataset.transition_count):
            episode, j = dataset.buffer[i]
            observations.append(episode.observations[j])
            actions.append(episode.actions[j])
            rewards.append(episode.rewards[j])
            terminal = episode.terminated and j == episode.size() - 1
            if terminal:
                next_observations.append(np.zeros_like(episode.observations[j]))
                next_actions.append(np.zeros_like(episode.actions[j]))
            else:
                next_observations.append(episode.observations[j + 1])
                next_actions.append(episode.actions[j + 1])
            terminals.append(float(terminal))
        as32 = lambda rows: np.ascontiguousarray(np.stack(rows, axis=0), dtype=np.float32)  # noqa: E731
        self.observations = as32(observations)
        self.actions = as32(actions)
        self.rewards = as32(rewards)
        self.next_observations = as32(next_observations)
        self.next_actions = as32(next_actions)
        self.terminals = np.asarray(terminals, dtype=np.float32).reshape(-1, 1)
        self.size = dataset.transition_count

    def batch(self, batch_size: int):
        from d3rlpy.dataset import TransitionMiniBatch

        index = np.random.randint(self.size, size=batch_size)
        return TransitionMiniBatch(
            observations=self.observations[index], actions=self.actions[index],
            rewards=self.rewards[index], next_observations=self.next_observations[index],
            next_actions=self.next_actions[index], terminals=self.terminals[index],
            intervals=np.ones((batch_size, 1), dtype=np.float32), transitions=[])


def vectorise_sampling(dataset, algo) -> bool:
    """Give `dataset` (a d3rlpy ReplayBuffer of vector observations) the vectorised sampler,
    unless `algo` needs what it does not build. Returns whether it did."""
    from d3rlpy.dataset import BasicTransitionPicker

    if getattr(algo, "need_returns_to_go", False):
        return False
    if type(dataset.transition_picker) is not BasicTransitionPicker:
        return False  # another picker builds other rows
    if not isinstance(dataset.episodes[0].observations, np.ndarray):
        return False  # tuple observations: d3rlpy's picker handles them
    table = TransitionTable(dataset)
    dataset.sample_transition_batch = types.MethodType(lambda _self, batch_size: table.batch(batch_size), dataset)
    return True
