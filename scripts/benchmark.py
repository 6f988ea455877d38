"""Runs a grid of algorithms x seeds on the maze on Ray, each run as `scripts/train.py` in its own process.

    python scripts/benchmark.py --algos skimo spirl --seeds 5 -n 2000000      # 5 seeds each, 2M env steps
    python scripts/benchmark.py --algos skimo_no_cem skimo_no_joint skill_sac sac tdmpc --seeds 3 -n 1000000
    python scripts/benchmark.py --grid benchmarks/comparison.yml -f ~/sb3-skills-runs   # the README's table
    python scripts/benchmark.py --dry-run                                    # what would run, and how
    python scripts/benchmark.py --gpus-per-run 0.25 --cpus-per-run 2         # four runs to a GPU
    python scripts/benchmark.py --address 10.0.0.1:6379                      # on a running Ray cluster

By default the runs go to a local Ray instance of this machine's cores, one core per run (--cpus-per-run);
--address (or RAY_ADDRESS) joins a cluster started with `ray start --head`, whose nodes all see the log
folder at the same path (a shared filesystem: docs/grid_on_ray.md).

Runs go to LOG_FOLDER/ALGO/ENV_N/ (zoo layout), their output to LOG_FOLDER/ALGO/seed_S.log. The grid is
resumable: run the same command again and a finished run is skipped, an interrupted one continues from its
last checkpoint (--save-freq), and one killed before its first checkpoint starts again in a fresh folder.
A larger -n than a run's own extends it from its final checkpoint (a 1M grid, then the same grid at 2M).
Several grids (say, different seed counts per algorithm) can share one log folder, one after the other.
Each run's record (its evaluations and configuration, a small JSON) goes to --records as it runs and when
it ends, and a run with no folder here whose record reaches the budget is skipped: commit the records, and
a grid continued on another machine or in a fresh clone runs only what is missing.
The grid prints a line for each run as it reports (its env steps and last evaluation) and a summary at the
end. Ctrl-C or SIGTERM stops the runs, each after a checkpoint at its next rollout boundary (about a minute at
most; an evaluation in progress is abandoned, and the resumed run makes it), and so does the grid itself after
--stop-after hours (on a machine that ends its processes after a while, stop the grid before it does, and
leave time for scripts/aggregate.py); a run whose Ray worker died is said so at the end, and the next call
resumes it. Exits non-zero when a run failed or was lost; the others run on.
Then: scripts/aggregate.py, scripts/plot.py and scripts/readme_results.py.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from sb3_skills.benchmark.grid import (
    DEFAULT_ALGOS,
    GridConfig,
    Job,
    describe,
    parse_seeds,
    plan_grid,
    summary,
)
from sb3_skills.benchmark.ray_grid import Grid, RayConfig
from sb3_skills.benchmark.records import RECORDS_FOLDER
from sb3_skills.benchmark.stages import read_grid_file, waves
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import get_algo
from sb3_skills.experiment.cli import run_main
from sb3_skills.experiment.envs import add_env_arguments, check_env_id
from sb3_skills.experiment.hyperparams import parse_params


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", nargs="+", default=None, help=f"(default: {' '.join(DEFAULT_ALGOS)})")
    p.add_argument(
        "--seeds",
        nargs="+",
        default=None,
        help="a count N (seeds 0..N-1), or seeds and ranges: 0 3 7-9 (default: 5)",
    )
    p.add_argument(
        "--grid",
        type=Path,
        default=None,
        metavar="FILE",
        help="a grid file of stages (algos, seeds, n_timesteps each), run in its order, instead of --algos, "
        "--seeds and -n: benchmarks/comparison.yml is the README's comparison",
    )
    add_env_arguments(p)
    p.add_argument(
        "-n",
        "--n-timesteps",
        type=int,
        default=None,
        help="env steps per run (default: each config's n_timesteps)",
    )
    p.add_argument("-f", "--log-folder", default="logs/benchmark", help="(default: logs/benchmark)")
    p.add_argument(
        "--eval-freq", type=int, default=50_000, help="env steps between evaluations (default: 50000)"
    )
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation (default: 10)")
    p.add_argument(
        "--save-freq",
        type=int,
        default=50_000,
        help="env steps between checkpoints, which an interrupted run resumes from (default: 50000)",
    )
    p.add_argument(
        "-params", "--hyperparams", nargs="+", default=[], metavar="KEY:VALUE", help="passed to every run"
    )
    ray_flags = p.add_argument_group("Ray")
    ray_flags.add_argument(
        "--address", default=os.environ.get("RAY_ADDRESS") or None, metavar="HOST:PORT",
        help="join the Ray cluster there (`ray start --head` prints it; default: RAY_ADDRESS, else a local "
        "instance that ends with the grid)",
    )  # fmt: skip
    ray_flags.add_argument(
        "--num-cpus", type=int, default=None, help="CPUs of the local instance (default: every core)"
    )
    ray_flags.add_argument(
        "--cpus-per-run", type=float, default=1.0,
        help="CPUs Ray reserves for each run, so runs at a time = CPUs / this (default: 1)",
    )  # fmt: skip
    ray_flags.add_argument(
        "--gpus-per-run", type=float, default=0.0,
        help="GPUs Ray reserves for each run, a fraction to share one: 0.25 puts four runs on a GPU; "
        "the runs then train on cuda (default: 0)",
    )  # fmt: skip
    p.add_argument(
        "--device", default=None, help="of every run (default: cuda with --gpus-per-run, else cpu)"
    )
    p.add_argument(
        "--num-threads", type=int, default=None,
        help="PyTorch threads per run (default: --cpus-per-run, rounded up)",
    )  # fmt: skip
    p.add_argument(
        "--records", default=str(RECORDS_FOLDER),
        help="the committed run records, read and written ('none' for a trial grid, whose runs are no "
        f"part of the benchmark; default: {RECORDS_FOLDER})",
    )  # fmt: skip
    p.add_argument(
        "--stop-after", type=float, default=None, metavar="HOURS",
        help="stop the runs, each after a checkpoint (as Ctrl-C does), this many hours after the grid "
        "starts; the same command resumes them (default: run until done)",
    )  # fmt: skip
    p.add_argument(
        "--dry-run", action="store_true", help="list what would run, and the commands; run nothing"
    )
    return p


def by_run(jobs: list[Job]) -> dict[tuple[str, int], Job]:
    return {(job.algo, job.seed): job for job in jobs}


def main() -> None:
    args = parser().parse_args()
    if args.stop_after is not None and args.stop_after <= 0:
        raise UserError(f"--stop-after must be a positive number of hours, got {args.stop_after:g}.")
    deadline = None if args.stop_after is None else time.monotonic() + args.stop_after * 3600
    check_env_id(args.env, args.gym_packages)
    if args.grid is not None:
        flags = {"--algos": args.algos, "--seeds": args.seeds, "-n": args.n_timesteps}
        given = [flag for flag, value in flags.items() if value is not None]
        if given:
            raise UserError(
                f"--grid {args.grid} says the algorithms, seeds and budgets; drop {', '.join(given)}."
            )
    args.algos = args.algos or list(DEFAULT_ALGOS)
    for algo in args.algos:
        get_algo(algo)  # an unknown name is an error before anything starts
    if len(set(args.algos)) != len(args.algos):
        raise UserError(f"--algos names an algorithm twice: {' '.join(args.algos)}.")
    if args.n_timesteps is not None and args.n_timesteps <= 0:
        raise UserError(f"-n/--n-timesteps must be a positive number of env steps, got {args.n_timesteps}.")
    if args.save_freq <= 0:
        raise UserError("--save-freq must be positive: without checkpoints an interrupted run cannot resume.")
    parse_params(args.hyperparams)  # malformed -params fail here, not in every run
    ray_config = RayConfig(args.address, args.num_cpus, args.cpus_per_run, args.gpus_per_run)
    device = args.device or ("cuda" if args.gpus_per_run > 0 else "cpu")
    if args.gpus_per_run > 0 and device == "cpu":
        raise UserError("--gpus-per-run reserves GPUs that --device cpu would leave unused.")
    if args.gpus_per_run == 0 and device.startswith("cuda"):
        raise UserError(f"--device {device} needs --gpus-per-run (0.5, say), or Ray gives the runs no GPU.")
    config = GridConfig(
        algos=tuple(args.algos),
        seeds=tuple(parse_seeds(args.seeds or ["5"])),
        log_folder=Path(args.log_folder),
        env=args.env,
        gym_packages=tuple(args.gym_packages),
        train_script=Path(__file__).resolve().with_name("train.py"),
        n_timesteps=args.n_timesteps,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        save_freq=args.save_freq,
        hyperparams=tuple(args.hyperparams),
        device=device,
        num_threads=args.num_threads or math.ceil(args.cpus_per_run),
        records=None if args.records == "none" else Path(args.records),
    )
    grid_waves = waves(read_grid_file(args.grid, config)) if args.grid is not None else [[config]]
    if args.dry_run:
        for number, wave in enumerate(grid_waves, start=1):
            if len(grid_waves) > 1:
                then = " (planned again when the wave before it ends)" if number > 1 else ""
                print(f"wave {number}{then}:")
            print("\n".join(describe([job for stage in wave for job in plan_grid(stage, refuse_held=False)])))
        return
    jobs: dict[tuple[str, int], Job] = {}  # each run's last job: a later wave's supersedes an earlier one's
    for wave in grid_waves:
        grid = None
        try:
            grid = Grid(config, ray_config, stages=wave, deadline=deadline)
            ran = grid.run()
        except KeyboardInterrupt:
            stopped = {**jobs, **by_run(grid.plan if grid is not None else [])}
            print("\n".join(summary(list(stopped.values()))[0]), file=sys.stderr)
            sys.exit(130)
        except UserError:
            if jobs:  # what the waves before this one did, before its one-sentence error
                print("\n".join(summary(list(jobs.values()))[0]), file=sys.stderr)
            raise
        jobs.update(by_run(ran))
    lines, ok = summary(list(jobs.values()))
    print("\n".join(lines))
    if not ok:
        sys.exit(1)


if __name__ == "__main__":
    run_main(main)
