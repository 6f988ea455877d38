"""Run records: one small committed JSON per (algo, env, seed) with a run's evaluations and how it was made.

A run folder (checkpoints, replay buffer, TensorBoard) stays on the machine that made it; its record goes to
``benchmarks/runs/ALGO/ENV_seed_S.json`` and is committed. The aggregation reads the records, so a grid run
in parts on different machines or days, whose earlier run folders are gone, still aggregates over every run;
and the grid skips a run whose record already reaches the budget. A record is replaced only by a run of the
same configuration that got at least as far (:func:`update_record`, the one place records are written).

A record holds: ``algo``, ``env``, ``seed``, ``n_timesteps`` (the run's budget), ``hyperparams`` (config.yml's
merged ones), ``skills`` (the skill checkpoint's file name) and ``skills_sha256`` (of their weights),
``trained_agent`` (train.py ``-i``), ``args`` (train.py's flags that shape the evaluations), ``evaluations``
(``env_steps``; ``successes``, one string of 0 and 1 per evaluation, one character per episode;
``mean_return``), ``training_episodes`` (``env_steps``, at which each training episode ended, and
``successes``, one character per episode, from the run folder's Monitor CSVs; records made before they were
kept have none), ``finished``, ``wall_clock_s``, ``machine``, ``source`` (the run folder it came from) and
``recorded`` (when).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_skills.benchmark.machine import machine_description
from sb3_skills.benchmark.training_episodes import record_entry
from sb3_skills.common.errors import UserError
from sb3_skills.common.files import atomic_write_bytes
from sb3_skills.experiment.run_folder import EVALUATIONS_FILE, RunFolder, env_name, read_training_episodes

RECORDS_FOLDER = Path("benchmarks/runs")
# train.py flags that change what a run's evaluations mean; the others (device, threads, checkpoints) do not
RECORDED_ARGS = ("eval_freq", "eval_episodes", "hyperparams")
# what makes two runs of one algorithm comparable; the budget is not part of it: a longer run of the same
# configuration extends a shorter one
CONFIGURATION = ("env", "skills", "trained_agent", "hyperparams", "args")
_KEYS = ("algo", "env", "seed", "n_timesteps", "finished", *CONFIGURATION, "evaluations")
# fields that say when and where a record was made, not what the run did
_PROVENANCE = ("recorded", "machine", "source")
LOCK_FILE = ".lock"


def record_path(records: Path, algo: str, env: str, seed: int) -> Path:
    """Where the record of (``algo``, ``env``, ``seed``) lives under the records folder."""
    return Path(records) / algo / f"{env_name(env)}_seed_{seed}.json"


def wall_clock_seconds(folder: Path) -> float | None:
    """Training time of a run from ``time/time_elapsed`` of its progress CSVs (one per start or resume).

    SB3 restarts that clock at each ``learn``, so the run's time is the sum of each CSV's last value; the
    minutes between a killed run's last checkpoint and the kill are not counted.
    """
    total, found = 0.0, False
    for path in sorted(folder.glob("progress*.csv")):
        try:
            column = pd.read_csv(path, usecols=["time/time_elapsed"])["time/time_elapsed"].dropna()
        except (ValueError, OSError, pd.errors.EmptyDataError):
            continue
        if len(column):
            total, found = total + float(column.iloc[-1]), True
    return total if found else None


def record_of_run(run: RunFolder) -> dict[str, Any] | None:
    """The record of a run folder with evaluations (None without them), made on this machine."""
    path = run.path / EVALUATIONS_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            if "successes" not in data:
                raise UserError(
                    f"{path} has no success flags: the run's env reported no `is_success`, so its "
                    "evaluations say nothing of success."
                )
            steps, successes, returns = data["timesteps"], data["successes"], data["results"]
    except (OSError, ValueError, KeyError) as err:
        raise UserError(f"{path} is unreadable ({err}).") from None
    config = run.config
    skills = config.get("skills")
    record: dict[str, Any] = {
        "algo": run.algo,
        "env": run.env,
        "seed": run.seed,
        "n_timesteps": run.n_timesteps,
        "hyperparams": config.get("hyperparams", {}),
        "skills": Path(skills).name if skills else None,
        "skills_sha256": config.get("skills_sha256"),
        "trained_agent": config.get("trained_agent"),
        "args": {key: run.args.get(key) for key in RECORDED_ARGS},
        "evaluations": {
            "env_steps": [int(s) for s in steps],
            "successes": ["".join("1" if x else "0" for x in np.ravel(row)) for row in successes],
            "mean_return": [round(float(np.mean(row)), 3) for row in returns],
        },
    }
    training = read_training_episodes(run.path)
    if training is not None:  # a run folder without its Monitor CSV gives a record like those made before
        record["training_episodes"] = record_entry(*training)
    return {
        **record,
        "finished": run.status == "done",
        "wall_clock_s": wall_clock_seconds(run.path),
        "machine": machine_description(),
        "source": str(run.path),
        "recorded": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def read_record(path: Path) -> dict[str, Any]:
    """A record file, checked; a corrupt or foreign file is an error naming it."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"{path} is not a readable run record ({err}).") from None
    missing = [key for key in _KEYS if not isinstance(record, dict) or key not in record]
    if missing:
        raise UserError(f"{path} is not a run record: it has no {', '.join(missing)}.")
    evaluations = record["evaluations"]
    lists = ("env_steps", "successes", "mean_return")
    if not isinstance(evaluations, dict) or not all(isinstance(evaluations.get(k), list) for k in lists):
        raise UserError(f"{path} is a corrupt run record: its evaluations lack {', '.join(lists)}.")
    if len({len(evaluations[k]) for k in lists}) != 1:
        raise UserError(f"{path} is a corrupt run record: its evaluations' lists differ in length.")
    training = record.get("training_episodes")
    if training is not None and not (
        isinstance(training, dict)
        and isinstance(training.get("env_steps"), list)
        and isinstance(training.get("successes"), str)
        and len(training["env_steps"]) == len(training["successes"])
    ):
        raise UserError(
            f"{path} is a corrupt run record: its training_episodes lack env_steps and successes of one "
            "length."
        )
    return record


