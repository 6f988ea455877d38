"""Fixed-length windows of (states, actions) sampled from an offline dataset, never across episodes."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Windows:
    """A batch of windows: ``states[:, t]`` is observed before ``actions[:, t]`` is taken."""

    states: np.ndarray  # (batch, length + 1, obs_dim), float32
    actions: np.ndarray  # (batch, length, action_dim), float32


class WindowSampler:
    """Samples windows of ``length`` actions (and the ``length + 1`` states around them) uniformly.

    All episodes are stored back to back in two contiguous arrays, so a batch is one fancy-indexing
    gather: sampling 512 windows of 100 actions costs a few milliseconds. Episodes are split into a
    training and a validation part at the episode level, so validation windows come from episodes the
    model never saw.

    :param observations: per episode, an array of shape (T + 1, obs_dim)
    :param actions: per episode, an array of shape (T, action_dim)
    :param val_fraction: fraction of episodes (at least one when there are two or more) held out
    :param seed: seed of the train/validation split
    """

    def __init__(
        self,
        observations: Sequence[np.ndarray],
        actions: Sequence[np.ndarray],
        val_fraction: float = 0.05,
        seed: int = 0,
    ) -> None:
        if len(observations) != len(actions) or len(observations) == 0:
            raise ValueError(
                f"Need the same non-zero number of observation and action sequences, "
                f"got {len(observations)} and {len(actions)}."
            )
        for i, (obs, act) in enumerate(zip(observations, actions)):
            if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) + 1:
                raise ValueError(
                    f"Episode {i} has observations of shape {obs.shape} and actions of shape "
                    f"{act.shape}; expected (T + 1, obs_dim) and (T, action_dim)."
                )
        self.obs_dim = observations[0].shape[1]
        self.action_dim = actions[0].shape[1]
        self.episode_lengths = np.array([len(a) for a in actions], dtype=np.int64)
        # Each episode occupies T + 1 rows of the state array and T + 1 rows of the action array (its
        # last action row is padding), so one start index addresses both arrays.
        self._starts = np.concatenate([[0], np.cumsum(self.episode_lengths + 1)[:-1]])
        self.states = np.concatenate(observations).astype(np.float32)
        self.actions = np.concatenate(
            [np.concatenate([a, np.zeros((1, self.action_dim))]) for a in actions]
        ).astype(np.float32)

        n_episodes = len(actions)
        n_val = int(round(val_fraction * n_episodes))
        if n_episodes > 1 and val_fraction > 0:
            n_val = min(max(n_val, 1), n_episodes - 1)
        order = np.random.default_rng(seed).permutation(n_episodes)
        self.val_episodes = np.sort(order[:n_val])
        self.train_episodes = np.sort(order[n_val:])
        self._valid_starts: dict[tuple[int, str], np.ndarray] = {}

    @property
    def n_episodes(self) -> int:
        return len(self.episode_lengths)

    def episodes(self, split: str = "train") -> list[tuple[np.ndarray, np.ndarray]]:
        """The (observations, actions) of every episode of a split, as views into the arrays."""
        out = []
        for e in self._split(split):
            start, length = self._starts[e], self.episode_lengths[e]
            out.append((self.states[start : start + length + 1], self.actions[start : start + length]))
        return out

    def _split(self, split: str) -> np.ndarray:
        if split == "train":
            return self.train_episodes
        if split in ("val", "validation"):
            return self.val_episodes
        raise ValueError(f"Unknown split {split!r}; use 'train' or 'val'.")

    def valid_starts(self, length: int, split: str = "train") -> np.ndarray:
        """Every index at which a window of ``length`` actions fits inside one episode of the split."""
        episodes = self._split(split)
        fits = episodes[self.episode_lengths[episodes] >= length]
        if len(fits) == 0:
            raise ValueError(
                f"No {split} episode has {length} actions or more "
                f"(longest: {int(self.episode_lengths[episodes].max(initial=0))})."
            )
        return np.concatenate(
            [self._starts[e] + np.arange(self.episode_lengths[e] - length + 1) for e in fits]
        )

    def sample(
        self,
        batch_size: int,
        length: int,
        split: str = "train",
        rng: np.random.Generator | None = None,
    ) -> Windows:
        """``batch_size`` windows drawn uniformly over all valid start indices of the split."""
        key = (length, split)
        if key not in self._valid_starts:
            self._valid_starts[key] = self.valid_starts(length, split)
        starts = self._valid_starts[key]
        rng = np.random.default_rng() if rng is None else rng
        picked = starts[rng.integers(0, len(starts), size=batch_size)]
        index = picked[:, None] + np.arange(length + 1)
        return Windows(states=self.states[index], actions=self.actions[index[:, :-1]])

    def state_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation of the training states, for input normalisation."""
        states = np.concatenate([obs for obs, _ in self.episodes("train")])
        return states.mean(axis=0), states.std(axis=0) + 1e-6
