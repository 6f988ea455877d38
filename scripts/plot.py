"""The benchmark's pictures, written to benchmarks/ (committed; the README shows them).

    python scripts/plot.py                     # benchmarks/*.json and the runs in logs/benchmark

- ``maze_sample_efficiency.png``: success-rate IQM with its 95% interval against env steps, per algorithm
  (benchmarks/maze_curves.json of scripts/aggregate.py), with the SkiMo paper's values as crosses;
- ``maze_intervals.png``: the IQM and its interval per algorithm at each budget with runs, the final one last
  (maze_success.json);
- ``maze_episodes.png``: deterministic episodes of SkiMo, SPiRL and a flat baseline side by side, from the
  final models (or the newest checkpoints) of one seed's runs in the grid folder;
- ``maze_skimo_plan.png``: one SkiMo episode, and at some decisions the planner's plan: the latent states
  D(... D(E(s), z_1) ..., z_k) of the plan's skills, decoded to positions by the skill model's observation
  decoder O, against the trajectory that happened.

A picture whose inputs are missing (no SkiMo run yet, say) is skipped with a one-line message.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch as th

import sb3_skills  # noqa: F401  (registers the env ids)
from sb3_skills.benchmark.plots import (
    budgets_with_runs,
    pick_run,
    plot_episodes,
    plot_intervals,
    plot_sample_efficiency,
    plot_skimo_plan,
    skip,
)
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.cli import run_main
from sb3_skills.experiment.run_folder import runs_by_key, scan_runs


def _load_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "-f", "--log-folder", default="logs/benchmark", help="the grid (default: logs/benchmark)"
    )
    parser.add_argument(
        "--benchmarks", type=Path, default=Path("benchmarks"), help="JSON in, PNG out (default: benchmarks)"
    )
    parser.add_argument("--seed", type=int, default=0, help="whose runs the maze pictures show (default: 0)")
    parser.add_argument(
        "--flat", default="sac", help="the flat baseline of the episode picture (default: sac)"
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes per algorithm (default: 10)")
    parser.add_argument("--plans", type=int, default=6, help="decisions whose plan is drawn (default: 6)")
    parser.add_argument(
        "--episode-seed",
        type=int,
        default=10_000,
        help="seed of the first episode's start state (default: 10000)",
    )
    parser.add_argument(
        "--plan-model", choices=("world", "skills"), default="world",
        help="decode plans with the world model's E and D (as trained downstream), or the pretrained "
        "skill model's (default: world)",
    )  # fmt: skip
    parser.add_argument(
        "--only", nargs="+", choices=("curves", "intervals", "episodes", "plan"), default=None,
        help="draw only these pictures",
    )  # fmt: skip
    args = parser.parse_args()
    wanted = set(args.only or ("curves", "intervals", "episodes", "plan"))
    args.benchmarks.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)

    bench = args.benchmarks

    def curves() -> bool:
        data = _load_json(bench / "maze_curves.json")
        if not data:
            skip("maze_sample_efficiency.png", f"no {bench / 'maze_curves.json'} (run scripts/aggregate.py)")
            return False
        plot_sample_efficiency(data, bench / "maze_sample_efficiency.png")
        return True

    def intervals() -> bool:
        success = _load_json(bench / "maze_success.json")
        if not success or not budgets_with_runs(success):
            skip("maze_intervals.png", f"no runs in {bench / 'maze_success.json'} (run scripts/aggregate.py)")
            return False
        plot_intervals(success, bench / "maze_intervals.png")
        return True

    runs = runs_by_key(scan_runs(args.log_folder)) if wanted & {"episodes", "plan"} else {}

    def episodes() -> bool:
        algos = ["skimo", "spirl", args.flat]
        out = bench / "maze_episodes.png"
        return plot_episodes(runs, algos, args.seed, args.episodes, args.episode_seed, out)

    def plan() -> bool:
        run = pick_run(runs, "skimo", args.seed)
        if run is None:
            skip("maze_skimo_plan.png", f"no skimo run with a model in {args.log_folder}")
            return False
        out = bench / "maze_skimo_plan.png"
        return plot_skimo_plan(run, args.episode_seed, args.plans, args.plan_model == "skills", out)

    pictures = {
        "curves": ("maze_sample_efficiency.png", curves),
        "intervals": ("maze_intervals.png", intervals),
        "episodes": ("maze_episodes.png", episodes),
        "plan": ("maze_skimo_plan.png", plan),
    }
    for key, (name, draw) in pictures.items():
        if key not in wanted:
            continue
        try:
            if draw():
                print(f"wrote {bench / name}")
        except UserError as err:  # an unreadable model or file: the other pictures can still be drawn
            skip(name, str(err))


if __name__ == "__main__":
    run_main(main)
