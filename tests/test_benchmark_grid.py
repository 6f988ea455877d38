"""The benchmark grid: what it finds in a log folder, what it runs (on Ray, with tests/fake_train.py for
train.py), resumption, failures, lost workers, interrupts."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_skills.benchmark.grid import (
    ABANDONED_FILE,
    GRID_FILE,
    GridConfig,
    describe,
    grid_lock,
    parse_seeds,
    plan_grid,
    summary,
)
from sb3_skills.benchmark.ray_grid import Grid, RayConfig
from sb3_skills.benchmark.records import read_record, record_path, update_record
from sb3_skills.benchmark.training_episodes import record_entry
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.callbacks import RESUME_FILE
from sb3_skills.experiment.run_folder import (
    latest_env_steps,
    lock_run_folder,
    new_run_folder,
    read_evaluations,
)

REPO = Path(__file__).resolve().parents[1]
MAZE = "sb3_skills/PointMaze40-v0"
RUN = "sb3_skills-PointMaze40-v0"


def grid_config(log_folder: Path, seeds=(0, 1, 2, 3), algos=("sac",), **kwargs) -> GridConfig:
    return GridConfig(
        algos=tuple(algos), seeds=tuple(seeds), log_folder=log_folder, env=MAZE,
        train_script=REPO / "tests" / "fake_train.py", n_timesteps=1000, **kwargs,
    )  # fmt: skip


def make_run(log_folder: Path, algo: str, seed: int, status: str, n_timesteps: int = 1000) -> Path:
    """A run folder as train.py leaves it: ``done`` (final model), ``checkpoint`` (resume.yml) or ``dead``."""
    folder = new_run_folder(log_folder, algo, MAZE)
    config = {"algo": algo, "env": MAZE, "seed": seed, "n_timesteps": n_timesteps}
    (folder / "config.yml").write_text(yaml.safe_dump(config))
    args = {
        "n_timesteps": n_timesteps,
        "eval_freq": 50_000,
        "eval_episodes": 10,
        "save_freq": 50_000,
        "hyperparams": [],
    }
    (folder / "args.yml").write_text(yaml.safe_dump(args))
    if status in ("checkpoint", "done"):
        (folder / "rl_model_500_steps.zip").write_bytes(b"")
        (folder / RESUME_FILE).write_text(
            yaml.safe_dump({"env_steps": 500, "model": "rl_model_500_steps.zip"})
        )
    if status == "done":
        (folder / f"{RUN}.zip").write_bytes(b"")
    return folder


def write_evaluations(folder: Path, steps: list[int], rate: float = 0.5) -> None:
    """evaluations.npz as EnvStepEvalCallback leaves it: 10 episodes per evaluation at ``steps``."""
    successes = np.array([[i < 10 * rate for i in range(10)] for _ in steps])
    np.savez(
        folder / "evaluations.npz", timesteps=np.array(steps), results=100.0 * successes,
        ep_lengths=np.full(successes.shape, 500), successes=successes,
    )  # fmt: skip


@pytest.fixture
def interrupted_grid(tmp_path):
    """A grid interrupted with seed 0 done, seed 1 at a checkpoint, seed 2 killed before its first one, seed 3
    never started."""
    logs = tmp_path / "logs"
    done = make_run(logs, "sac", 0, "done")
    checkpoint = make_run(logs, "sac", 1, "checkpoint")
    dead = make_run(logs, "sac", 2, "dead")
    make_run(logs, "spirl", 1, "done")  # another algorithm: not this grid's
    return logs, done, checkpoint, dead


def test_the_plan_of_an_interrupted_grid(interrupted_grid):
    logs, done, checkpoint, _ = interrupted_grid
    jobs = plan_grid(grid_config(logs))
    assert [(job.seed, job.action) for job in jobs] == [
        (0, "skip"),
        (1, "resume"),
        (2, "restart"),
        (3, "new"),
    ]
    assert jobs[0].folder.path == done
    resume = jobs[1].command
    assert resume[1:4] == [str(REPO / "tests" / "fake_train.py"), "--resume", str(checkpoint)]
    assert "-n" not in resume and "--seed" not in resume  # a resumed run keeps its own flags
    assert resume[resume.index("--save-freq") + 1] == "50000"  # but checkpoints as often as the grid says
    assert "from 500 env steps" in jobs[1].note and "died before its first checkpoint" in jobs[2].note
    new = jobs[3].command
    for flag, value in [
        ("--algo", "sac"),
        ("--seed", "3"),
        ("-n", "1000"),
        ("--save-freq", "50000"),
        ("-f", str(logs)),
    ]:
        assert new[new.index(flag) + 1] == value
    assert "--resume" in describe(jobs)[1]


def test_a_larger_budget_extends_the_runs_of_a_smaller_one(tmp_path):
    logs = tmp_path / "logs"
    done = make_run(logs, "sac", 0, "done", n_timesteps=500)
    checkpoint = make_run(logs, "sac", 1, "checkpoint", n_timesteps=500)
    make_run(logs, "sac", 2, "done", n_timesteps=1000)
    make_run(logs, "sac", 3, "done", n_timesteps=2000)  # beyond the grid's budget: kept as it is
    make_run(logs, "sac", 4, "done", n_timesteps=800)  # its last checkpoint, at 500, is before its end
    (make_run(logs, "sac", 5, "done", n_timesteps=500) / RESUME_FILE).unlink()  # ran without --save-freq
    jobs = plan_grid(grid_config(logs, seeds=range(6)))
    assert [job.action for job in jobs] == ["extend", "resume", "skip", "skip", "skip", "skip"]
    for job in jobs[4:]:
        assert "no checkpoint at its end to extend from" in job.note and "n_timesteps" in job.note
    assert jobs[0].command[2:4] == ["--resume", str(done)] and jobs[0].command[-2:] == ["-n", "1000"]
    assert jobs[1].command[2:4] == ["--resume", str(checkpoint)] and jobs[1].command[-2:] == ["-n", "1000"]
    assert "extend" in jobs[0].note and "to 1000 instead of 500" in jobs[1].note
    assert "kept as it is" not in jobs[0].note + jobs[1].note and "kept as it is" in jobs[3].note
    # without -n every run keeps its own budget, and a done one is done
    unbudgeted = plan_grid(dataclasses.replace(grid_config(logs, seeds=range(6)), n_timesteps=None))
    assert [job.action for job in unbudgeted] == ["skip", "resume", "skip", "skip", "skip", "skip"]
    assert "-n" not in unbudgeted[1].command and "n_timesteps" not in unbudgeted[3].note


def make_record(
    records: Path, algo: str, seed: int, reached: int, n_timesteps: int, finished: bool, training: bool = True
) -> Path:
    """A committed run record of a run folder that is not here, evaluated every 500 env steps, with a training
    episode every 100 (``training`` false: as the records made before they were kept)."""
    steps = list(range(500, reached + 1, 500))
    args = {"eval_freq": 50_000, "eval_episodes": 10, "hyperparams": []}
    record = {
        "algo": algo, "env": MAZE, "seed": seed, "n_timesteps": n_timesteps, "hyperparams": {},
        "skills": None, "trained_agent": None, "args": args, "finished": finished, "source": "elsewhere",
        "evaluations": {
            "env_steps": steps, "successes": ["0" * 10] * len(steps), "mean_return": [0.0] * len(steps)
        },
    }  # fmt: skip
    if training:
        record["training_episodes"] = record_entry(range(100, reached + 1, 100), [False] * (reached // 100))
    assert update_record(records, record)
    return record_path(records, algo, MAZE, seed)


def test_a_grid_skips_what_its_records_already_hold(tmp_path):
    """A grid continued in a fresh clone: the committed records stand for run folders made elsewhere."""
    logs, records = tmp_path / "logs", tmp_path / "runs"
    recorded = make_record(records, "sac", 0, 1000, 1000, finished=True)
    partial = make_record(records, "sac", 1, 500, 1000, finished=False)
    make_record(records, "sac", 2, 1000, 1000, finished=True)
    checkpoint = make_run(logs, "sac", 2, "checkpoint")  # a run folder here counts before a record
    make_record(records, "sac", 4, 1500, 2000, finished=False)  # an extension to 2000, stopped past 1000
    config = grid_config(logs, seeds=range(5), records=records)
    jobs = plan_grid(config)
    assert [job.action for job in jobs] == ["skip", "new", "resume", "new", "skip"]
    assert f"recorded in {recorded} (1000 env steps;" in jobs[0].note and jobs[0].folder is None
    assert f"its record {partial} stops at 500 env steps" in jobs[1].note and "--seed" in jobs[1].command
    assert jobs[2].folder.path == checkpoint and jobs[3].note == ""
    assert "save_freq" not in jobs[0].note  # checkpoints do not change what a run's evaluations mean
    longer = plan_grid(dataclasses.replace(config, n_timesteps=2000))
    assert [job.action for job in longer] == ["new", "new", "resume", "new", "new"]
    assert "stops at 1000 env steps" in longer[0].note
    other = plan_grid(dataclasses.replace(config, eval_episodes=5))
    assert other[0].action == "skip" and "eval_episodes 10 (not 5)" in other[0].note
    no_records = plan_grid(grid_config(logs, seeds=range(5)))
    assert [job.action for job in no_records] == ["new", "new", "resume", "new", "new"]
    # a record whose run folder is in another log folder of this machine: continued there, not started again
    elsewhere = make_run(tmp_path / "other_logs", "sac", 1, "checkpoint")
    record = read_record(partial)
    partial.write_text(json.dumps({**record, "source": str(elsewhere)}))
    there = plan_grid(config)[1]
    assert there.action == "skip" and f"continue it with -f {tmp_path / 'other_logs'}" in there.note


def test_a_record_made_before_the_training_episodes_is_run_again_and_replaced_once_finished(tmp_path):
    logs, records = tmp_path / "logs", tmp_path / "runs"
    old = make_record(records, "sac", 0, 1000, 1000, finished=True, training=False)
    config = grid_config(logs, seeds=(0,), records=records)
    job = plan_grid(config)[0]
    assert job.action == "new" and "--seed" in job.command
    assert f"its record {old} predates the training episodes: a new run" in job.note
    for shorter in (
        dataclasses.replace(config, n_timesteps=500),
        dataclasses.replace(config, n_timesteps=None),
    ):
        job = plan_grid(shorter)[0]  # a run to 500, or to the config's budget, might never replace it
        assert job.action == "skip" and "a grid to 1000 env steps or more runs it again" in job.note
    before = read_record(old)
    evaluations = before["evaluations"]
    rerun = {
        **before,
        "evaluations": {
            **evaluations,
            "env_steps": [*evaluations["env_steps"][:-1], 997],
        },  # before the old one's
        "training_episodes": record_entry([100, 200], [False, True]),
        "source": str(logs / "sac" / "rerun"),
    }
    past_the_end = {**rerun, "evaluations": {**evaluations, "env_steps": [500, 1003]}, "finished": False}
    assert not update_record(records, past_the_end)  # its last evaluation, still running: the old one stands
    assert update_record(records, rerun) and read_record(old) == rerun  # finished, a few env steps short
    assert plan_grid(config)[0].action == "skip"
    # the grid writes a run's record at its last evaluation, then when it ends: the end replaces it
    assert not update_record(records, past_the_end) and read_record(old) == rerun
    assert update_record(records, {**past_the_end, "seed": 1})
    path = record_path(records, "sac", MAZE, 1)
    assert (
        update_record(records, {**past_the_end, "seed": 1, "finished": True})
        and read_record(path)["finished"]
    )


def test_one_grid_at_a_time_per_folder(tmp_path):
    logs = tmp_path / "logs"
    unreachable = RayConfig(address="127.0.0.1:1")  # refused before Ray is asked
    with grid_lock(logs), pytest.raises(UserError, match="Another benchmark.py"):
        Grid(grid_config(logs, seeds=(0,)), unreachable, out=io.StringIO()).run()
    with pytest.raises(UserError, match="No Ray cluster answers at 127.0.0.1:1 "):  # free again
        Grid(grid_config(logs, seeds=(0,)), unreachable, out=io.StringIO()).run()


def test_a_grid_whose_time_is_up_before_it_starts_marks_its_runs_interrupted_and_starts_nothing(tmp_path):
    """A later wave of --stop-after's grid: no lock taken, no Ray asked (the address is unreachable)."""
    logs = tmp_path / "logs"
    config = grid_config(logs, seeds=(0, 1))
    grid = Grid(config, RayConfig(address="127.0.0.1:1"), out=io.StringIO(), deadline=time.monotonic())
    with pytest.raises(KeyboardInterrupt):
        grid.run()
    assert [job.result for job in grid.plan] == ["interrupted", "interrupted"]
    assert summary(grid.plan)[0][0] == "0/2 runs done, 0 failed, 0 lost, 2 interrupted"
    assert not logs.exists()


