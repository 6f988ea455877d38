"""A grid in stages (scripts/benchmark.py --grid FILE): reading the file, grouping into waves, the order of
the runs, and a second wave that extends the runs of the first (on Ray, with tests/fake_train.py)."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import pytest

from sb3_skills.benchmark.aggregate import table_budgets
from sb3_skills.benchmark.ray_grid import Grid, RayConfig
from sb3_skills.benchmark.stages import grid_budgets, read_grid_file, waves
from sb3_skills.common.errors import UserError
from tests.test_benchmark_grid import MAZE, REPO, RUN, grid_config, launched, make_run
from tests.test_benchmark_ray import benchmark

COMPARISON = REPO / "benchmarks" / "comparison.yml"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_the_stages_of_a_grid_file_and_their_waves(tmp_path):
    base = grid_config(tmp_path / "logs", eval_episodes=5)
    stages = read_grid_file(
        write(
            tmp_path / "grid.yml",
            "- {algos: [sac], seeds: 2, n_timesteps: 1000}\n"
            "- {algos: [spirl, tdmpc], seeds: '0 3-4', n_timesteps: 2e3}\n"
            "- {algos: [skimo], seeds: [2, 7], n_timesteps: 500}\n"
            "- {algos: [sac], seeds: 3, n_timesteps: 3000}\n",
        ),
        base,
    )
    assert [(s.algos, s.seeds, s.n_timesteps) for s in stages] == [
        (("sac",), (0, 1), 1000),
        (("spirl", "tdmpc"), (0, 3, 4), 2000),
        (("skimo",), (2, 7), 500),
        (("sac",), (0, 1, 2), 3000),
    ]
    assert all(s.eval_episodes == 5 and s.log_folder == base.log_folder for s in stages)  # the rest: base's
    # the third stage continues runs of the first, so it waits for the first two to end
    assert [[s.n_timesteps for s in wave] for wave in waves(stages)] == [[1000, 2000, 500], [3000]]
    # the shipped comparison: SkiMo's decision runs (its authors' settings, its score with log pi) with
    # the reruns of the records that predate the training episodes (SPiRL, SAC on
    # skills) after them, then SkiMo to 1M with the rest, then SkiMo to 1.5M
    shipped = waves(read_grid_file(COMPARISON, base))
    assert [len(wave) for wave in shipped] == [6, 3, 1]
    assert [(s.algos, s.seeds) for s in shipped[0]] == [
        *((("skimo", "skimo_authors"), (seed,)) for seed in range(3)),
        (("skimo_log_pi",), tuple(range(3))),
        (("spirl",), tuple(range(5))),
        (("skill_sac",), tuple(range(3))),
    ]
    assert shipped[1][0].algos == ("skimo",) and shipped[1][0].seeds == tuple(range(5))
    assert shipped[2][0].algos == ("skimo",) and shipped[2][0].n_timesteps == 1_500_000


@pytest.mark.parametrize(
    "text, message",
    [
        (None, "does not exist"),
        ("- {algos: [sac], seeds: 2\n", "is not valid YAML"),
        ("algos: [sac]\n", "must be a YAML list of stages"),
        (
            "- {algos: [sac], seeds: 2}\n",
            "Stage 1 of .* must have exactly the keys algos, seeds, n_timesteps",
        ),
        ("- {algos: sac, seeds: 2, n_timesteps: 10}\n", "algos must be a list of algorithm names"),
        ("- {algos: [sac, sac], seeds: 2, n_timesteps: 10}\n", "names an algorithm twice"),
        ("- {algos: [nope], seeds: 2, n_timesteps: 10}\n", "Stage 1 of .*: .*nope"),
        ("- {algos: [sac], seeds: 2-x, n_timesteps: 10}\n", "Stage 1 of .*: --seeds takes a count"),
        ("- {algos: [sac], seeds: [1, 1], n_timesteps: 10}\n", "must name each seed .* once"),
        ("- {algos: [sac], seeds: 2, n_timesteps: -5}\n", "n_timesteps must be a positive number"),
        ("- {algos: [sac], seeds: 2, n_timesteps: 1.5e6x}\n", "n_timesteps must be a positive number"),
        ("- {algos: [sac], seeds: 2, n_timesteps: 1.5}\n", "n_timesteps must be a positive number"),
        (
            "- {algos: [sac], seeds: 2, n_timesteps: 2000}\n"
            "- {algos: [sac, spirl], seeds: 1, n_timesteps: 1000}\n",
            "Stage 2 of .* runs sac seed 0 to 1000 env steps, less than an earlier stage's 2000",
        ),
    ],
)
def test_a_bad_grid_file_is_one_sentence(tmp_path, text, message):
    path = tmp_path / "grid.yml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(UserError, match=message):
        read_grid_file(path, grid_config(tmp_path / "logs"))


def test_the_budget_each_run_of_a_grid_file_ends_at(tmp_path):
    """What the README's table is to be filled with: each run's last stage's budget."""
    path = write(
        tmp_path / "grid.yml",
        "- {algos: [sac, skimo], seeds: 2, n_timesteps: 1000}\n"
        "- {algos: [skimo], seeds: [1, 4], n_timesteps: 3000}\n",
    )
    assert grid_budgets(path) == {"sac": {0: 1000, 1: 1000}, "skimo": {0: 1000, 1: 3000, 4: 3000}}
    shipped = grid_budgets(COMPARISON)
    assert shipped["skimo"] == dict.fromkeys(range(5), 1_500_000)
    assert shipped["tdmpc"] == dict.fromkeys(range(3), 200_000)
    with pytest.raises(UserError, match="does not exist"):
        grid_budgets(tmp_path / "missing.yml")


