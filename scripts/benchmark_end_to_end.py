"""Time from a fresh install to a trained SkiMo agent on this machine, written to benchmarks/end_to_end.json.

1. install: a clean clone of this repository's HEAD in a new virtual environment, set up with CI's commands
   (the CPU build of torch, then the README's ``pip install -e ".[dev]"``), pip's cache off so every package
   is fetched and installed anew;
2. train: the README's main job from that environment, ``scripts/train.py --algo skimo`` (the shipped skills,
   sb3_skills/configs/skimo.yml), evaluated on 10 deterministic episodes every 50k env steps (the grid's
   protocol). The agent counts as trained at its first evaluation with a success rate of at least
   ``--success``.

No pretraining is timed: a fresh install ships its skills (``benchmarks/skills.json`` has the minutes
pretraining them again takes). The run is an ordinary run of the grid (seed ``--seed`` in ``--log-folder``):
once trained it is stopped after its next checkpoint, and ``scripts/benchmark.py`` continues it later to the
config's budget. If it is not trained by ``--max-env-steps``, ``minutes`` is null.

    python scripts/benchmark_end_to_end.py --seed 2 -f logs/bench2     # one to a few hours of one core
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from sb3_skills.benchmark.grid import GridConfig, Job, new_run_command
from sb3_skills.benchmark.machine import machine_description
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.callbacks import RESUME_FILE
from sb3_skills.experiment.cli import run_main
from sb3_skills.experiment.envs import DEFAULT_ENV
from sb3_skills.experiment.run_folder import env_name

REPO = Path(__file__).resolve().parents[1]
TORCH_CPU = "torch==2.13.0"  # what .ci/run installs first


def install(workdir: Path) -> tuple[Path, float]:
    """Clones HEAD into ``workdir`` and installs it into a new venv there; returns (its python, seconds)."""
    start = time.perf_counter()
    clone = workdir / "sb3-skills"
    python = clone / ".venv" / "bin" / "python"
    env = {**os.environ, "PIP_NO_CACHE_DIR": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    steps = [
        (["git", "clone", "--quiet", str(REPO), str(clone)], workdir),
        ([sys.executable, "-m", "venv", str(clone / ".venv")], clone),
        ([str(python), "-m", "pip", "install", "--quiet", TORCH_CPU], clone),
        ([str(python), "-m", "pip", "install", "--quiet", "-e", ".[dev]"], clone),
    ]
    for command, cwd in steps:
        done = subprocess.run(command, check=False, cwd=cwd, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise UserError(
                f"`{' '.join(command)}` failed during the fresh install: {done.stderr.strip()[-500:]}"
            )
    return python, time.perf_counter() - start


def run_folders(algo_folder: Path) -> set[Path]:
    """The run folders train.py made under ``algo_folder`` (``<ENV>_<N>``; not the grid's seed logs beside
    them)."""
    return {p for p in algo_folder.glob(f"{env_name(DEFAULT_ENV)}_*") if p.is_dir()}


def wait_for_run_folder(
    before: set[Path], algo_folder: Path, process: subprocess.Popen, poll_s: float = 2.0
) -> Path:
    """The run folder train.py makes under ``algo_folder`` (the one that was not there before)."""
    while True:
        made = sorted(run_folders(algo_folder) - before)
        if made:
            return made[0]
        if process.poll() is not None:
            raise UserError(
                f"scripts/train.py exited with code {process.returncode} before making its run folder."
            )
        time.sleep(poll_s)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the training run (default: 0)")
    parser.add_argument(
        "-f", "--log-folder", type=Path, default=Path("logs/benchmark"), help="(default: logs/benchmark)"
    )
    parser.add_argument(
        "--success", type=float, default=0.7, help="evaluation success rate that counts as trained"
    )
    parser.add_argument(
        "--max-env-steps", type=int, default=1_000_000, help="give up after this many env steps"
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/end_to_end.json"))
    args = parser.parse_args()
    log_folder = args.log_folder.resolve()

    start = time.time()
    with tempfile.TemporaryDirectory(prefix="sb3_skills_end_to_end_") as workdir:
        python, install_s = install(Path(workdir))
        print(f"fresh install: {install_s / 60:.1f} min", flush=True)

        algo_folder = log_folder / "skimo"
        algo_folder.mkdir(parents=True, exist_ok=True)
        before = run_folders(algo_folder)
        # the grid's own command for a new run (its evaluation and checkpoint flags), in the fresh venv
        grid = GridConfig(("skimo",), (args.seed,), log_folder, DEFAULT_ENV, Path("scripts/train.py"))
        command = [str(python), *new_run_command(grid, "skimo", args.seed)[1:]]
        train_start = time.time()
        with open(Job("skimo", args.seed, "new").log_path(log_folder), "a") as log:
            log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(command)}\n")
            log.flush()
            process = subprocess.Popen(command, cwd=python.parents[2], stdout=log, stderr=log)
            try:
                run = wait_for_run_folder(before, algo_folder, process)
                evaluations, trained_at = watch(run, process, args.success, args.max_env_steps, train_start)
            finally:
                if process.poll() is None:  # as the grid stops its runs: each after a checkpoint
                    process.terminate()
                    process.wait()

    result = {
        "minutes": None if trained_at is None else round((install_s + trained_at["train_s"]) / 60, 1),
        "install_minutes": round(install_s / 60, 1),
        "train_minutes": None if trained_at is None else round(trained_at["train_s"] / 60, 1),
        "trained_at_env_steps": None if trained_at is None else trained_at["env_steps"],
        "success_threshold": args.success,
        "evaluations": evaluations,
        "run_folder": os.path.relpath(run, REPO),
        "command": "python scripts/benchmark_end_to_end.py " + " ".join(sys.argv[1:]),
        "train_command": shlex.join(["python", *command[1:]]),
        "total_wall_minutes": round((time.time() - start) / 60, 1),
        "machine": machine_description(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "evaluations"}, indent=1))


def watch(
    run: Path,
    process: subprocess.Popen,
    success: float,
    max_env_steps: int,
    train_start: float,
    poll_s: float = 5.0,
) -> tuple[list[dict], dict | None]:
    """Follows the run's evaluations until one reaches ``success`` (then waits for the checkpoint after it) or
    the run passes ``max_env_steps``; returns every evaluation seen and the one that counts as trained."""
    evaluations: list[dict] = []
    trained_at: dict | None = None
    path = run / "evaluations.npz"
    while process.poll() is None:
        time.sleep(poll_s)
        if path.is_file():
            finished_s = path.stat().st_mtime - train_start
            with np.load(path) as data:
                new = list(zip(data["timesteps"][len(evaluations) :], data["successes"][len(evaluations) :]))
            for steps, successes in new:
                evaluations.append(
                    {
                        "env_steps": int(steps),
                        "success_rate": float(np.mean(successes)),
                        "train_s": round(finished_s, 1),
                    }
                )
                print(f"evaluation at {steps} env steps: {evaluations[-1]['success_rate']:.2f}", flush=True)
                if trained_at is None and evaluations[-1]["success_rate"] >= success:
                    trained_at = evaluations[-1]
        stop = bool(evaluations) and (trained_at is not None or evaluations[-1]["env_steps"] >= max_env_steps)
        if stop and checkpointed_steps(run) >= evaluations[-1]["env_steps"]:
            return evaluations, trained_at
    if process.returncode != 0:
        raise UserError(
            f"scripts/train.py exited with code {process.returncode}; see {run.parent}/seed_*.log."
        )
    return evaluations, trained_at


def checkpointed_steps(run: Path) -> int:
    """Env steps of the run's newest whole checkpoint (0 before the first)."""
    resume = run / RESUME_FILE
    return int(yaml.safe_load(resume.read_text())["env_steps"]) if resume.is_file() else 0


if __name__ == "__main__":
    if shutil.which("git") is None:
        sys.exit("error: git is needed to clone the repository for a fresh install.")
    run_main(main)