def test_the_grid_leaves_alone_the_run_folders_being_written(tmp_path):
    logs, records = tmp_path / "logs", tmp_path / "runs"
    checkpoint = make_run(logs, "sac", 0, "checkpoint")
    first_stretch = make_run(logs, "sac", 1, "dead")  # no checkpoint yet: it looks dead
    done = make_run(logs, "sac", 2, "done")
    config = grid_config(logs, seeds=range(3))
    this_process = f"pid {os.getpid()} on {socket.gethostname()}"
    holder = re.escape(this_process)
    for folder, seed in ((checkpoint, 0), (first_stretch, 1)):
        with lock_run_folder(folder), pytest.raises(UserError) as err:
            plan_grid(config)
        assert re.fullmatch(
            f"The run folder {re.escape(str(folder))} of sac seed {seed} is being written by {holder}; "
            "wait for that run to end, or end it, before running the grid.",
            str(err.value),
        )
        with lock_run_folder(folder):  # a dry run shows the plan, and says which folder is held
            jobs = {job.seed: job for job in plan_grid(config, refuse_held=False)}
        assert [job.action for job in jobs.values()] == ["resume", "restart", "skip"]
        assert jobs[seed].note.endswith(
            f"[{folder} is being written by {this_process} now: the grid refuses to start until it ends]"
        )
        assert "being written" not in jobs[2].note
    with lock_run_folder(done):  # to be skipped, not touched
        assert [job.action for job in plan_grid(config)] == ["resume", "restart", "skip"]
    # a record whose run folder, on this machine, is in its first stretch: not started again beside it
    elsewhere = make_run(tmp_path / "other_logs", "sac", 3, "dead")
    path = make_record(records, "sac", 3, 500, 1000, finished=False)
    path.write_text(json.dumps({**read_record(path), "source": str(elsewhere)}))
    with lock_run_folder(elsewhere), pytest.raises(UserError, match=f"{elsewhere} of sac seed 3 is being"):
        plan_grid(grid_config(logs, seeds=(3,), records=records))
    assert plan_grid(grid_config(logs, seeds=(3,), records=records))[0].action == "new"


