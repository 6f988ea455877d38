"""The grid on Ray: every run of :func:`~sb3_skills.benchmark.grid.plan_grid` as a Ray task, on this machine
or on a cluster.

Ray schedules the runs by the resources each asks for (``--cpus-per-run``, ``--gpus-per-run``, fractions
allowed). With no address (scripts/benchmark.py: no ``--address`` and no ``RAY_ADDRESS``)
:func:`ray_session` starts a local instance of this machine's cores (or ``--num-cpus``), which ends with
the grid; with ``--address HOST:PORT`` it joins a running cluster (``ray start --head`` on one machine,
``ray start --address HOST:PORT`` on the others). Ray's dashboard and usage statistics stay off, and the
runs' output goes to their log files, not to the driver.

**A task runs train.py in a subprocess** (:func:`~sb3_skills.benchmark.run_task.run_command`) rather than
calling :func:`~sb3_skills.experiment.train.train` in the worker: a run is then exactly the command a user
would start by hand (the one ``--dry-run`` shows, and the run folder's ``command.txt``); each run has a
process of its own for torch's threads, seeds and memory, which a reused worker would carry from one run to
the next; a cancel or a SIGTERM stops the run at its next rollout boundary, after a checkpoint, which is all
``--resume`` needs; and a crash of a run is its exit code, not a lost worker. The task reads the run's
output and sends a report at each evaluation and checkpoint, at which the grid prints a line (when the run
got further) and writes the run's record.

**Interrupting the grid** (Ctrl-C, SIGTERM, or its ``deadline``: ``--stop-after``) cancels the tasks; each
sends its run SIGTERM, and the run stops after a checkpoint. The runs on the grid's own host are sent SIGTERM
directly as well, as a cancel does not always reach a task that waits on its run's output. A run whose worker
dies (a lost node, a killed worker: the kernel then sends its train.py SIGTERM) is reported as ``lost`` in one
sentence at the end; Ray does not retry it, as a retry of a new run would start a second run folder, and the
next call resumes it from its checkpoint.

**On a cluster**, every node must see the grid's working directory at the same path, with the checkout,
its virtual environment and the log folder: a shared filesystem (NFS, say), from which the grid is
started. A task runs its command in that directory on whichever node Ray chose, so its run folder and log
file land in the shared log folder, where the driver, on the machine that started the grid, reads them to
print progress and to write the run records (``--records``) as on one machine (docs/grid_on_ray.md).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import IO, Any

from sb3_skills.benchmark import run_task
from sb3_skills.benchmark.grid import (
    GridConfig,
    Job,
    duration,
    grid_lock,
    mark_abandoned,
    plan_grid,
    record_invocation,
)
from sb3_skills.benchmark.records import record_of_run, update_record
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.callbacks import CHECKPOINT_LINE, EVALUATION_LINE
from sb3_skills.experiment.run_folder import (
    RunFolder,
    best_run,
    latest_env_steps,
    read_evaluations,
    runs_by_key,
    scan_runs,
)

try:
    import ray
    from ray import cloudpickle
    from ray.exceptions import RayError, RayTaskError
except ImportError:  # the `benchmark` extra
    ray = None

INSTALL = 'pip install -e ".[benchmark]"'
CONNECT_TIMEOUT_S = 10.0
STOP_WAIT_S = 120.0  # how long an interrupted grid waits for its runs to stop before it leaves them to Ray
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass(frozen=True)
class RayConfig:
    """Where the runs go and what each takes."""

    address: str | None = None  # a running cluster's (HOST:PORT); None: a local instance
    num_cpus: int | None = None  # CPUs of the local instance (None: every core)
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0

    def __post_init__(self) -> None:
        if self.cpus_per_run <= 0:
            raise UserError(f"--cpus-per-run must be positive, got {self.cpus_per_run:g}.")
        if self.gpus_per_run < 0:
            raise UserError(f"--gpus-per-run must be 0 or more, got {self.gpus_per_run:g}.")
        if self.num_cpus is not None and self.num_cpus < 1:
            raise UserError(f"--num-cpus must be at least 1, got {self.num_cpus}.")
        if self.num_cpus is not None and self.address is not None:
            raise UserError(
                f"--num-cpus sizes a local Ray instance; the cluster at {self.address} has its own CPUs."
            )


def check_address(address: str) -> None:
    """Refuses an address where nothing listens: Ray would wait for a cluster there forever."""
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    if not port.isdigit():
        return  # "auto" and the like: Ray finds the cluster
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise UserError(
            f"No Ray cluster answers at {address} ({err.strerror or err}); start one there with `ray start "
            "--head`, or leave out --address (and RAY_ADDRESS) for a local instance."
        ) from None


@contextlib.contextmanager
def ray_session(config: RayConfig) -> Iterator[None]:
    """Starts a local Ray instance, or joins the cluster at ``config.address``, and leaves it at the end (a
    local instance ends, and with it every worker it still had)."""
    if ray is None:
        raise UserError(f"The grid runs on Ray, which is not installed: {INSTALL}.")
    if config.address is not None:
        check_address(config.address)
    else:
        # Ray starts its workers at niceness 15, and a run inherits it from its worker: on a machine with
        # other work the runs then got a third of what a train.py started by hand gets (measured: 31 % of a
        # core each beside one process at niceness 0). A local instance's runs get the user's priority; a
        # cluster's workers have whatever its nodes were started with (docs/grid_on_ray.md).
        os.environ.setdefault("RAY_worker_niceness", "0")
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(
        address=config.address or "local",  # "local": a new instance, never one found on this machine
        num_cpus=config.num_cpus,
        include_dashboard=False,
        log_to_driver=False,  # each run's output goes to its log file
        logging_level=logging.WARNING,  # no Ray banner between the grid's lines
    )
    try:
        yield
    finally:
        ray.shutdown()


def check_resources(config: RayConfig) -> None:
    """Refuses a grid whose runs fit on no node: Ray would wait for such a node forever."""
    nodes = [node["Resources"] for node in ray.nodes() if node["Alive"]]
    cpus, gpus = config.cpus_per_run, config.gpus_per_run
    if not any(r.get("CPU", 0) >= cpus and r.get("GPU", 0) >= gpus for r in nodes):
        have = "; ".join(f"{r.get('CPU', 0):g} CPU and {r.get('GPU', 0):g} GPU" for r in nodes)
        raise UserError(
            f"No node of the Ray cluster has {cpus:g} CPU and {gpus:g} GPU for a run (--cpus-per-run, "
            f"--gpus-per-run); its nodes have {have or 'nothing'}."
        )


def _reason(err: Exception) -> str:
    """The first line of a Ray error, without Ray's colours; the task's own error for a failed task."""
    if isinstance(err, RayTaskError) and err.cause is not None:
        err = err.cause
    lines = [line.strip() for line in _ANSI.sub("", str(err)).splitlines()]
    return next((line for line in lines if line and not line.startswith("ray::")), type(err).__name__)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _alive(pid: int) -> bool:
    with contextlib.suppress(ProcessLookupError, PermissionError):  # gone, or its pid reused by another user
        os.kill(pid, 0)
        return True
    return False


class Grid:
    """Runs the jobs of :func:`plan_grid` as Ray tasks and reports their progress.

    :param config: the grid
    :param ray_config: where the runs go and what each takes
    :param out: where progress goes (default: stdout)
    :param stages: grids on ``config``'s log folder and records whose runs are all different (a wave of
        :mod:`sb3_skills.benchmark.stages`), planned and queued in this order instead of ``config``'s
    :param deadline: a :func:`time.monotonic` time to interrupt itself at, as Ctrl-C does (None: never)
    """

    def __init__(
        self,
        config: GridConfig,
        ray_config: RayConfig | None = None,
        out: IO[str] | None = None,
        stages: Sequence[GridConfig] | None = None,
        deadline: float | None = None,
    ) -> None:
        self.config = config
        self.deadline = deadline
        self.ray_config = ray_config or RayConfig()
        self.out = out or sys.stdout
        self.plan = [job for stage in stages or [config] for job in plan_grid(stage)]
        if len({(job.algo, job.seed) for job in self.plan}) < len(self.plan):
            raise ValueError(
                "The stages of a wave must have different runs (see sb3_skills.benchmark.stages)."
            )
        self._processes: dict[str, tuple[str, int]] = {}  # each started run's host and pid

    def say(self, text: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", file=self.out, flush=True)

    def counts(self) -> str:
        results = [job.result for job in self.plan]
        present = [r for r in ("done", "running", "pending", "failed", "lost") if r in results]
        return ", ".join(f"{results.count(r)} {r}" for r in present)

    def run(self) -> list[Job]:
        """Runs every job that needs running; returns the jobs (``result`` says how each went).

        Ctrl-C or SIGTERM stops the running runs (each after a checkpoint) and raises
        KeyboardInterrupt with the rest marked ``interrupted``; running the same grid again takes them up.
        """
        to_run = [job for job in self.plan if job.action != "skip"]
        for job in self.plan:
            if job.action == "skip":
                job.result = "done"
        actions = [job.action for job in to_run]
        where = self.ray_config.address or "a local Ray instance"
        self.say(
            f"{len(self.plan)} runs: {len(self.plan) - len(to_run)} done already, "
            f"{actions.count('resume')} to resume, {actions.count('extend')} to extend, "
            f"{actions.count('restart')} to restart, {actions.count('new')} new; on {where}, "
            f"{self.ray_config.cpus_per_run:g} CPU and {self.ray_config.gpus_per_run:g} GPU per run"
            + (f"; run records in {self.config.records}" if self.config.records is not None else "")
        )
        if not to_run:
            return self.plan
        previous = signal.getsignal(signal.SIGTERM)
        try:
            self._time_left()  # a later wave of a grid whose time is up starts nothing
            with grid_lock(self.config.log_folder), ray_session(self.ray_config):
                check_resources(self.ray_config)
                record_invocation(self.config.log_folder, getattr(sys, "orig_argv", sys.argv))
                signal.signal(signal.SIGTERM, _raise_interrupt)  # after ray.init, which sets its own
                self._run_tasks(to_run)
        except KeyboardInterrupt:  # the runs it had not started are interrupted too
            for job in (job for job in to_run if job.result == "pending"):
                job.result = "interrupted"
            raise
        finally:
            signal.signal(signal.SIGTERM, previous)
        return self.plan

    def _run_tasks(self, to_run: list[Job]) -> None:
        cloudpickle.register_pickle_by_value(run_task)
        task = ray.remote(run_task.run_command).options(
            num_cpus=self.ray_config.cpus_per_run,
            num_gpus=self.ray_config.gpus_per_run,
            max_retries=0,  # see the module's docstring: the next call resumes a lost run
        )
        running = {}
        for job in to_run:
            mark_abandoned(job)
            log_path = str(job.log_path(self.config.log_folder))
            running[task.remote(job.command, os.getcwd(), log_path, (EVALUATION_LINE, CHECKPOINT_LINE))] = job
        try:
            while running:
                # Ctrl-C and SIGTERM end the wait, and so does the deadline
                ready, _ = ray.wait(list(running), num_returns=1, timeout=self._time_left())
                for gen in ready:
                    if not self._take_message(running[gen], gen):
                        del running[gen]
        except KeyboardInterrupt:
            self._interrupt(running)
            raise

    def _time_left(self) -> float | None:
        """Seconds to the deadline (None: there is none); KeyboardInterrupt, as Ctrl-C, once it has passed."""
        if self.deadline is None:
            return None
        if time.monotonic() >= self.deadline:
            self.say("deadline: the time given by --stop-after is up")
            raise KeyboardInterrupt
        return self.deadline - time.monotonic()

    def _take_message(self, job: Job, gen: Any) -> bool:
        """Acts on the next message of a job's task; False once the task has ended."""
        try:
            kind, *content = ray.get(next(gen))
        except StopIteration:
            return False
        except RayTaskError as err:  # the task itself failed (its worker lives on)
            job.result, job.message = "failed", f"{job.name} failed in its Ray task: {_reason(err)}."
            self.say(f"FAILED   {job.message}  [{self.counts()}]")
            return False
        except RayError as err:
            self._lost(job, _reason(err))
            return False
        if kind == "start":
            job.result, job.started, host = "running", time.monotonic(), content[0]
            self._processes[job.name] = (host, int(content[1]))
            self.say(f"start    {job.name} on {host}: {job.note or 'new run'}  [{self.counts()}]")
        elif kind == "report":
            self._report(job)
        elif kind == "exit":
            self._finish(job, content[0])
        else:  # "error": it could not start
            job.result, job.message = "failed", f"{job.name} failed: {content[0]}."
            self.say(f"FAILED   {job.message}  [{self.counts()}]")
        return kind in ("start", "report")

    def _run_of(self, job: Job) -> RunFolder | None:
        groups = runs_by_key(scan_runs(self.config.log_folder, self.config.env))
        return best_run(groups.get((job.algo, job.seed), []))

    def _progress(self, job: Job, run: RunFolder | None) -> str:
        """How far a job's run got: its env steps (of the job's budget) and its last evaluation."""
        if run is None:
            return "no run folder yet"
        text = f"{latest_env_steps(run.path)}/{job.budget or run.n_timesteps} env steps"
        evaluations = read_evaluations(run.path)
        if evaluations is None or not len(evaluations.get("timesteps", ())):
            return f"{text}, no evaluation yet"
        success = evaluations["successes"][-1].mean() if "successes" in evaluations else float("nan")
        return (
            f"{text}, last evaluation at {int(evaluations['timesteps'][-1])}: success {success:.2f}, "
            f"return {evaluations['results'][-1].mean():.2f}"
        )

    def _report(self, job: Job) -> None:
        """A line for a run that got further (an evaluation and the checkpoint after it say it once), and its
        record: a driver lost without a signal leaves the records of the last reports."""
        run = self._run_of(job)
        self._record(run)
        progress = self._progress(job, run)
        if progress != job.progress:
            job.progress = progress
            self.say(f"progress {job.name}: {progress}")

    def _finish(self, job: Job, returncode: int) -> None:
        job.returncode, job.seconds = returncode, time.monotonic() - job.started
        run = self._run_of(job)
        self._record(run)
        job.progress = self._progress(job, run)
        if returncode == 0 and run is not None and run.status == "done":
            job.result, job.folder = "done", run
            self.say(f"done     {job.name} in {duration(job.seconds)}: {run.path}  [{self.counts()}]")
            return
        job.result = "failed"
        log_path = job.log_path(self.config.log_folder)
        reason = job.last_log_line(self.config.log_folder) or "no output"
        if returncode == 0:
            reason = f"exited 0 without a final model; {reason}"
        job.message = f"{job.name} failed: exit {returncode}: {reason} (log: {log_path})."
        self.say(f"FAILED   {job.message}  [{self.counts()}]")

    def _lost(self, job: Job, reason: str) -> None:
        run = self._run_of(job)
        if run is not None and run.status == "done":  # it ended, and then its worker
            self._finish(job, 0)
            return
        self._record(run)
        job.result, job.progress = "lost", self._progress(job, run)
        if run is None:
            then = "starts it"
        elif run.status == "dead":
            then = "starts it again in a fresh folder, as it had no checkpoint yet"
        else:
            then = f"resumes it from its checkpoint of {run.env_steps} env steps"
        job.message = f"{job.name} was lost with its Ray worker ({reason}); the same command {then}."
        self.say(f"LOST     {job.message}  [{self.counts()}]")

    def _interrupt(self, running: dict[Any, Job]) -> None:
        """Cancels the tasks and waits for them to stop their runs, then records how far each got."""
        started = sum(job.result == "running" for job in running.values())
        self.say(f"interrupted: stopping {started} running runs, each after a checkpoint")
        for gen in running:
            ray.cancel(gen)
        # a cancel does not always reach a task that waits on its run's output (Ray 2.60, a loaded machine)
        host, here = socket.gethostname(), []
        for job in running.values():
            where, pid = self._processes.get(job.name, (None, None))
            if where == host and pid is not None:
                here.append(pid)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGTERM)
        jobs = list(running.values())
        deadline = time.monotonic() + STOP_WAIT_S  # a second Ctrl-C leaves them to ray.shutdown at once
        # waits for the tasks' returns, not their streams: next() on an ended stream waits for its task's
        # return, which a cancelled task may never send (a test hung there, on a loaded 2-core machine)
        returns = {gen.completed(): gen for gen in running}
        while returns and time.monotonic() < deadline:
            ready, _ = ray.wait(list(returns), num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            for done in ready:
                gen = returns.pop(done)
                for item in gen:  # its task has returned, so its stream is complete: next() cannot block
                    with contextlib.suppress(RayError):
                        kind, *content = ray.get(item)  # sent before the cancel arrived
                        if kind == "exit" and content[0] == 0:  # it ended by itself, done
                            self._finish(running[gen], 0)
        # a cancelled task reads as ended at once, while its run is still saving its checkpoint
        while any(map(_alive, here)) and time.monotonic() < deadline:
            time.sleep(run_task.WAIT_S)
        for job in jobs:
            if job.result in ("pending", "running"):
                job.result = "interrupted"
                run = self._run_of(job)
                self._record(run)
                job.progress = self._progress(job, run)

    def _record(self, run: RunFolder | None) -> None:
        """Writes the run's record (:func:`~sb3_skills.benchmark.records.update_record`); a problem is said,
        not raised: the other runs go on, and scripts/aggregate.py says it again."""
        if run is None or self.config.records is None:
            return
        try:
            record = record_of_run(run)
            if record is not None:
                update_record(self.config.records, record)
        except (UserError, OSError, TypeError, ValueError) as err:
            self.say(f"record   {run.algo} seed {run.seed} not written: {err}")
