"""rliable's estimates, seeded: the IQM with its stratified-bootstrap interval, and the probability of
improvement (Agarwal et al., 2021, "Deep RL at the Edge of the Statistical Precipice")."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator

import numpy as np

BOOTSTRAP_SEED = 0


def interquartile_mean(scores: np.ndarray) -> np.ndarray:
    """The IQM over all runs and tasks, shape (1,): rliable's ``aggregate_iqm`` (scipy's 25 % ``trim_mean``)
    in the same numpy steps, the same float for float64 scores without NaN (what the aggregate passes; a NaN
    would be trimmed here, not returned): the bootstrap calls it once per resample, and scipy's argument
    handling made each call about 12 times slower."""
    flat = np.asarray(scores, dtype=float).ravel()  # np.partition copies it; no copy before that
    cut = int(0.25 * flat.size)
    kept = np.partition(flat, (cut, flat.size - cut - 1))[cut : flat.size - cut]
    return np.array([kept.mean()])


def improvement_probability(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """P(X > Y) + P(X = Y) / 2 of a random run of X against one of Y, averaged over tasks: rliable's
    ``probability_of_improvement`` (the Mann-Whitney U over n_x n_y, the same float on scores without NaN)
    counted over all pairs, which with a handful of seeds are few: 35 times faster than ``mannwhitneyu``."""
    greater = scores_x[:, None, :] > scores_y[None, :, :]
    equal = scores_x[:, None, :] == scores_y[None, :, :]
    per_task = (greater.sum(axis=(0, 1)) + 0.5 * equal.sum(axis=(0, 1))) / (len(scores_x) * len(scores_y))
    return float(np.mean(per_task))


@contextlib.contextmanager
def _seeded_numpy(seed: int) -> Iterator[np.random.RandomState]:
    """A RandomState for rliable, with numpy's global generator seeded too and restored afterwards: rliable's
    stratified bootstrap draws its indices with ``np.random.choice``, not from the state it is given."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # arch deprecates RandomState arguments, which is what rliable 1.2 passes
            warnings.simplefilter("ignore", FutureWarning)
            yield np.random.RandomState(seed)
    finally:
        np.random.set_state(saved)


def iqm_intervals(
    scores: dict[str, np.ndarray], reps: int = 10_000, seed: int = BOOTSTRAP_SEED
) -> dict[str, tuple[float, float, float]]:
    """IQM and its 95 % stratified-bootstrap interval (iqm, low, high) for each score matrix (n_runs, n_tasks)
    with at least one run."""
    from rliable import library  # imported here: it pulls in arch and scipy, slow for other callers

    present = {key: value for key, value in scores.items() if len(value) > 0}
    if not present:
        return {}
    with _seeded_numpy(seed) as state:
        points, intervals = library.get_interval_estimates(
            present, interquartile_mean, reps=reps, random_state=state
        )
    estimates = {}
    for key in present:
        low, high = np.ravel(intervals[key])
        estimates[key] = (float(np.ravel(points[key])[0]), float(low), float(high))
    return estimates


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, reps: int = 10_000, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float, float]:
    """P(X > Y) of a random run of X against one of Y (ties count half), with its 95 % interval from an
    independent stratified bootstrap of both (so the seed counts may differ)."""
    from rliable import library

    with _seeded_numpy(seed) as state:
        points, intervals = library.get_interval_estimates(
            {"x,y": [x, y]}, improvement_probability, reps=reps, random_state=state
        )
    low, high = np.ravel(intervals["x,y"])
    return float(np.ravel(points["x,y"])[0]), float(low), float(high)
