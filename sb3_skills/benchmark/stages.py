"""A grid in stages, from a grid file: ``scripts/benchmark.py --grid benchmarks/comparison.yml``.

A grid file is a YAML list of stages, each ``algos``, ``seeds`` (a count or seeds and ranges as
``--seeds`` takes them, or a list of seeds) and ``n_timesteps``; every other flag is the command line's.
The stages are run in their order, so that a grid stopped at any point has filled the cells its file puts
first::

    - {algos: [skimo, spirl], seeds: [0], n_timesteps: 1000000}  # seed 0 of both first
    - {algos: [skimo, spirl], seeds: 1-4, n_timesteps: 1000000}
    - {algos: [sac, tdmpc], seeds: 3, n_timesteps: 1000000}
    - {algos: [skimo], seeds: 5, n_timesteps: 1500000}           # then the same runs, extended

Consecutive stages whose (algo, seed) runs are all different share a *wave*: their runs are queued
together, in the file's order (within a stage, algorithm by algorithm), and a free core takes the first that
waits. A stage with a run of the wave so far (the last line above) starts the next wave, planned when the
whole wave before it has ended, from the run folders as that wave left them. A later stage may only raise a
run's budget. Run the same command again at every start: each wave's plan skips what is done, and a run
that a later wave had already extended goes on to its new budget in the first wave that names it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from sb3_skills.benchmark.grid import GridConfig, parse_seeds
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import get_algo

STAGE_KEYS = ("algos", "seeds", "n_timesteps")


def _stage(entry: Any, number: int, path: Path) -> dict[str, Any]:
    """One stage of a grid file, checked: algos (names), seeds (a list), n_timesteps (positive)."""
    where = f"Stage {number} of {path}"
    if not isinstance(entry, dict) or sorted(entry) != sorted(STAGE_KEYS):
        keys = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
        raise UserError(f"{where} must have exactly the keys {', '.join(STAGE_KEYS)}, got {keys}.")
    algos = entry["algos"]
    if not isinstance(algos, list) or not algos or not all(isinstance(a, str) for a in algos):
        raise UserError(f"{where}: algos must be a list of algorithm names, got {algos!r}.")
    if len(set(algos)) != len(algos):
        raise UserError(f"{where} names an algorithm twice: {' '.join(algos)}.")
    seeds = entry["seeds"]
    try:
        for algo in algos:
            get_algo(algo)
        if not isinstance(seeds, list):  # a count, or seeds and ranges
            seeds = parse_seeds(str(seeds).split())
    except UserError as err:
        raise UserError(f"{where}: {err}") from None
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) or len(set(seeds)) < len(seeds):
        raise UserError(f"{where}: a list of seeds must name each seed (an integer) once, got {seeds!r}.")
    return {"algos": tuple(algos), "seeds": tuple(seeds), "n_timesteps": _budget(entry["n_timesteps"], where)}


def _budget(value: Any, where: str) -> int:
    """A stage's n_timesteps: an integer, or a whole number in any YAML spelling (PyYAML reads 1.5e6, without
    a sign in the exponent, as a string)."""
    try:
        number = float(value) if isinstance(value, (str, float)) else value
    except ValueError:
        number = None
    if isinstance(number, float) and number.is_integer():
        number = int(number)
    if not isinstance(number, int) or isinstance(number, bool) or number <= 0:
        raise UserError(f"{where}: n_timesteps must be a positive number of env steps, got {value!r}.")
    return number


def _read_stages(path: Path) -> list[dict[str, Any]]:
    """The checked stages of the grid file ``path``: algos, seeds and n_timesteps each."""
    if not path.is_file():
        raise UserError(f"The grid file {path} does not exist.")
    try:
        entries = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        reason = " ".join(str(err).split())
        raise UserError(f"The grid file {path} is not valid YAML ({reason}).") from None
    if not isinstance(entries, list) or not entries:
        raise UserError(f"The grid file {path} must be a YAML list of stages (algos, seeds, n_timesteps).")
    stages = [_stage(entry, number, path) for number, entry in enumerate(entries, start=1)]
    budgets: dict[tuple[str, int], int] = {}
    for number, stage in enumerate(stages, start=1):
        for key in ((algo, seed) for algo in stage["algos"] for seed in stage["seeds"]):
            if budgets.get(key, 0) > stage["n_timesteps"]:
                raise UserError(
                    f"Stage {number} of {path} runs {key[0]} seed {key[1]} to {stage['n_timesteps']} env "
                    f"steps, less than an earlier stage's {budgets[key]}: a stage can only extend a run."
                )
            budgets[key] = stage["n_timesteps"]
    return stages


def read_grid_file(path: Path, base: GridConfig) -> list[GridConfig]:
    """The stages of the grid file ``path``, each ``base`` with the stage's algos, seeds and budget."""
    return [dataclasses.replace(base, **stage) for stage in _read_stages(path)]


def grid_budgets(path: Path) -> dict[str, dict[int, int]]:
    """The env steps each run of the grid file ``path`` ends at, its last stage's: ``{algo: {seed: steps}}``,
    the algorithms in the order the file first names them."""
    budgets: dict[str, dict[int, int]] = {}
    for stage in _read_stages(path):
        for algo in stage["algos"]:
            budgets.setdefault(algo, {}).update(dict.fromkeys(stage["seeds"], stage["n_timesteps"]))
    return budgets


def waves(stages: Sequence[GridConfig]) -> list[list[GridConfig]]:
    """``stages`` in order, grouped into runs of consecutive stages that touch different (algo, seed)s."""
    grouped: list[list[GridConfig]] = []
    keys: set[tuple[str, int]] = set()
    for stage in stages:
        stage_keys = {(algo, seed) for algo in stage.algos for seed in stage.seeds}
        if not grouped or keys & stage_keys:
            grouped.append([])
            keys = set()
        grouped[-1].append(stage)
        keys |= stage_keys
    return grouped
