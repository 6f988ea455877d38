"""scripts/benchmark.py on Ray with real train.py runs: a grid on a local instance, and a grid on a cluster
(`ray start --head`) that is interrupted and resumed to the records of the uninterrupted grid."""

from __future__ import annotations

import contextlib
import io
import os
import runpy
import signal
import sys
import time
from pathlib import Path

import pytest
import ray
import yaml

from sb3_skills.benchmark.ray_grid import Grid
from sb3_skills.benchmark.records import read_record, record_path

REPO = Path(__file__).resolve().parents[1]
SHORT_MAZE = "tests.short_maze:ShortPointMaze40-v0"  # evaluations of 100 env steps
RUN = "ShortPointMaze40-v0"
# Tiny runs: 100 env steps of random actions, a checkpoint, then 100 of ten updates each, evaluated at 100 and
# 200. The updates are what a run interrupted at its first checkpoint has left for the grid's SIGTERM to reach
# it: 13 s on a 2-core machine busy with two other runs (6 s with five updates, with which the
# interrupted-grid test failed once on a loaded machine).
TINY = [
    "--algos", "sac", "--env", SHORT_MAZE, "-n", "200", "--eval-freq", "100", "--eval-episodes", "1",
    "--save-freq", "100", "-params", "learning_starts:100", "buffer_size:1000", "batch_size:16",
    "gradient_steps:10", "policy_kwargs:dict(net_arch=[32, 32])",
]  # fmt: skip
PROVENANCE = ("recorded", "machine", "source", "wall_clock_s")  # how the records of one run may differ


def benchmark(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> tuple[int, str, str]:
    """scripts/benchmark.py in this process (its runs are train.py processes): exit code, stdout, stderr."""
    monkeypatch.setattr(sys, "argv", ["benchmark.py", *argv])
    monkeypatch.setenv("PYTHONPATH", str(REPO))  # the runs import this checkout, and SHORT_MAZE from it
    out, err, code = io.StringIO(), io.StringIO(), 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(str(REPO / "scripts" / "benchmark.py"), run_name="__main__")
    except SystemExit as exit_info:
        code = int(exit_info.code or 0)
    finally:
        ray.shutdown()  # in case the script left it connected
    return code, out.getvalue(), err.getvalue()


def without_provenance(path: Path) -> dict:
    return {key: value for key, value in read_record(path).items() if key not in PROVENANCE}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory, ray_head: str) -> tuple[Path, Path, int, str]:
    """Two seeds of the tiny grid on a local Ray instance of two CPUs: the log folder, the records, the exit
    code and the output. After ``ray_head``, as Ray keeps the first authentication token a process loads: so
    that it is the test session's (conftest), whichever test of this module runs first."""
    root = tmp_path_factory.mktemp("uninterrupted")
    logs, records = root / "logs", root / "runs"
    argv = [*TINY, "--seeds", "2", "--num-cpus", "2", "-f", str(logs), "--records", str(records)]
    with pytest.MonkeyPatch.context() as monkeypatch:
        code, out, _ = benchmark(argv, monkeypatch)
    return logs, records, code, out


def test_a_grid_of_two_runs_on_a_local_ray_instance(uninterrupted):
    logs, records, code, out = uninterrupted
    assert code == 0, out
    assert "2 new; on a local Ray instance, 1 CPU and 0 GPU per run" in out
    assert "start    sac seed 0 on " in out and "start    sac seed 1 on " in out
    assert "progress sac seed 1: 200/200 env steps, last evaluation at 200: success " in out
    assert "2/2 runs done, 0 failed, 0 lost, 0 interrupted" in out
    assert sorted(p.name for p in (logs / "sac").iterdir()) == [
        f"{RUN}_1",
        f"{RUN}_2",
        "seed_0.log",
        "seed_1.log",
    ]
    for seed in (0, 1):
        record = read_record(record_path(records, "sac", SHORT_MAZE, seed))
        assert record["finished"] and record["evaluations"]["env_steps"] == [100, 200]
        assert (Path(record["source"]) / f"{RUN}.zip").is_file()
        # the training episodes, from the run's Monitor CSV: two time-limited episodes of 100 env steps
        episodes = record["training_episodes"]
        assert episodes["env_steps"] == [100, 200] and len(episodes["successes"]) == 2
    assert not ray.is_initialized()  # the local instance ended with the grid


