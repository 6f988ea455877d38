"""What a Ray worker runs for one run of the grid: the run's train.py command, in a subprocess.

Standard library only, and sent to the workers by value (:mod:`sb3_skills.benchmark.ray_grid` registers
this module with Ray's cloudpickle): a worker then imports neither this package nor torch; only train.py,
the subprocess, does.
"""

from __future__ import annotations

import ctypes
import os
import queue
import shlex
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import IO

PR_SET_PDEATHSIG = 1  # linux/prctl.h
# A cancel reaches the task as a KeyboardInterrupt raised between two bytecodes of this thread, not in a
# blocking call: no wait here is longer than this
WAIT_S = 0.2


def _die_with_worker() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the kernel send the run SIGTERM when its worker dies (Linux), so that a
    worker killed with its node, by a force cancel or by ``ray.shutdown`` leaves no train.py behind."""
    prctl = getattr(ctypes.CDLL(None, use_errno=True), "prctl", None)
    if prctl is None:
        return None
    return lambda: prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _lines(stream: Iterator[bytes], into: queue.Queue) -> None:
    for line in stream:
        into.put(line)
    into.put(None)


def run_command(
    command: Sequence[str], cwd: str, log_path: str, report_prefixes: Sequence[str]
) -> Iterator[tuple]:
    """Runs ``command`` in ``cwd``, its output appended to ``log_path`` (relative to ``cwd``), and yields
    ``("start", host, pid)`` (the run's own process),
    ``("report", line)`` for each output line that begins with one of
    ``report_prefixes``, and last ``("exit", returncode)``, or ``("error", sentence)`` when it cannot start.

    A cancel of the task sends the run SIGTERM and waits for it to end: it stops after a checkpoint.
    """
    host = socket.gethostname()
    if not os.path.isdir(cwd):
        where = f"the grid's folder {cwd} is not on the node {host}"
        yield ("error", f"{where}: every node must see it at the same path (a shared filesystem)")
        return
    log_path = os.path.join(cwd, log_path)
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    with open(log_path, "ab") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} on {host}: {shlex.join(command)}\n".encode())
        log.flush()
        try:
            process = subprocess.Popen(
                command,
                cwd=cwd,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},  # each line as it is printed
                preexec_fn=_die_with_worker(),  # noqa: PLW1509  (one prctl call, resolved before the fork)
            )
        except OSError as err:
            yield ("error", f"the run could not start on the node {host} ({err})")
            return
        lines: queue.Queue[bytes | None] = queue.Queue()
        threading.Thread(target=_lines, args=(process.stdout, lines), daemon=True).start()
        try:
            yield ("start", host, process.pid)
            for text in _logged(lines, log):
                if text.startswith(tuple(report_prefixes)):
                    yield ("report", text)
            yield ("exit", process.wait())
        except BaseException:  # the cancel of an interrupted grid, or the generator closed
            process.terminate()
            for _ in _logged(lines, log):  # the run stops after a checkpoint; its last lines say where
                pass
            process.wait()
            raise


def _logged(lines: queue.Queue, log: IO[bytes]) -> Iterator[str]:
    """The run's output lines as they come, each appended to its log first, until its end (None)."""
    while True:
        try:
            line = lines.get(timeout=WAIT_S)
        except queue.Empty:
            continue
        if line is None:
            return
        log.write(line)
        log.flush()
        yield line.decode(errors="replace").strip()