def test_a_half_written_evaluations_file_reads_as_none_and_progress_falls_back_to_the_checkpoint(tmp_path):
    folder = make_run(tmp_path / "logs", "sac", 0, "checkpoint")
    write_evaluations(folder, [400, 800])
    assert latest_env_steps(folder) == 800
    whole = (folder / "evaluations.npz").read_bytes()
    for cut in (len(whole) // 3, len(whole) - 5):  # cut in the middle, then just short of the end
        (folder / "evaluations.npz").write_bytes(whole[:cut])
        assert read_evaluations(folder) is None
        assert latest_env_steps(folder) == 500


def test_seeds_and_flags():
    assert parse_seeds(["5"]) == [0, 1, 2, 3, 4]
    assert parse_seeds(["0", "3", "7-9"]) == [0, 3, 7, 8, 9]
    assert parse_seeds(["3-3"]) == [3]
    for bad in (["x"], ["2-a"], ["1", "1"], ["0"]):
        with pytest.raises(UserError, match="--seeds"):
            parse_seeds(bad)
    for kwargs, flag in [
        ({"cpus_per_run": 0}, "--cpus-per-run"),
        ({"gpus_per_run": -1}, "--gpus-per-run"),
        ({"num_cpus": 0}, "--num-cpus"),
        ({"num_cpus": 2, "address": "127.0.0.1:6379"}, "--num-cpus sizes a local Ray instance"),
    ]:
        with pytest.raises(UserError, match=flag):
            RayConfig(**kwargs)


# --- on Ray, with tests/fake_train.py as train.py --------------------------------------------------------


def on_ray(config: GridConfig, address: str, out: io.StringIO | None = None, **kwargs) -> Grid:
    """The grid of ``config`` on the cluster at ``address`` (the session's ``ray_head``)."""
    return Grid(config, RayConfig(address=address, **kwargs), out=out if out is not None else io.StringIO())


def launched(logs: Path, seed: int) -> list[str]:
    """The commands the grid ran for sac ``seed``, from its log's headers ("=== time on host: command")."""
    log = logs / "sac" / f"seed_{seed}.log"
    lines = log.read_text().splitlines() if log.is_file() else []
    return [line.partition(": ")[2] for line in lines if line.startswith("=== ")]


def ends(pid_file: Path, within: float = 30.0) -> bool:
    """Whether the process of ``pid_file`` ends (or is left a zombie) within ``within`` seconds; killed if
    not."""
    pid = int(pid_file.read_text())
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] in ("Z", "X"):
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)
    return False