def load_records(
    records: Path, env_id: str | None = None
) -> dict[tuple[str, int], tuple[Path, dict[str, Any]]]:
    """Every record under ``records`` (of ``env_id``, when given), by (algo, seed); a file whose name is not
    its record's (a copy, say, that would stand for another run) is an error."""
    found: dict[tuple[str, int], tuple[Path, dict[str, Any]]] = {}
    for path in sorted(Path(records).glob("*/*.json")):
        record = read_record(path)
        expected = record_path(records, record["algo"], record["env"], int(record["seed"]))
        if path != expected:
            raise UserError(f"{path} holds the record of {expected}; rename or delete it.")
        if env_id is None or record["env"] == env_id:
            found[record["algo"], int(record["seed"])] = (path, record)
    return found


def env_steps_reached(record: dict[str, Any]) -> int:
    """The record's last evaluation, in env steps."""
    return max(record["evaluations"]["env_steps"], default=0)


def progress(record: dict[str, Any]) -> int:
    """How far the record's run got, in env steps: its last evaluation, but at most its budget (two runs to
    one budget evaluate last a few env steps apart, past it, as the last skill's steps run out), and its
    budget once it has finished."""
    budget = record["n_timesteps"]
    if budget is None:
        return env_steps_reached(record)
    return int(budget) if record["finished"] else min(env_steps_reached(record), int(budget))


def configuration_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """What differs between two records' configurations (:data:`CONFIGURATION`), as ``"key a (not b)"``."""
    differences = []
    for key in ("env", "skills", "trained_agent"):
        if a.get(key) != b.get(key):
            differences.append(f"{key} {a.get(key)!r} (not {b.get(key)!r})")
    if a.get("skills_sha256") and b.get("skills_sha256") and a["skills_sha256"] != b["skills_sha256"]:
        differences.append(f"other skills of the same name {a['skills']!r} (their SHA-256 differs)")
    for group in ("hyperparams", "args"):
        for key in sorted(set(a[group]) | set(b[group])):
            if a[group].get(key) != b[group].get(key):
                differences.append(f"{key} {a[group].get(key)!r} (not {b[group].get(key)!r})")
    return differences


def supersedes(record: dict[str, Any], committed: dict[str, Any], committed_path: Path) -> bool:
    """Whether a run folder's ``record`` replaces the ``committed`` one of its (algo, seed): when it got
    further (:func:`progress`), or as far without losing the end of the run or the training episodes (so a
    run recorded again, or run again to the same budget and finished, adds them to a record made before they
    were kept). A run resumed from a checkpoint before its record's last training episodes (the env steps
    after the checkpoint are run again) replaces it only once it has run as far. Runs of other configurations
    are an error: their curves do not belong to one grid."""
    differences = configuration_differences(record, committed)
    if differences:
        raise UserError(
            f"{record['source']} differs from its committed record {committed_path} in "
            f"{', '.join(differences)}; delete the record to replace it, or pass --records none."
        )
    reached, committed_reached = progress(record), progress(committed)
    if reached != committed_reached:
        return reached > committed_reached
    loses_end = committed["finished"] and not record["finished"]
    loses_training = "training_episodes" in committed and (
        "training_episodes" not in record
        or (not record["finished"] and _last_training_episode(record) < _last_training_episode(committed))
    )
    return not (loses_end or loses_training)


def _last_training_episode(record: dict[str, Any]) -> int:
    """The env step at which the record's last training episode ended (0 without any)."""
    return max(record.get("training_episodes", {}).get("env_steps", []), default=0)


@contextlib.contextmanager
def _records_lock(records: Path) -> Iterator[None]:
    """An flock on the records folder: the grid and scripts/aggregate.py may update one record at once."""
    records.mkdir(parents=True, exist_ok=True)
    fd = os.open(records / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def update_record(records: Path, record: dict[str, Any]) -> bool:
    """Writes a run folder's ``record`` under ``records`` unless the one there stands (:func:`supersedes`) or
    says the same with other provenance; returns whether it wrote. Atomic, one writer at a time, one
    evaluation per line."""
    path = record_path(records, record["algo"], record["env"], int(record["seed"]))
    with _records_lock(Path(records)):
        if path.is_file():
            committed = read_record(path)
            if not supersedes(record, committed, path):
                return False
            if _without_provenance(committed) == _without_provenance(record):
                return False
        atomic_write_bytes(path, (json.dumps(record, indent=1) + "\n").encode())
    return True


def _without_provenance(record: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in record.items() if key not in _PROVENANCE}
