"""Suite-wide settings, the environment of the scripts that tests start as subprocesses, and the Ray cluster
head that the tests of the grid on Ray share."""

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

# Ray in tests: every service on the loopback address (this variable, read when ray is imported, makes Ray
# take 127.0.0.1 as the node's address, as on macOS), and no usage statistics
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"

import pytest
import torch as th

REPO = Path(__file__).resolve().parents[1]


def script_env(**extra: str) -> dict[str, str]:
    """This process's environment with this checkout first on PYTHONPATH, and ``extra`` variables: a script
    started by a test imports this checkout's sb3_skills, not the copy the environment has installed (an
    editable install of another worktree)."""
    python_path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": python_path, **extra}


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread for every test: on a loaded 2-core machine, small ops on two OpenMP threads stall
    (up to 100x slower) while the other core is busy. train() sets its own count, so restore it after."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_processes(sid: int) -> list[int]:
    """The live processes of the session ``sid``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, _, _, session = stat.read_text().rpartition(")")[2].split()[:4]
        except (OSError, ValueError):
            continue
        if int(session) == sid and state not in ("Z", "X"):
            pids.append(int(stat.parent.name))
    return pids


def end_session(sid: int, grace_s: float = 5.0) -> None:
    """Ends every process of the session ``sid``: SIGTERM, then SIGKILL for those still there after
    ``grace_s`` (Ray's GCS server does not stop on SIGTERM alone)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in session_processes(sid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + grace_s
        while session_processes(sid) and time.monotonic() < deadline:
            time.sleep(0.1)


@pytest.fixture(scope="session")
def ray_head(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The address of a Ray cluster's head on this machine, as `ray start --head` starts one (127.0.0.1, free
    ports, two CPUs), whose workers import this checkout. It runs in a session of its own, whose processes
    (the head's services, its workers and their runs) are ended after the last test, whatever happened: not
    with `ray stop`, which would end every Ray process of the machine, another test process's too.

    Recent Ray releases (2.61 here) refuse `ray start` without an authentication token (``ray.init`` of a
    local instance makes its own): the cluster and the tests' clients read one of the test session's own
    from ``RAY_AUTH_TOKEN_PATH``, which earlier releases ignore, so the user's ``~/.ray`` is neither read
    nor written."""
    token = tmp_path_factory.mktemp("ray") / "auth_token"
    token.write_text(secrets.token_hex(32))
    with pytest.MonkeyPatch.context() as monkeypatch:  # also for the clients of this process and its scripts
        monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
        port = free_port()
        command = [
            str(Path(sys.executable).with_name("ray")), "start", "--head", "--node-ip-address=127.0.0.1",
            f"--port={port}", "--num-cpus=2", "--num-gpus=0", "--include-dashboard=false",
            "--disable-usage-stats",
            f"--ray-client-server-port={free_port()}", f"--dashboard-agent-listen-port={free_port()}",
        ]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        start = subprocess.Popen(
            command,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            output, _ = start.communicate(timeout=180)
            assert start.returncode == 0, output
            yield f"127.0.0.1:{port}"
        finally:
            start.kill()
            end_session(start.pid)


@pytest.fixture
def bias_elu_calls(monkeypatch) -> list[tuple[int, ...]]:
    """The shapes the planner's compiled bias-and-ELU kernel is called on from here on (the test is skipped
    where no kernel could be built): the proof that a fast path took the kernel, not the torch fallback."""
    from sb3_skills.skimo import native

    kernel = native.bias_elu_kernel()
    if kernel is None:
        pytest.skip("the bias-and-ELU kernel could not be built here (no C compiler)")
    calls: list[tuple[int, ...]] = []

    def counted(x, bias):
        calls.append(tuple(x.shape))
        kernel(x, bias)

    monkeypatch.setattr(native, "bias_elu_kernel", lambda: counted)
    return calls
