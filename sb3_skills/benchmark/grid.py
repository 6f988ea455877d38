"""The plan of a resumable grid of training runs (algorithms x seeds), behind scripts/benchmark.py.

Every run is a ``scripts/train.py`` command (:mod:`sb3_skills.benchmark.ray_grid` runs them as Ray tasks),
so a grid run is exactly a run a user would start by hand, in the zoo-style folder ``LOG_FOLDER/ALGO/ENV_N/``.
A run is found again by its ``config.yml`` (algo, env, seed), so the grid needs no bookkeeping of its own to
be resumed:

- a run with its final model ``<ENV>.zip`` is done and skipped, unless the grid's budget (``-n``) is larger
  than the run's: then ``--resume -n`` extends it from its final checkpoint;
- a run with a checkpoint (:data:`~sb3_skills.experiment.callbacks.RESUME_FILE`) continues with ``--resume``;
- a run that died before its first checkpoint starts again in a fresh folder; the old folder is kept, marked
  with :data:`ABANDONED_FILE`, and from then on ignored by the grid and by the aggregation;
- with a records folder (:mod:`sb3_skills.benchmark.records`), an (algo, seed) with no run folder here whose
  record reaches the grid's budget is skipped: it was run elsewhere, and its record counts (one whose run
  folder is in another log folder of this machine is left to that folder's grid). A record made before the
  training episodes were kept is run again by a grid to its budget or more (``-n``), and the new record
  replaces it once finished. Each run's record is written there at every progress report, when the run ends
  and when the grid is interrupted.

Each run's stdout and stderr go to ``LOG_FOLDER/ALGO/seed_<S>.log`` (appended, one header per attempt),
next to its run folders: the folder of a new run is only known once train.py has made it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shlex
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sb3_skills.benchmark.machine import machine_description
from sb3_skills.benchmark.records import env_steps_reached, load_records
from sb3_skills.common.errors import UserError
from sb3_skills.common.files import atomic_write_bytes
from sb3_skills.experiment.algos import ALGOS
from sb3_skills.experiment.run_folder import (
    ABANDONED_FILE,
    RunFolder,
    best_run,
    read_run_folder,
    read_yaml,
    run_folder_holder,
    runs_by_key,
    scan_runs,
)

DEFAULT_ALGOS = tuple(ALGOS)  # the table's order (benchmarks/comparison.yml orders the README's grid)
LOCK_FILE = ".benchmark.lock"
GRID_FILE = "grid.yml"  # an entry per invocation (per wave of a grid file): time, command, machine
RESULTS = ("done", "failed", "lost", "interrupted")  # how a job of the grid can end


def parse_seeds(tokens: Sequence[str]) -> list[int]:
    """``["5"]`` -> seeds 0..4 (a count); ``["0", "3", "7-9"]`` -> 0, 3, 7, 8, 9 (ranges inclusive)."""
    if len(tokens) == 1 and tokens[0].isdigit():  # a count; a single seed S is the range S-S
        if int(tokens[0]) < 1:
            raise UserError("--seeds 0 names no seed; give a count of at least 1, or seeds such as 0 3 7-9.")
        return list(range(int(tokens[0])))
    seeds: list[int] = []
    for token in tokens:
        first, sep, last = token.partition("-")
        if not first.isdigit() or (sep and not last.isdigit()):
            raise UserError(f"--seeds takes a count, or seeds and ranges such as 0 3 7-9, not {token!r}.")
        seeds.extend(range(int(first), int(last if sep else first) + 1))
    if not seeds or len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {' '.join(tokens)} names no seed or a seed twice.")
    return seeds


@dataclass(frozen=True)
class GridConfig:
    """What to run and the flags every run gets (train.py's, see sb3_skills.experiment.train)."""

    algos: tuple[str, ...]
    seeds: tuple[int, ...]
    log_folder: Path
    env: str
    train_script: Path
    n_timesteps: int | None = None
    eval_freq: int = 50_000
    eval_episodes: int = 10
    save_freq: int = 50_000
    hyperparams: tuple[str, ...] = ()
    device: str = "cpu"
    num_threads: int = 1
    records: Path | None = None  # the committed run records (None: the log folder alone)
    gym_packages: tuple[str, ...] = ()  # modules that register the env (train.py --gym-packages)


@dataclass
class Job:
    """One (algo, seed) of the grid: what was found, what to do, and how it went."""

    algo: str
    seed: int
    action: str  # "skip" | "resume" | "extend" | "restart" | "new"
    folder: RunFolder | None = None
    budget: int | None = None  # the env steps its run goes to (None: its run's n_timesteps)
    note: str = ""
    command: list[str] = field(default_factory=list)
    result: str = "pending"  # "pending" | "running" | one of RESULTS
    returncode: int | None = None
    started: float = 0.0
    seconds: float = 0.0
    message: str = ""  # a sentence: why it failed or was lost
    progress: str = ""  # how far it got, as last reported

    @property
    def name(self) -> str:
        return f"{self.algo} seed {self.seed}"

    def log_path(self, log_folder: Path) -> Path:
        return log_folder / self.algo / f"seed_{self.seed}.log"

    def last_log_line(self, log_folder: Path) -> str:
        """The last line of its log that is not blank ("" if there is none or it cannot be read)."""
        try:
            with open(self.log_path(log_folder), "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
                lines = [line for line in f.read().decode(errors="replace").splitlines() if line.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""


def new_run_command(config: GridConfig, algo: str, seed: int) -> list[str]:
    """The train.py command of a fresh run of ``algo`` with ``seed``."""
    command = [
        sys.executable, str(config.train_script), "--algo", algo, "--env", config.env, "--seed", str(seed),
        "-f", str(config.log_folder), "--eval-freq", str(config.eval_freq),
        "--eval-episodes", str(config.eval_episodes), "--save-freq", str(config.save_freq),
        "--device", config.device, "--num-threads", str(config.num_threads), "--verbose", "1",
    ]  # fmt: skip
    if config.n_timesteps is not None:
        command += ["-n", str(config.n_timesteps)]
    if config.hyperparams:
        command += ["-params", *config.hyperparams]
    if config.gym_packages:
        command += ["--gym-packages", *config.gym_packages]
    return command


def resume_command(config: GridConfig, folder: Path) -> list[str]:
    """The train.py command that continues the run in ``folder`` (its own flags; only runtime ones given,
    and the grid's checkpoint frequency)."""
    return [
        sys.executable, str(config.train_script), "--resume", str(folder), "--device", config.device,
        "--num-threads", str(config.num_threads), "--verbose", "1", "--save-freq", str(config.save_freq),
    ]  # fmt: skip


def _extends(config: GridConfig, run: RunFolder) -> bool:
    """Whether the grid's budget is beyond the run's, so that the run is to be continued up to it."""
    if config.n_timesteps is None or run.n_timesteps is None:
        return False
    return run.n_timesteps < config.n_timesteps


def _differences(config: GridConfig, run: RunFolder, extending: bool) -> list[str]:
    """The flags of a new run that ``run`` was started with differently (from its args.yml and, for the
    budget, config.yml), to report, the run being kept as it is; a smaller budget is none when the grid is
    ``extending`` the run to its own. ``--save-freq`` is none of them: a continued run takes the grid's, and
    checkpoints do not change what a run measures."""
    if not run.args:
        return []
    found = {**run.args, "n_timesteps": run.n_timesteps}
    wanted = {
        "n_timesteps": config.n_timesteps,
        "eval_freq": config.eval_freq,
        "eval_episodes": config.eval_episodes,
        "hyperparams": list(config.hyperparams),
    }
    if config.n_timesteps is None or extending:
        del found["n_timesteps"], wanted["n_timesteps"]
    return [f"{key} {found[key]!r} (not {wanted[key]!r})" for key in wanted if found.get(key) != wanted[key]]


def _check_not_held(folder: Path, algo: str, seed: int, refuse: bool) -> str:
    """A run folder that another process is writing is not the grid's to continue, restart or duplicate: a
    one-sentence error, or with ``refuse`` false (a dry run) a note for the plan; "" if none holds it."""
    holder = run_folder_holder(folder)
    if holder is None:
        return ""
    if refuse:
        raise UserError(
            f"The run folder {folder} of {algo} seed {seed} is being written by {holder}; wait for that run "
            "to end, or end it, before running the grid."
        )
    return f" [{folder} is being written by {holder} now: the grid refuses to start until it ends]"


def _recorded_job(
    config: GridConfig, algo: str, seed: int, path: Path, record: dict[str, Any], refuse_held: bool
) -> Job:
    """The job of an (algo, seed) with a committed record but no run folder here."""
    reached = env_steps_reached(record)
    budget = config.n_timesteps if config.n_timesteps is not None else record["n_timesteps"]
    as_run = RunFolder(
        path,
        algo,
        seed,
        record["env"],
        "done",
        reached,
        args=record["args"],
        n_timesteps=record["n_timesteps"],
    )
    finished_at_budget = (
        record["finished"] and record["n_timesteps"] is not None and record["n_timesteps"] >= budget
    )
    source = read_run_folder(Path(record["source"])) if record.get("source") else None
    if source is not None and (source.algo, source.seed, source.env) != (algo, seed, record["env"]):
        source = None  # another run in a folder of that name
    # a record made before the training episodes were kept is run again, to its budget or further, so that
    # the new run's record, once finished, replaces it (records.supersedes) and the cell has both protocols
    rerun = (
        "training_episodes" not in record
        and config.n_timesteps is not None
        and record["n_timesteps"] is not None
        and config.n_timesteps >= record["n_timesteps"]
    )
    if (finished_at_budget or reached >= budget) and not rerun:
        job = Job(
            algo, seed, "skip", note=f"recorded in {path} ({reached} env steps; its run folder is elsewhere)"
        )
        if "training_episodes" not in record:
            job.note += (
                f"; it predates the training episodes: a grid to {record['n_timesteps']} env steps or more "
                "runs it again with them"
            )
    elif source is not None and source.status != "dead":  # a grid on another log folder of this machine
        job = Job(
            algo, seed, "skip",
            note=f"its record {path} stops at {reached} env steps, and its run folder {source.path} is on "
                 "this "
            f"machine: continue it with -f {source.path.parent.parent}",
        )  # fmt: skip
    else:
        held = ""
        if source is not None:  # it looks dead, but may not have reached its first checkpoint yet
            held = _check_not_held(source.path, algo, seed, refuse_held)
        why = (
            f"its record {path} predates the training episodes: a new run, whose record replaces it once "
            "finished"
            if rerun
            else f"its record {path} stops at {reached} env steps, and no checkpoint of it is here: a new run"
        )
        job = Job(algo, seed, "new", command=new_run_command(config, algo, seed), note=why + held)
    differences = _differences(config, as_run, job.action == "new")
    if differences:
        job.note += f" (it was run with {', '.join(differences)})"
    return job


def plan_grid(config: GridConfig, refuse_held: bool = True) -> list[Job]:
    """What to do for every (algo, seed), from the run folders already in ``config.log_folder`` and the
    records in ``config.records``; a run folder that another process is writing is an error, or with
    ``refuse_held`` false (``--dry-run``) a note on its job."""
    groups = runs_by_key(scan_runs(config.log_folder, config.env))
    records = load_records(config.records, config.env) if config.records is not None else {}
    jobs = []
    for algo in config.algos:
        for seed in config.seeds:
            found = groups.get((algo, seed), [])
            run = best_run(found)
            extend = run is not None and _extends(config, run)
            if run is None and (algo, seed) in records:
                jobs.append(_recorded_job(config, algo, seed, *records[algo, seed], refuse_held))
                jobs[-1].budget = config.n_timesteps
                continue
            if run is None:
                job = Job(algo, seed, "new", command=new_run_command(config, algo, seed))
            elif run.status == "done" and extend and run.extendable:
                job = Job(
                    algo, seed, "extend", run,
                    note=f"extend {run.path} from {run.env_steps} to {config.n_timesteps} env steps",
                    command=[*resume_command(config, run.path), "-n", str(config.n_timesteps)],
                )  # fmt: skip
            elif run.status == "done":
                job = Job(algo, seed, "skip", run, note=f"done in {run.path}")
                if extend:
                    job.note += " (it has no checkpoint at its end to extend from)"
            elif run.status == "checkpoint":
                note = f"resume {run.path} from {run.env_steps} env steps"
                command = resume_command(config, run.path)
                if extend:
                    note += f", to {config.n_timesteps} instead of {run.n_timesteps}"
                    command += ["-n", str(config.n_timesteps)]
                job = Job(algo, seed, "resume", run, note=note, command=command)
            else:
                job = Job(
                    algo, seed, "restart", run,
                    note=f"{run.path} died before its first checkpoint; restart in a fresh folder",
                    command=new_run_command(config, algo, seed),
                )  # fmt: skip
            # a run kept as it is goes to its own budget, which a later stage of a grid file may have raised
            kept = run is not None and run.status != "dead" and not extend
            job.budget = run.n_timesteps if kept and run is not None else config.n_timesteps
            if run is not None and job.action != "skip":
                job.note += _check_not_held(run.path, algo, seed, refuse_held)
            if run is not None and run.status != "dead":
                differences = _differences(config, run, extend and job.action != "skip")
                if differences:
                    job.note += f" (it was started with {', '.join(differences)}; kept as it is)"
            others = [r for r in found if r is not run and r.status != "dead"]
            if others:
                job.note += f"; also found {', '.join(str(r.path) for r in others)}, not used"
            jobs.append(job)
    return jobs


def describe(plan: Sequence[Job]) -> list[str]:
    """One line per job: what it will do, and the command."""
    lines = []
    for job in plan:
        line = f"{job.name:<24} {job.action:<8} {job.note}".rstrip()
        if job.command:
            line += f"\n{'':<33} {shlex.join(job.command)}"
        lines.append(line)
    return lines


@contextlib.contextmanager
def grid_lock(log_folder: Path) -> Iterator[None]:
    """Holds ``log_folder/.benchmark.lock`` (an flock): two grids on one folder would start the same runs."""
    log_folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(log_folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"Another benchmark.py is using {log_folder}; wait for it, or end it.") from None
        yield
    finally:
        os.close(fd)


def record_invocation(log_folder: Path, argv: Sequence[str]) -> None:
    """Appends this invocation (time, command, machine) to ``log_folder/grid.yml``."""
    path = log_folder / GRID_FILE
    entries = read_yaml(path)
    entries = entries if isinstance(entries, list) else []
    entries.append(
        {
            "time": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": shlex.join(argv),
            "machine": machine_description(),
        }
    )
    atomic_write_bytes(path, yaml.safe_dump(entries, sort_keys=False).encode())


def mark_abandoned(job: Job) -> None:
    """Marks the folder of a ``restart`` job with :data:`ABANDONED_FILE`, before its new run starts."""
    if job.action == "restart" and job.folder is not None:
        record = {"reason": "died before its first checkpoint; restarted in a fresh folder",
                  "time": time.strftime("%Y-%m-%d %H:%M:%S")}  # fmt: skip
        atomic_write_bytes(job.folder.path / ABANDONED_FILE, yaml.safe_dump(record).encode())


def duration(seconds: float) -> str:
    minutes = int(seconds // 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m{int(seconds % 60):02d}s"


def summary(jobs: Sequence[Job]) -> tuple[list[str], bool]:
    """Closing lines of a grid: the counts, one line per run it started (how it ended, how far it got), a
    sentence per failed or lost one; and whether every run is done."""
    counts = {result: sum(job.result == result for job in jobs) for result in RESULTS}
    lines = [
        f"{counts['done']}/{len(jobs)} runs done, "
        + ", ".join(f"{counts[result]} {result}" for result in RESULTS[1:])
    ]
    for job in jobs:
        if job.action != "skip" and job.result != "pending":
            took = f" in {duration(job.seconds)}" if job.result == "done" and job.seconds else ""
            lines.append(f"  {job.name:<24} {job.result + took:<16} {job.progress}".rstrip())
    lines += [job.message for job in jobs if job.message]
    if counts["done"] < len(jobs):
        lines.append("Run the same command again to resume the runs that are not done.")
    return lines, counts["done"] == len(jobs)
