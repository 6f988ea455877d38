"""The run folder, ``LOG_FOLDER/ALGO/ENV_N/`` as in rl-baselines3-zoo: its layout, its files and how far a run
got.

Every other module reads and names a run folder's files through this one. A run writes:

- ``<ENV>.zip`` (final model, :func:`final_model_path`), ``best_model.zip`` (best evaluation), and the
  ``--save-freq`` checkpoints that ``--resume`` continues from: ``rl_model_<steps>_steps.zip``, the newest
  ``rl_model_replay_buffer_<steps>_steps.pkl`` and :data:`RESUME_FILE`, which names them; all atomically;
- :data:`CONFIG_FILE` (algo, env, seed, n_timesteps, skills, the merged hyperparameters), :data:`ARGS_FILE`
  (the flags), :data:`COMMAND_FILE` (the command lines);
- ``0.monitor.csv``, one ``<rank>`` :data:`MONITOR_SUFFIX` per env (Monitor of the low-level env: every
  training episode's length in env steps, ``is_success``; :func:`read_training_episodes`);
- :data:`EVALUATIONS_FILE`, ``progress.csv`` (``progress_from_<steps>.csv`` after a resume) and TensorBoard
  events;
- :data:`LOCK_FILE`, locked while a run writes the folder (:func:`lock_run_folder`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import socket
import sys
import time
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
import yaml

from sb3_skills.common.errors import UserError
from sb3_skills.common.files import atomic_write_bytes

CONFIG_FILE = "config.yml"
ARGS_FILE = "args.yml"
COMMAND_FILE = "command.txt"
RESUME_FILE = "resume.yml"
EVALUATIONS_FILE = "evaluations.npz"
MONITOR_SUFFIX = ".monitor.csv"
BEST_MODEL_FILE = "best_model.zip"
ABANDONED_FILE = "abandoned.yml"  # a run the grid gave up on (dead before its first checkpoint)
LOCK_FILE = "train.lock"  # flock of the process writing the folder, which it names: "pid N on HOST"


def env_name(env_id: str) -> str:
    """The zoo's file-name form of an env id: ``sb3_skills/PointMaze40-v0`` -> ``sb3_skills-PointMaze40-v0``
    (the module of ``module:EnvId`` is left out)."""
    return env_id.rpartition(":")[2].replace("/", "-")


def new_run_folder(log_folder: str | Path, algo: str, env_id: str) -> Path:
    """Creates ``log_folder/algo/ENV_N`` with N one more than the largest existing run number (as the zoo)."""
    base = Path(log_folder) / algo
    base.mkdir(parents=True, exist_ok=True)
    prefix = f"{env_name(env_id)}_"
    numbers = [int(p.name[len(prefix) :]) for p in base.glob(f"{prefix}*") if p.name[len(prefix) :].isdigit()]
    run_id = max(numbers, default=0) + 1
    while True:
        try:
            (base / f"{prefix}{run_id}").mkdir()
            return base / f"{prefix}{run_id}"
        except FileExistsError:
            run_id += 1


def first_missing(path: Path) -> Path | None:
    """The outermost folder of ``path`` that does not exist yet (None: it all exists)."""
    missing = None
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing = folder
    return missing


@contextlib.contextmanager
def lock_run_folder(run_dir: Path) -> Iterator[None]:
    """Holds the lock of ``run_dir`` (an flock on :data:`LOCK_FILE`, naming this process) while a run writes
    the folder; one that another process holds is refused in one sentence naming it.

    The kernel drops an flock when its process dies, so a lock file that still names a process but is not
    locked was left by a killed run: it is taken over, with a note on stderr.
    """
    fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        # a few tries: run_folder_holder() takes a shared lock for an instant to ask
        for _ in range(10):
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                time.sleep(0.05)
        else:
            raise UserError(
                f"The run folder {run_dir} is being written by {_holder(fd)}; wait for that run to end, or "
                "end it."
            )
        stale = _holder(fd, default="")
        if stale:
            print(f"Taking over the lock of {run_dir} from {stale}, killed holding it.", file=sys.stderr)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)  # an empty lock file names nobody: released, not left by a kill
    finally:
        os.close(fd)


def run_folder_holder(run_dir: Path) -> str | None:
    """The process writing ``run_dir`` ("pid N on HOST"), or None when none holds its lock; never waits."""
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # released by the close
        return None
    except BlockingIOError:
        return _holder(fd)
    finally:
        os.close(fd)


def _holder(fd: int, default: str = "another process") -> str:
    return os.pread(fd, 4096, 0).decode(errors="replace").strip() or default


def truncate_lines(path: Path, n_lines: int) -> None:
    """Keeps the first ``n_lines`` lines of a text file (atomically)."""
    with open(path, "rb") as f:
        lines = f.readlines()[:n_lines]
    atomic_write_bytes(path, b"".join(lines))


def _plain(value: Any) -> Any:
    """A YAML-safe copy: tuples become lists, classes their dotted names."""
    if isinstance(value, dict):
        return {str(key): _plain(val) for key, val in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return value


def write_yaml(path: Path, data: dict[str, Any]) -> None:
    atomic_write_bytes(path, yaml.safe_dump(_plain(data), sort_keys=False).encode())


def weights_sha256(module: th.nn.Module) -> str:
    """The SHA-256 of a module's parameters and buffers (names and bytes): the same weights, wherever they
    were loaded from (a skill file, or the model zip that carries them), give the same digest."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def final_model_path(run_dir: Path, env_id: str) -> Path:
    """The final model of a run folder, ``<ENV>.zip`` (the zoo's name): it exists once the run is done."""
    return Path(run_dir) / f"{env_name(env_id)}.zip"