def test_a_grid_on_ray_resumes_restarts_extends_and_records_its_runs(interrupted_grid, ray_head):
    logs, _, checkpoint, dead = interrupted_grid
    extended = make_run(logs, "sac", 4, "done", n_timesteps=500)  # its last checkpoint is its end
    records = logs.parent / "runs"
    recorded = make_record(records, "sac", 5, 1000, 1000, finished=True)  # run elsewhere
    partial = make_record(records, "sac", 1, 500, 1000, finished=False)  # seed 1's folder, as it was
    config = grid_config(logs, seeds=range(6), records=records)
    out = io.StringIO()
    jobs = on_ray(config, ray_head, out).run()
    assert [job.action for job in jobs] == ["skip", "resume", "restart", "new", "extend", "skip"]
    assert [job.result for job in jobs] == ["done"] * 6
    assert launched(logs, 0) == launched(logs, 5) == []
    assert f"--resume {checkpoint} " in launched(logs, 1)[0] and "--seed" not in launched(logs, 1)[0]
    assert f"--resume {extended} " in launched(logs, 4)[0] and launched(logs, 4)[0].endswith(" -n 1000")
    assert (checkpoint / f"{RUN}.zip").is_file()  # continued in its own folder
    assert (dead / ABANDONED_FILE).is_file() and not (dead / f"{RUN}.zip").exists()
    restarted = jobs[2].folder.path
    assert restarted != dead and (restarted / f"{RUN}.zip").is_file()
    text = out.getvalue()
    assert "2 done already, 1 to resume, 1 to extend, 1 to restart, 1 new; on 127.0.0.1:" in text
    assert "start    sac seed 1 on " in text and ": resume" in text
    # a line per report that says something new (the run may be further than its report when it is read)
    progress = re.findall(r"progress sac seed 3: (.*)", text)
    assert progress and len(set(progress)) == len(progress)
    assert progress[-1] == "1000/1000 env steps, last evaluation at 1000: success 0.50, return 50.00"
    assert "done     sac seed 3 in " in text
    assert len(yaml.safe_load((logs / GRID_FILE).read_text())) == 1
    # each run's record was written: the partial one replaced, the one from elsewhere kept
    assert read_record(partial)["finished"] and read_record(partial)["source"] == str(checkpoint)
    assert read_record(record_path(records, "sac", MAZE, 4))["n_timesteps"] == 1000
    assert read_record(recorded)["source"] == "elsewhere"
    lines, ok = summary(jobs)
    assert ok and lines[0] == "6/6 runs done, 0 failed, 0 lost, 0 interrupted" and len(lines) == 5
    assert lines[1].split()[:4] == ["sac", "seed", "1", "done"] and "1000/1000 env steps" in lines[1]
    # the same grid again has nothing to run, and so asks nothing of Ray
    again = Grid(config, RayConfig(address="127.0.0.1:1"), out=io.StringIO()).run()
    assert [job.action for job in again] == ["skip"] * 6
    assert summary(again) == (["6/6 runs done, 0 failed, 0 lost, 0 interrupted"], True)


