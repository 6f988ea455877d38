"""Success rate over seeds: interquartile means with stratified-bootstrap intervals (rliable), per budget, on
two protocols: the deterministic evaluations, and the training episodes as the SkiMo paper plots them
(:mod:`sb3_skills.benchmark.training_episodes`), for the runs recorded with them.

The statistics follow Agarwal et al. (2021), "Deep RL at the Edge of the Statistical Precipice", through
their library rliable: the interquartile mean (IQM, the mean of the middle 50 % of runs) is robust to an
outlier seed yet uses more runs than the median, and the 95 % stratified-bootstrap interval says how much
it would move with other seeds. With 1 to 3 seeds the IQM is taken over the runs there are (rliable's
trimmed mean keeps them all) and ``n_seeds`` says how few they were.

A run's success rate at a budget is its evaluation at the budget or the last one before it. One due at the
budget runs at the first decision boundary at or after it (a skill later at most), or, abandoned by a stop,
on the resumed run's checkpoint (a rollout later at most), so one within :data:`BUDGET_SLACK` env steps past
the budget counts as at it. A run whose evaluations never reach the budget does not count for it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_skills.benchmark import training_episodes
from sb3_skills.benchmark.machine import machine_description
from sb3_skills.benchmark.records import (
    configuration_differences,
    env_steps_reached,
    load_records,
    progress,
    record_of_run,
    supersedes,
    update_record,
)
from sb3_skills.benchmark.statistics import BOOTSTRAP_SEED, iqm_intervals, probability_of_improvement
from sb3_skills.benchmark.training_episodes import TrainingEpisodes
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import ALGOS, BUDGETS
from sb3_skills.experiment.run_folder import best_run, runs_by_key, scan_runs

# Env steps past a budget at which an evaluation still counts as at it (module docstring): one rollout of
# SkiMo and TD-MPC (train_every, with one env), far from the next evaluation's
BUDGET_SLACK = 500
# (x, y) pairs whose P(x > y) the aggregate reports: SkiMo against SPiRL (the paper's claim), SkiMo against
# SkiMo with its authors' settings (the evidence for skimo.yml's deviations), SkiMo with log pi in its score
# against SkiMo, and the longer-pretrained skills against the same planner on the shipped ones
IMPROVEMENT_PAIRS = (
    ("skimo", "spirl"),
    ("skimo", "skimo_authors"),
    ("skimo_log_pi", "skimo"),
    ("skimo_long", "skimo_log_pi"),
)


def table_budgets(grid: Mapping[str, Mapping[int, int]]) -> list[int]:
    """:data:`BUDGETS` and every budget a run of ``grid`` (:func:`~sb3_skills.benchmark.stages.grid_budgets`)
    ends at, so that an algorithm the grid runs to a budget of its own (TD-MPC's 0.2M) has a column."""
    return sorted(set(BUDGETS).union(*(by_seed.values() for by_seed in grid.values())))


def p_improvement_key(x: str, y: str, training_episodes: bool = False) -> str:
    return f"p_improvement_{x}_vs_{y}" + ("_training_episodes" if training_episodes else "")


# the keys of maze_success.json that are no algorithm
RESERVED_KEYS = (
    *(p_improvement_key(x, y, training_episodes=t) for x, y in IMPROVEMENT_PAIRS for t in (False, True)),
    "protocol",
)


@dataclass(frozen=True)
class RunCurve:
    """One run's evaluations: env steps (n,) and success rate (n,), with where they came from (the run folder,
    or the record file of a run folder that is gone), and its training episodes where they were recorded."""

    algo: str
    seed: int
    folder: Path
    env_steps: np.ndarray
    success_rate: np.ndarray
    eval_episodes: int
    eval_freq: int | None
    wall_clock_s: float | None
    machine: str | None = None
    training: TrainingEpisodes | None = None

    @property
    def env_steps_run(self) -> int:
        """How far the run went: its last evaluation, or its last training episode's end if later."""
        trained = self.training.env_steps if self.training is not None else self.env_steps
        return int(max(self.env_steps.max(initial=0), trained.max(initial=0)))


def curve_of_record(record: dict[str, Any], where: Path) -> RunCurve:
    """The curve of a run record (:mod:`sb3_skills.benchmark.records`)."""
    evaluations = record["evaluations"]
    successes = [[c == "1" for c in row] for row in evaluations["successes"]]
    return RunCurve(
        algo=record["algo"],
        seed=int(record["seed"]),
        folder=where,
        env_steps=np.asarray(evaluations["env_steps"], dtype=np.int64),
        success_rate=np.array([np.mean(row) if row else 0.0 for row in successes], dtype=np.float64),
        eval_episodes=len(successes[0]) if successes else 0,
        eval_freq=record["args"].get("eval_freq"),
        wall_clock_s=record.get("wall_clock_s"),
        machine=record.get("machine"),
        training=TrainingEpisodes.of_record(record),
    )


def _gather(
    grid_folder: Path, env_id: str | None, records: Path | None
) -> tuple[list[RunCurve], list[dict[str, Any]], list[str]]:
    """The curve standing for every (algo, seed), the run folders' records to write, and warnings.

    Of an (algo, seed)'s run folders, the one the grid would continue
    (:func:`~sb3_skills.benchmark.grid.best_run`) counts, and a warning names the others. Its record replaces
    the committed one when it got at least as far; a committed record that got further stands (the run
    started again in a fresh log folder, say). Where the two differ in configuration, that is an error:
    their curves do not belong to one grid.
    """
    notes: list[str] = []
    live: dict[tuple[str, int], dict[str, Any]] = {}
    for (algo, seed), runs in sorted(runs_by_key(scan_runs(grid_folder, env_id)).items()):
        with_evals = [run for run in runs if (run.path / "evaluations.npz").is_file()]
        run = best_run(with_evals)
        if run is None:
            continue
        if len(with_evals) > 1:
            others = ", ".join(str(r.path) for r in with_evals if r is not run)
            notes.append(f"{algo} seed {seed}: using {run.path}, not {others}")
        record = record_of_run(run)
        if record is not None:
            live[algo, seed] = record
    committed = load_records(records, env_id) if records is not None else {}
    chosen: dict[tuple[str, int], tuple[Path, dict[str, Any]]] = {}
    to_write = []
    for key in sorted(set(live) | set(committed)):
        algo, seed = key
        path, old = committed.get(key, (None, None))
        if key in live and old is not None and not supersedes(live[key], old, path):
            source, reached = live[key]["source"], env_steps_reached(live[key])
            if progress(old) > progress(live[key]):
                why = f"got further than {source} ({reached})"
            elif old["finished"] and not live[key]["finished"]:
                why = f"is of a finished run, and {source} has not finished"
            else:
                why = f"has the training episodes that {source} lacks"
            notes.append(
                f"{algo} seed {seed}: the record {path} ({env_steps_reached(old)} env steps) {why}; using it"
            )
            chosen[key] = committed[key]
        elif key in live:
            chosen[key] = (Path(live[key]["source"]), live[key])
            to_write.append(live[key])
        else:
            chosen[key] = committed[key]
    _check_one_configuration_per_algo(chosen)
    curves = [curve_of_record(record, where) for where, record in chosen.values()]
    return curves, to_write, notes


def _check_one_configuration_per_algo(chosen: dict[tuple[str, int], tuple[Path, dict[str, Any]]]) -> None:
    """An algorithm's seeds must share one configuration: one row of the table is one configuration."""
    first: dict[str, tuple[Path, dict[str, Any]]] = {}
    for (algo, _), (where, record) in chosen.items():
        if algo not in first:
            first[algo] = (where, record)
            continue
        differences = configuration_differences(record, first[algo][1])
        if differences:
            raise UserError(
                f"{where} and {first[algo][0]} are {algo} runs of different configurations "
                f"({', '.join(differences)}); aggregate them apart (--algos, --records, -f)."
            )


def load_run_curves(
    grid_folder: str | Path, env_id: str | None = None, records: Path | None = None
) -> tuple[list[RunCurve], list[str]]:
    """The curve of every run under ``grid_folder`` with evaluations and of every record under ``records``
    (when given), one per (algo, seed) (see :func:`_gather`), and warnings. Writes nothing."""
    curves, _, notes = _gather(Path(grid_folder), env_id, records)
    return curves, notes


def success_at(curve: RunCurve, budget: int, slack: int = BUDGET_SLACK) -> float | None:
    """The run's success rate at ``budget`` env steps (module docstring); None if it has not got there."""
    if len(curve.env_steps) == 0 or curve.env_steps.max() < budget:
        return None
    at_or_before = np.flatnonzero(curve.env_steps <= budget + slack)
    if len(at_or_before) == 0:
        return None
    return float(curve.success_rate[at_or_before[-1]])


def training_success_at(curve: RunCurve, budget: int) -> float | None:
    """The run's training-episode success at ``budget`` (:mod:`~sb3_skills.benchmark.training_episodes`);
    None if it has not got there or has no training episodes recorded."""
    if curve.training is None or len(curve.env_steps) == 0 or curve.env_steps.max() < budget:
        return None
    return curve.training.success_before(budget)


Score = Callable[[RunCurve, int], float | None]  # a run's success at a budget, or None


def scores_at(
    curves: Sequence[RunCurve], algo: str, budget: int, score: Score = success_at
) -> tuple[np.ndarray, list[int]]:
    """The ``score`` of ``algo``'s runs at ``budget``, shape (n_runs, 1) as rliable wants, and their seeds."""
    pairs = [(c.seed, score(c, budget)) for c in curves if c.algo == algo]
    kept = sorted((seed, value) for seed, value in pairs if value is not None)
    return np.array([[value] for _, value in kept], dtype=np.float64).reshape(-1, 1), [s for s, _ in kept]


def _ordered_algos(curves: Sequence[RunCurve], algos: Sequence[str] | None) -> list[str]:
    if algos is not None:
        return list(algos)

    found = {c.algo for c in curves}
    return [a for a in ALGOS if a in found] + sorted(found - set(ALGOS))


def _machines(curves: Sequence[RunCurve]) -> str:
    """The machines the runs were made on, "; "-separated (this one where no run says)."""
    return "; ".join(sorted({c.machine for c in curves if c.machine})) or machine_description()


def _cells(
    curves: Sequence[RunCurve], algo: str, budgets: Sequence[int], score: Score, reps: int, seed: int
) -> tuple[dict[int, dict[str, Any]], dict[int, np.ndarray]]:
    """Per budget, the IQM cell of ``algo``'s runs under ``score``, and the scores themselves."""
    by_budget = {budget: scores_at(curves, algo, budget, score) for budget in budgets}
    estimates = iqm_intervals({str(b): values for b, (values, _) in by_budget.items()}, reps, seed)
    cells = {}
    for budget, (_, seeds) in by_budget.items():
        iqm, low, high = estimates.get(str(budget), (None, None, None))
        cells[budget] = {"iqm": iqm, "ci_low": low, "ci_high": high, "n_seeds": len(seeds), "seeds": seeds}
    return cells, {budget: values for budget, (values, _) in by_budget.items()}


def aggregate(
    curves: Sequence[RunCurve],
    algos: Sequence[str] | None = None,
    budgets: Sequence[int] = BUDGETS,
    reps: int = 10_000,
    seed: int = BOOTSTRAP_SEED,
    machine: str | None = None,
) -> dict[str, Any]:
    """The content of ``benchmarks/maze_success.json`` (see scripts/aggregate.py) from the runs' curves: per
    algorithm and budget, the evaluation's cell and, under ``training_episodes``, the training episodes'."""
    result: dict[str, Any] = {}
    scores: dict[tuple[str, int], np.ndarray] = {}
    training_scores: dict[tuple[str, int], np.ndarray] = {}
    for algo in _ordered_algos(curves, algos):
        evaluation, values = _cells(curves, algo, budgets, success_at, reps, seed)
        training, training_values = _cells(curves, algo, budgets, training_success_at, reps, seed)
        result[algo] = {}
        for budget in budgets:
            scores[algo, budget], training_scores[algo, budget] = values[budget], training_values[budget]
            cell = evaluation[budget]
            # "training_episodes" before "seeds": the lines of an older maze_success.json stay as they were
            result[algo][str(budget)] = {
                **{key: value for key, value in cell.items() if key != "seeds"},
                "training_episodes": training[budget],
                "seeds": cell["seeds"],
            }
    for x, y in IMPROVEMENT_PAIRS:
        result[p_improvement_key(x, y)] = _p_improvement(scores, x, y, budgets, reps, seed)
        result[p_improvement_key(x, y, training_episodes=True)] = _p_improvement(
            training_scores, x, y, budgets, reps, seed
        )
    result["protocol"] = protocol(curves, budgets, reps, seed, machine)
    return result


def _p_improvement(
    scores: dict[tuple[str, int], np.ndarray], x: str, y: str, budgets: Sequence[int], reps: int, seed: int
) -> dict[str, Any] | None:
    """P(x > y) at every budget where both have runs (``by_budget``), on top at the largest; None if none."""
    both = [b for b in budgets if len(scores.get((x, b), ())) and len(scores.get((y, b), ()))]
    if not both:
        return None
    by_budget = {}
    for budget in both:
        value, low, high = probability_of_improvement(scores[x, budget], scores[y, budget], reps, seed)
        n_seeds = {x: len(scores[x, budget]), y: len(scores[y, budget])}
        by_budget[str(budget)] = {"value": value, "ci_low": low, "ci_high": high, "n_seeds": n_seeds}
    return {**by_budget[str(max(both))], "budget": max(both), "by_budget": by_budget}


def protocol(
    curves: Sequence[RunCurve], budgets: Sequence[int], reps: int, seed: int, machine: str | None = None
) -> dict[str, Any]:
    """How the numbers were made: evaluation, training episodes, seeds, budgets, statistics, machine and
    wall-clock per run (the median over each algorithm's runs that got furthest)."""
    by_algo: dict[str, list[RunCurve]] = {}
    for curve in curves:
        by_algo.setdefault(curve.algo, []).append(curve)
    episodes = sorted({c.eval_episodes for c in curves})
    frequencies = sorted({c.eval_freq for c in curves if c.eval_freq is not None})
    wall_clock: dict[str, Any] = {}
    for algo, runs in by_algo.items():
        timed = [
            (c.wall_clock_s, int(c.env_steps.max()), c.env_steps_run)
            for c in runs
            if c.wall_clock_s and len(c.env_steps)
        ]
        # only the runs evaluated furthest (one just started, in its warm-up, is no measure of what a run
        # costs), each timed by how far it ran
        furthest = max((evaluated for _, evaluated, _ in timed), default=0)
        timed = [(t, ran) for t, evaluated, ran in timed if evaluated >= furthest - BUDGET_SLACK]
        if timed:
            seconds = np.array([t for t, _ in timed])
            steps = np.array([s for _, s in timed])
            wall_clock[algo] = {
                "median_hours": round(float(np.median(seconds)) / 3600, 2),
                "median_env_steps": int(np.median(steps)),
                "median_env_steps_per_s": round(float(np.median(steps / seconds)), 1),
                "runs": len(timed),
            }
    with_training = {algo: [c.seed for c in runs if c.training is not None] for algo, runs in by_algo.items()}
    return {
        "eval_episodes": episodes[0] if len(episodes) == 1 else episodes,
        "eval_freq": frequencies[0] if len(frequencies) == 1 else frequencies,
        "deterministic_eval": True,
        "metric": "success rate of the evaluation at or last before each budget",
        "training_episodes": training_episodes.protocol({a: s for a, s in with_training.items() if s}),
        "budget_slack_env_steps": BUDGET_SLACK,
        "aggregate": "interquartile mean over seeds (rliable.metrics.aggregate_iqm)",
        "interval": "95% stratified bootstrap (rliable.library.get_interval_estimates)",
        "bootstrap_reps": reps,
        "bootstrap_seed": seed,
        "budgets": list(budgets),
        "seeds": {algo: sorted(c.seed for c in runs) for algo, runs in by_algo.items()},
        "env_steps_reached": {
            algo: {str(c.seed): int(c.env_steps.max()) for c in sorted(runs, key=lambda c: c.seed)}
            for algo, runs in by_algo.items()
        },
        "machine": machine or _machines(curves),
        "wall_clock_per_run": wall_clock,
    }


def _curve(
    curves: Sequence[RunCurve], algo: str, grid: Sequence[int], score: Score, reps: int, seed: int
) -> dict[str, list[Any]]:
    """IQM and 95 % interval of ``algo``'s runs under ``score`` at each env step of ``grid`` with runs."""
    per_step = {s: scores_at(curves, algo, s, score) for s in grid}
    estimates = iqm_intervals({str(s): values for s, (values, _) in per_step.items()}, reps, seed)
    kept = [s for s in grid if str(s) in estimates]
    return {
        "env_steps": kept,
        "iqm": [estimates[str(s)][0] for s in kept],
        "ci_low": [estimates[str(s)][1] for s in kept],
        "ci_high": [estimates[str(s)][2] for s in kept],
        "n_seeds": [len(per_step[s][1]) for s in kept],
    }


def curve_estimates(
    curves: Sequence[RunCurve],
    algos: Sequence[str] | None = None,
    step: int | None = None,
    reps: int = 2_000,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, dict[str, Any]]:
    """IQM and 95 % interval of success rate against env steps, every ``step`` env steps (default: the most
    common evaluation interval), per algorithm, for sample-efficiency plots; the same of the training
    episodes under ``training_episodes``."""
    if not curves:
        return {}
    if step is None:
        gaps = np.concatenate(
            [np.diff(c.env_steps) for c in curves if len(c.env_steps) > 1] or [np.array([0])]
        )
        # evaluations land up to a skill past each multiple of the frequency: round to a whole thousand
        step = int(max(round(float(np.median(gaps)) / 1000) * 1000, 1000)) if gaps.max() > 0 else 1000
    end = max(int(c.env_steps.max()) for c in curves if len(c.env_steps))
    grid = list(range(step, end + BUDGET_SLACK + 1, step)) or [end]
    return {
        algo: {
            **_curve(curves, algo, grid, success_at, reps, seed),
            "training_episodes": _curve(curves, algo, grid, training_success_at, reps, seed),
        }
        for algo in _ordered_algos(curves, algos)
    }


def aggregate_grid(
    grid_folder: str | Path,
    env_id: str | None = None,
    algos: Sequence[str] | None = None,
    budgets: Sequence[int] = BUDGETS,
    reps: int = 10_000,
    curve_reps: int = 2_000,
    seed: int = BOOTSTRAP_SEED,
    records: Path | None = None,
) -> tuple[dict[str, Any], dict[str, Any], list[str]]:
    """``aggregate`` and ``curve_estimates`` of every run under ``grid_folder`` and every record under
    ``records``, and the loading warnings. With ``records``, the record of each run folder that counts is
    written there first (:mod:`sb3_skills.benchmark.records`), so that the records alone give this result."""
    grid_folder = Path(grid_folder)
    curves, to_write, notes = _gather(grid_folder, env_id, records)
    if not curves:
        where = f"{grid_folder} or {records}" if records is not None else str(grid_folder)
        raise UserError(
            f"{where} holds no run folder with evaluations (LOG_FOLDER/ALGO/ENV_N/evaluations.npz)"
            + (" and no run record." if records is not None else ".")
        )
    if records is not None:
        for record in to_write:
            update_record(records, record)
    success = aggregate(curves, algos, budgets, reps, seed)
    return success, curve_estimates(curves, algos, reps=curve_reps, seed=seed), notes