def test_the_table_has_a_column_for_each_budget_the_grid_runs_an_algorithm_to():
    """TD-MPC's 0.2M, below the comparison's budgets, gets a column of its own beside the usual ones."""
    assert table_budgets({}) == [500_000, 1_000_000, 1_500_000, 2_000_000]
    assert table_budgets({"tdmpc": {0: 200_000}, "skimo": {0: 1_000_000, 1: 1_500_000}}) == [
        200_000, 500_000, 1_000_000, 1_500_000, 2_000_000
    ]  # fmt: skip
    assert table_budgets(grid_budgets(COMPARISON))[0] == 200_000


def test_a_wave_queues_its_stages_runs_in_the_files_order(tmp_path):
    logs = tmp_path / "logs"
    make_run(logs, "spirl", 1, "checkpoint", n_timesteps=2000)
    first = grid_config(logs, seeds=(0, 1), algos=("sac",))
    second = dataclasses.replace(first, algos=("spirl",), n_timesteps=2000)
    plan = Grid(first, stages=[first, second], out=io.StringIO()).plan
    assert [(job.algo, job.seed, job.action, job.budget) for job in plan] == [
        ("sac", 0, "new", 1000),
        ("sac", 1, "new", 1000),
        ("spirl", 0, "new", 2000),
        ("spirl", 1, "resume", 2000),
    ]
    assert plan[2].command[plan[2].command.index("-n") + 1] == "2000"
    # a run that a later stage had extended goes on to its own budget when an earlier stage finds it
    make_run(logs, "sac", 2, "checkpoint", n_timesteps=3000)
    again = Grid(first, stages=[dataclasses.replace(first, seeds=(2,))], out=io.StringIO()).plan
    assert [(job.action, job.budget) for job in again] == [("resume", 3000)]
    with pytest.raises(ValueError, match="must have different runs"):
        Grid(first, stages=[first, first], out=io.StringIO())


def test_the_second_wave_extends_the_runs_the_first_made(tmp_path, ray_head):
    logs = tmp_path / "logs"
    first = dataclasses.replace(grid_config(logs, seeds=(0,)), n_timesteps=500)
    stages = [first, dataclasses.replace(first, n_timesteps=1000)]
    out = io.StringIO()
    ray_config = RayConfig(address=ray_head)
    jobs = [job for wave in waves(stages) for job in Grid(first, ray_config, out, stages=wave).run()]
    assert [(job.action, job.result) for job in jobs] == [("new", "done"), ("extend", "done")]
    commands = launched(logs, 0)
    assert len(commands) == 2 and commands[0].endswith(" -n 500") and commands[1].endswith(" -n 1000")
    assert (
        f"--resume {jobs[0].folder.path} " in commands[1] and (jobs[0].folder.path / f"{RUN}.zip").is_file()
    )
    assert "progress sac seed 0: 1000/1000 env steps" in out.getvalue()


def test_benchmark_py_runs_a_grid_file_in_waves(tmp_path, monkeypatch):
    grid = write(
        tmp_path / "grid.yml",
        "- {algos: [sac], seeds: 1, n_timesteps: 1000}\n- {algos: [sac], seeds: 1, n_timesteps: 2000}\n",
    )
    common = ["--env", MAZE, "-f", str(tmp_path / "logs"), "--records", "none"]
    code, out, _ = benchmark([*common, "--grid", str(grid), "--dry-run"], monkeypatch)
    assert code == 0 and out.startswith("wave 1:\nsac seed 0")
    assert "wave 2 (planned again when the wave before it ends):" in out
    code, _, err = benchmark([*common, "--grid", str(grid), "--seeds", "3", "-n", "5"], monkeypatch)
    assert code == 2 and "says the algorithms, seeds and budgets; drop --seeds, -n." in err