def read_yaml(path: Path) -> Any:
    """A YAML file's content; None for a missing or unreadable file."""
    try:
        return yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return None


def read_resume_state(run_dir: Path) -> dict[str, Any] | None:
    """The run's newest checkpoint as :data:`RESUME_FILE` names it (``env_steps``, ``model``,
    ``replay_buffer``, ``csv_lines``); None without one."""
    state = read_yaml(Path(run_dir) / RESUME_FILE)
    return state if isinstance(state, dict) else None


def read_evaluations(run_dir: Path) -> dict[str, np.ndarray] | None:
    """The arrays of :data:`EVALUATIONS_FILE` (``timesteps`` in env steps, ``results``, ``ep_lengths``,
    ``successes``); None for a missing, truncated or corrupt file."""
    try:
        with np.load(Path(run_dir) / EVALUATIONS_FILE) as data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, KeyError, EOFError, NotImplementedError, zipfile.BadZipFile):
        return None


def read_training_episodes(run_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The training episodes of a run folder's Monitor CSVs: the env step at which each ended (n,) and whether
    it succeeded (n,), in the order they ended; None without a Monitor CSV.

    With several envs (one CSV each), the episodes are ordered by their end time ``t`` and the cumulative sum
    of their lengths ``l`` is the env step at which each ended. A resumed run's Monitor appends to the CSV
    with ``t`` counted from its own start, so each drop of ``t`` starts a new part, ordered after the ones
    before. The episode running at a kill is not in the Monitor file, nor are its env steps: a resumed run's
    counts may lag by up to one episode (per env) for each resume.
    """
    paths = sorted(Path(run_dir).glob(f"*{MONITOR_SUFFIX}"))
    if not paths:
        return None
    parts, times, lengths, successes = [], [], [], []
    for path in paths:
        try:
            # the first line is the Monitor's JSON header, the second the CSV's
            table = pd.read_csv(path, skiprows=1)
        except pd.errors.EmptyDataError:
            continue
        except (OSError, ValueError) as err:
            raise UserError(f"{path} is an unreadable Monitor file ({err}).") from None
        if "is_success" not in table:
            raise UserError(f"{path} has no is_success column, so its episodes say nothing of success.")
        table = table.dropna(subset=["l", "t"])  # a last row the Monitor of a running run is still writing
        t = table["t"].to_numpy(dtype=np.float64)
        parts.append(np.concatenate([[0], np.cumsum(np.diff(t) < 0)]) if len(t) else np.zeros(0, np.int64))
        times.append(t)
        lengths.append(table["l"].to_numpy(dtype=np.int64))
        successes.append(table["is_success"].astype(str).str.lower().isin(("true", "1", "1.0")).to_numpy())
    if not times:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    order = np.lexsort((np.concatenate(times), np.concatenate(parts)))
    return np.cumsum(np.concatenate(lengths)[order]), np.concatenate(successes)[order]


@dataclass(frozen=True)
class RunFolder:
    """A run folder of scripts/train.py and how far it got.

    ``status``: ``"done"`` (final model saved), ``"checkpoint"`` (resumable from ``env_steps``) or ``"dead"``
    (neither: killed before its first checkpoint, or still running for the first time).
    """

    path: Path
    algo: str
    seed: int
    env: str
    status: str
    env_steps: int
    args: dict[str, Any] = field(default_factory=dict, compare=False)
    config: dict[str, Any] = field(default_factory=dict, compare=False)  # config.yml
    n_timesteps: int | None = None  # the run's budget (config.yml)
    extendable: bool = False  # done, with a checkpoint at its end that `train.py --resume -n` can continue


def read_run_folder(path: Path) -> RunFolder | None:
    """The run of ``path``; None for a folder that is no readable run folder or that the grid abandoned."""
    config = read_yaml(path / CONFIG_FILE)
    if not isinstance(config, dict) or not {"algo", "env", "seed"} <= set(config):
        return None
    if (path / ABANDONED_FILE).exists():
        return None
    args = read_yaml(path / ARGS_FILE)
    args = args if isinstance(args, dict) else {}
    state = read_resume_state(path)
    checkpoint_steps = None
    if state is not None and (path / str(state.get("model"))).is_file():
        checkpoint_steps = int(state["env_steps"])
    if final_model_path(path, config["env"]).is_file():
        status, steps = "done", latest_env_steps(path)
    elif checkpoint_steps is not None:
        status, steps = "checkpoint", checkpoint_steps
    else:
        status, steps = "dead", 0
    budget = config.get("n_timesteps", args.get("n_timesteps"))
    budget = int(budget) if isinstance(budget, (int, float)) else None
    extendable = status == "done" and budget is not None and (checkpoint_steps or -1) >= budget
    return RunFolder(
        path=path,
        algo=str(config["algo"]),
        seed=int(config["seed"]),
        env=str(config["env"]),
        status=status,
        env_steps=steps,
        args=args,
        config=config,
        n_timesteps=budget,
        extendable=extendable,
    )


def scan_runs(log_folder: str | Path, env_id: str | None = None) -> list[RunFolder]:
    """Every run folder ``log_folder/ALGO/*`` (of ``env_id``, when given) that the grid has not abandoned."""
    runs = []
    root = Path(log_folder)
    if not root.is_dir():
        return runs
    for algo_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        for path in sorted(p for p in algo_dir.iterdir() if p.is_dir()):
            run = read_run_folder(path)
            if run is not None and (env_id is None or run.env == env_id):
                runs.append(run)
    return runs


_RANK = {"done": 2, "checkpoint": 1, "dead": 0}


def best_run(runs: Sequence[RunFolder]) -> RunFolder | None:
    """The run that stands for its (algo, seed): a done one, else the furthest checkpoint, else the newest.

    Both the grid (what to resume) and the aggregation (whose curve counts) choose with this.
    """
    if not runs:
        return None

    def number(run: RunFolder) -> int:
        tail = run.path.name.rsplit("_", 1)[-1]
        return int(tail) if tail.isdigit() else -1

    return max(runs, key=lambda run: (_RANK[run.status], run.env_steps, number(run)))


def runs_by_key(runs: Sequence[RunFolder]) -> dict[tuple[str, int], list[RunFolder]]:
    """The runs grouped by (algo, seed)."""
    groups: dict[tuple[str, int], list[RunFolder]] = {}
    for run in runs:
        groups.setdefault((run.algo, run.seed), []).append(run)
    return groups


def latest_env_steps(run_dir: Path) -> int:
    """How far a run has got, in env steps: its newest checkpoint or evaluation, whichever is later."""
    state = read_resume_state(run_dir)
    steps = int(state.get("env_steps", 0)) if state is not None else 0
    evaluations = read_evaluations(run_dir)
    if evaluations is not None and "timesteps" in evaluations:
        steps = max(steps, int(evaluations["timesteps"].max(initial=0)))
    return steps