def test_failed_and_lost_runs_are_said_at_the_end_and_the_next_call_resumes_them(tmp_path, ray_head):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "outcomes.yml").write_text(yaml.safe_dump({0: "fail", 1: "lost"}))
    config = grid_config(logs, seeds=(0, 1, 2))
    with pytest.raises(UserError, match="No node of the Ray cluster has 1 CPU and 0.5 GPU for a run"):
        on_ray(config, ray_head, gpus_per_run=0.5).run()
    out = io.StringIO()
    jobs = on_ray(config, ray_head, out).run()
    assert [job.result for job in jobs] == ["failed", "lost", "done"]
    assert jobs[0].returncode == 2 and "error: Training stopped: critic_loss became nan" in jobs[0].message
    assert jobs[0].message.startswith("sac seed 0 failed: exit 2: ") and "seed_0.log" in jobs[0].message
    assert jobs[1].message.startswith("sac seed 1 was lost with its Ray worker (")
    assert jobs[1].message.endswith("; the same command resumes it from its checkpoint of 500 env steps.")
    assert "FAILED   sac seed 0" in out.getvalue() and "LOST     sac seed 1" in out.getvalue()
    lines, ok = summary(jobs)
    assert not ok and lines[0] == "1/3 runs done, 1 failed, 1 lost, 0 interrupted"
    assert lines[-3:-1] == [jobs[0].message, jobs[1].message] and lines[-1].startswith("Run the same command")
    assert ends(logs / "pids" / "1")  # the kernel ended the lost run with its worker
    assert [job.action for job in plan_grid(config)] == ["resume", "resume", "skip"]
    (logs / "outcomes.yml").unlink()
    assert [job.result for job in on_ray(config, ray_head).run()] == ["done"] * 3