def test_an_interrupted_grid_on_a_cluster_resumes_to_the_records_of_an_uninterrupted_one(
    uninterrupted, ray_head, tmp_path, monkeypatch
):
    """`ray start --head` (the session's ``ray_head``), the grid with --address, a SIGTERM as soon as the run
    has its first checkpoint, then the same grid again (through RAY_ADDRESS), which resumes it."""
    _, reference, _, _ = uninterrupted
    logs, records = tmp_path / "logs", tmp_path / "runs"
    argv = [*TINY, "--seeds", "1", "-f", str(logs), "--records", str(records)]
    report = Grid._report

    def report_then_terminate(grid: Grid, job) -> None:
        report(grid, job)
        run = grid._run_of(job)
        if run is not None and run.status == "checkpoint":
            os.kill(os.getpid(), signal.SIGTERM)  # as `kill` would

    monkeypatch.setattr(Grid, "_report", report_then_terminate)
    code, out, err = benchmark([*argv, "--address", ray_head], monkeypatch)
    assert code == 130, out + err
    assert f"on {ray_head}" in out and "interrupted: stopping 1 running runs" in out
    assert "0/1 runs done, 0 failed, 0 lost, 1 interrupted" in err
    folder = logs / "sac" / f"{RUN}_1"
    assert (folder / "resume.yml").is_file() and not (folder / f"{RUN}.zip").exists(), (
        "the run finished first"
    )
    assert read_record(record_path(records, "sac", SHORT_MAZE, 0))["finished"] is False
    # the SIGTERM came after the checkpoint at 100, and the run saved another where it stopped
    stopped_at = yaml.safe_load((folder / "resume.yml").read_text())["env_steps"]
    assert 100 <= stopped_at < 200
    assert "interrupted: stopped after the checkpoint of" in (logs / "sac" / "seed_0.log").read_text()

    monkeypatch.setattr(Grid, "_report", report)
    monkeypatch.setenv("RAY_ADDRESS", ray_head)
    code, out, err = benchmark(argv, monkeypatch)
    assert code == 0, out + err
    assert "start    sac seed 0 on " in out and f"resume {folder} from {stopped_at} env steps" in out
    assert (folder / f"{RUN}.zip").is_file() and not (logs / "sac" / f"{RUN}_2").exists()
    assert (logs / "sac" / "seed_0.log").read_text().count("\n=== ") == 2
    resumed = without_provenance(record_path(records, "sac", SHORT_MAZE, 0))
    whole = without_provenance(record_path(reference, "sac", SHORT_MAZE, 0))
    # a stop in an episode cuts it, and the resumed run's next one ends after the budget (README: a kill)
    assert resumed.pop("training_episodes")["env_steps"] == ([100, 200] if stopped_at == 100 else [100])
    whole.pop("training_episodes")
    assert resumed == whole


def test_a_grid_stops_its_runs_at_their_checkpoints_when_its_time_is_up(tmp_path, monkeypatch):
    """--stop-after: the grid interrupts itself as SIGTERM does. Its hours are brought forward to the run's
    first checkpoint, which the waiting grid must notice without a message from the run."""
    logs, records = tmp_path / "logs", tmp_path / "runs"
    argv = [*TINY, "--seeds", "1", "--num-cpus", "1", "-f", str(logs), "--records", str(records)]
    report = Grid._report

    def report_then_time_is_up(grid: Grid, job) -> None:
        report(grid, job)
        run = grid._run_of(job)
        if run is not None and run.status == "checkpoint":
            grid.deadline = time.monotonic()

    monkeypatch.setattr(Grid, "_report", report_then_time_is_up)
    code, out, err = benchmark([*argv, "--stop-after", "1"], monkeypatch)
    assert code == 130, out + err
    assert "deadline: the time given by --stop-after is up" in out
    assert "interrupted: stopping 1 running runs" in out
    assert "0/1 runs done, 0 failed, 0 lost, 1 interrupted" in err
    folder = logs / "sac" / f"{RUN}_1"
    assert (folder / "resume.yml").is_file(), out
    assert not (folder / f"{RUN}.zip").exists(), "the run finished first"
    assert read_record(record_path(records, "sac", SHORT_MAZE, 0))["finished"] is False


def test_stop_after_must_be_a_positive_number_of_hours(tmp_path, monkeypatch):
    code, out, err = benchmark([*TINY, "-f", str(tmp_path), "--stop-after", "0"], monkeypatch)
    assert code != 0 and "--stop-after must be a positive number of hours, got 0." in out + err
    assert not tmp_path.joinpath("sac").exists()
