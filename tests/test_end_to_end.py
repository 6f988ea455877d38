"""scripts/benchmark_end_to_end.py's stopping rule, on a stand-in for train.py that writes a run's files."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from sb3_skills.common.errors import UserError

REPO = Path(__file__).resolve().parents[1]

# Writes evaluations.npz and resume.yml the way train.py's callbacks do (evaluation first, the checkpoint
# after it), then idles as a run still training would.
FAKE_RUN = """
import os, sys, time
from pathlib import Path
import numpy as np, yaml
run, rates, exit_code = Path(sys.argv[1]), [float(r) for r in sys.argv[2].split(",")], int(sys.argv[3])
for i, rate in enumerate(rates):
    steps = 50_000 * (i + 1)
    successes = np.array([[k < rate * 10 for k in range(10)] for rate in rates[: i + 1]])
    # atomically, as train.py writes it: the watcher may read at any moment
    np.savez(run / "tmp.npz", timesteps=np.arange(1, i + 2) * 50_000, successes=successes)
    os.replace(run / "tmp.npz", run / "evaluations.npz")
    time.sleep(0.5)
    (run / "tmp.yml").write_text(yaml.safe_dump({"env_steps": steps}))
    os.replace(run / "tmp.yml", run / "resume.yml")
    time.sleep(0.5)
if exit_code:
    sys.exit(exit_code)
time.sleep(60)
"""


def _script():
    spec = importlib.util.spec_from_file_location("end_to_end", REPO / "scripts" / "benchmark_end_to_end.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _watch(tmp_path: Path, rates: str, max_env_steps: int = 10**6, exit_code: int = 0):
    script = _script()
    code = tmp_path / "fake_run.py"
    code.write_text(textwrap.dedent(FAKE_RUN))
    run = tmp_path / "run"
    run.mkdir()
    start = time.time()
    process = subprocess.Popen([sys.executable, str(code), str(run), rates, str(exit_code)])
    try:
        evaluations, trained_at = script.watch(run, process, 0.7, max_env_steps, start, poll_s=0.1)
        still_running = process.poll() is None
    finally:
        process.kill()
        process.wait()
    return evaluations, trained_at, still_running, script.checkpointed_steps(run)


def test_the_agent_counts_as_trained_at_its_first_good_evaluation_and_stops_after_that_checkpoint(tmp_path):
    evaluations, trained_at, still_running, checkpointed = _watch(tmp_path, "0.2,0.8,0.9")
    assert [e["success_rate"] for e in evaluations] == [0.2, 0.8]
    assert trained_at["env_steps"] == 100_000 and trained_at["train_s"] > 0
    assert checkpointed == 100_000  # stopped only once the checkpoint after that evaluation was whole
    assert still_running  # the caller interrupts it; the grid resumes it from that checkpoint


def test_an_agent_never_good_enough_is_given_up_at_the_budget(tmp_path):
    evaluations, trained_at, _, checkpointed = _watch(tmp_path, "0.1,0.3,0.6,0.5", max_env_steps=150_000)
    assert trained_at is None
    assert evaluations[-1]["env_steps"] == 150_000 and checkpointed == 150_000


def test_a_crashed_training_run_is_one_sentence(tmp_path):
    with pytest.raises(UserError, match="exited with code 3"):
        _watch(tmp_path, "0.1", exit_code=3)


def test_the_new_run_folder_is_the_runs_not_the_grid_log_written_beside_it(tmp_path):
    script = _script()
    algo_folder = tmp_path / "skimo"
    (algo_folder / "sb3_skills-PointMaze40-v0_1").mkdir(parents=True)
    before = script.run_folders(algo_folder)
    (algo_folder / "seed_2.log").write_text("# header\n")  # the script opens it before train.py starts
    made_later = algo_folder / "sb3_skills-PointMaze40-v0_2"
    code = f"import os, time; time.sleep(0.5); os.mkdir({str(made_later)!r}); time.sleep(60)"
    process = subprocess.Popen([sys.executable, "-c", code])  # train.py makes its folder after starting
    try:
        assert script.wait_for_run_folder(before, algo_folder, process, poll_s=0.1) == made_later
    finally:
        process.kill()
        process.wait()