def started_seeds(reports: list[int]) -> set[int]:
    """The seeds that reported twice: their evaluation and their checkpoint."""
    return {seed for seed in reports if reports.count(seed) == 2}


class EndedStream:
    """A cancelled task's stream as Ray shows it: ended, and ready to ``ray.wait``, whether or not its task's
    return ever comes; ``next()`` before the return waits for it (here: fails), after it gives the rest."""

    def __init__(self, messages: list, returns: bool) -> None:
        self.messages, self.returns = messages, returns
        self.return_ref = object()

    def completed(self) -> object:
        return self.return_ref

    def __iter__(self) -> EndedStream:
        return self

    def __next__(self) -> object:
        if not self.returns:
            raise AssertionError("next() on this stream waits for a return that never comes")
        if not self.messages:
            raise StopIteration
        return self.messages.pop(0)


def test_an_interrupt_gives_up_at_its_deadline_on_a_task_that_never_returns(tmp_path, monkeypatch):
    from ray.exceptions import TaskCancelledError

    from sb3_skills.benchmark import ray_grid

    logs = tmp_path / "logs"
    make_run(logs, "sac", 0, "done")  # seed 0 finished just before the interrupt
    cancelled = object()  # a stream's last item once the cancel reached its task
    streams = [
        EndedStream([("report",), ("exit", 0)], returns=True),
        EndedStream([("report",), cancelled], returns=True),  # seed 1 stopped at the cancel
        EndedStream([], returns=False),  # seed 2's task never returns
    ]
    ready_to_wait = {**dict.fromkeys(streams, True), **{s.return_ref: s.returns for s in streams}}
    waits = []

    def wait(refs, *, num_returns=1, timeout=None, fetch_local=True):
        waits.append(timeout)
        assert len(waits) < 20, "the interrupt went on waiting past its deadline"
        ready = [ref for ref in refs if ready_to_wait[ref]][:num_returns]
        if not ready:
            time.sleep(timeout)
        return ready, [ref for ref in refs if ref not in ready]

    def get(message):
        if message is cancelled:
            raise TaskCancelledError()
        return message

    monkeypatch.setattr(ray_grid.ray, "wait", wait)
    monkeypatch.setattr(ray_grid.ray, "get", get)
    monkeypatch.setattr(ray_grid.ray, "cancel", lambda ref: None)
    monkeypatch.setattr(ray_grid, "STOP_WAIT_S", 1.0)
    out = io.StringIO()
    grid = Grid(grid_config(logs, seeds=(0, 1, 2)), out=out)
    for job in grid.plan:
        job.result, job.started = "running", time.monotonic()
    started = time.monotonic()
    grid._interrupt(dict(zip(streams, grid.plan)))
    assert time.monotonic() - started >= ray_grid.STOP_WAIT_S  # it waited for seed 2 to the deadline
    assert [job.result for job in grid.plan] == ["done", "interrupted", "interrupted"]
    assert "interrupted: stopping 3 running runs" in out.getvalue()


