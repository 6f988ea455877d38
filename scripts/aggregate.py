"""Aggregates a benchmark grid: success-rate IQM with 95% intervals per algorithm and budget (rliable).

    python scripts/aggregate.py          # logs/benchmark -> benchmarks/maze_success.json, maze_curves.json

The runs are those in the log folder and those recorded in benchmarks/runs/ (one committed JSON per run,
sb3_skills.benchmark.records): each run folder's record is written there first, replacing the committed
one where the run got at least as far, so a grid run in parts, on machines whose run folders are gone,
aggregates over all of its runs, and the records alone reproduce the JSON (--log-folder with no runs).

benchmarks/maze_success.json: for each algorithm and budget (env steps: "500000" ... "2000000" and every
budget benchmarks/comparison.yml runs an algorithm to, such as TD-MPC's "200000"): ``iqm``,
``ci_low``, ``ci_high``, ``n_seeds`` (and ``seeds``) of the deterministic evaluations, and the same of the
training episodes (the SkiMo paper's protocol, for the runs recorded with them) under ``training_episodes``;
``p_improvement_skimo_vs_spirl`` (``value``, its interval, the ``budget``: the largest where both have runs;
the same at every budget where both have runs under ``by_budget``)
and ``p_improvement_skimo_vs_spirl_training_episodes``, the same of SkiMo against SkiMo with its
authors' settings (``p_improvement_skimo_vs_skimo_authors[_training_episodes]``), of ``skimo_log_pi``
against SkiMo (``p_improvement_skimo_log_pi_vs_skimo``, ...) and of ``skimo_long`` against ``skimo_log_pi``;
``protocol``.
benchmarks/maze_curves.json: the IQM and interval against env steps (of the training episodes under
``training_episodes``), which scripts/plot.py draws. Partial grids aggregate too: a run counts at the
budgets it has reached. The bootstrap is seeded, so the same runs give the same file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sb3_skills.benchmark.aggregate import (
    BOOTSTRAP_SEED,
    IMPROVEMENT_PAIRS,
    RESERVED_KEYS,
    aggregate_grid,
    p_improvement_key,
    table_budgets,
)
from sb3_skills.benchmark.readme import GRID_FILE
from sb3_skills.benchmark.records import RECORDS_FOLDER
from sb3_skills.benchmark.stages import grid_budgets
from sb3_skills.common.files import atomic_write_bytes
from sb3_skills.experiment.cli import run_main
from sb3_skills.experiment.envs import add_env_arguments

COMPARISON = Path("benchmarks") / GRID_FILE  # the README's grid: its algorithms' own budgets get columns


def _summary(budget: str, cell: dict[str, Any]) -> str:
    """``1M 0.62 [0.40, 0.80] n=5``: one cell of maze_success.json, for the terminal."""
    value = "-" if cell["iqm"] is None else f"{cell['iqm']:.2f} [{cell['ci_low']:.2f}, {cell['ci_high']:.2f}]"
    return f"{int(budget) / 1e6:g}M {value} n={cell['n_seeds']}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "-f", "--log-folder", default="logs/benchmark", help="the grid (default: logs/benchmark)"
    )
    add_env_arguments(parser)
    parser.add_argument("--algos", nargs="+", default=None, help="(default: every algorithm with runs)")
    parser.add_argument(
        "--budgets", nargs="+", type=int, default=None,
        help=f"env steps (default: 0.5M 1M 1.5M 2M and every budget {COMPARISON} runs an algorithm to)",
    )  # fmt: skip
    parser.add_argument(
        "--reps", type=int, default=10_000, help="bootstrap resamples per interval (default: 10000)"
    )
    parser.add_argument(
        "--curve-reps", type=int, default=2_000, help="bootstrap resamples per curve point (default: 2000)"
    )
    parser.add_argument(
        "--seed", type=int, default=BOOTSTRAP_SEED, help=f"bootstrap seed (default: {BOOTSTRAP_SEED})"
    )
    parser.add_argument(
        "--records", default=str(RECORDS_FOLDER),
        help=f"the committed run records, read and updated; 'none': the log folder only (default: "
             f"{RECORDS_FOLDER})",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("benchmarks/maze_success.json"))
    parser.add_argument("--curves-out", type=Path, default=Path("benchmarks/maze_curves.json"))
    args = parser.parse_args()
    if args.budgets is None:
        args.budgets = table_budgets(grid_budgets(COMPARISON) if COMPARISON.is_file() else {})
    success, curves, notes = aggregate_grid(
        args.log_folder, args.env, args.algos, args.budgets, args.reps, args.curve_reps, args.seed,
        records=None if args.records == "none" else Path(args.records),
    )  # fmt: skip
    for note in notes:
        print(f"note: {note}")
    atomic_write_bytes(args.out, (json.dumps(success, indent=2) + "\n").encode())
    atomic_write_bytes(args.curves_out, (json.dumps(curves, indent=1) + "\n").encode())
    for algo, cells in success.items():
        if algo in RESERVED_KEYS:
            continue
        print(f"{algo:<16} eval.  " + "  ".join(_summary(budget, cell) for budget, cell in cells.items()))
        training = (_summary(budget, cell["training_episodes"]) for budget, cell in cells.items())
        print(f"{'':<16} train. " + "  ".join(training))
    for x, y in IMPROVEMENT_PAIRS:
        for name, training_episodes in (("eval.", False), ("train.", True)):
            p = success[p_improvement_key(x, y, training_episodes)]
            if p is not None:
                print(
                    f"P({x} > {y}), {name} at {p['budget']} env steps: {p['value']:.2f} "
                    f"[{p['ci_low']:.2f}, {p['ci_high']:.2f}]"
                )
    print(f"wrote {args.out} and {args.curves_out}")


if __name__ == "__main__":
    run_main(main)