def test_an_interrupt_stops_the_runs_at_their_checkpoints_and_records_them(tmp_path, ray_head):
    logs, records = tmp_path / "logs", tmp_path / "runs"
    logs.mkdir()
    (logs / "outcomes.yml").write_text(yaml.safe_dump({0: "hang", 1: "hang", 2: "hang"}))
    config = grid_config(logs, seeds=(0, 1, 2), records=records)
    out = io.StringIO()
    grid = on_ray(config, ray_head, out)  # two CPUs: two runs at a time, the third waits
    report, reports = grid._report, []

    def report_then_interrupt(job):
        report(job)
        reports.append(job.seed)
        if len(started_seeds(reports)) == 2:
            for seed in started_seeds(reports):  # written again when the grid stops
                record_path(records, "sac", MAZE, seed).unlink()
            os.kill(os.getpid(), signal.SIGTERM)  # as `kill` would

    grid._report = report_then_interrupt
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        grid.run()
    assert signal.getsignal(signal.SIGTERM) is handler
    assert "interrupted: stopping 2 running runs" in out.getvalue()
    assert [job.result for job in grid.plan] == ["interrupted"] * 3
    for seed in started_seeds(reports):
        assert ends(logs / "pids" / str(seed))  # stopped by the task, not left to the end of its sleep
        record = read_record(record_path(records, "sac", MAZE, seed))
        assert record["finished"] is False and record["evaluations"]["env_steps"] == [500]
    lines, ok = summary(grid.plan)
    assert not ok and lines[0] == "0/3 runs done, 0 failed, 0 lost, 3 interrupted"
    (logs / "outcomes.yml").unlink()
    jobs = on_ray(config, ray_head).run()
    assert sorted(job.action for job in jobs) == ["new", "resume", "resume"]
    assert [job.result for job in jobs] == ["done"] * 3
