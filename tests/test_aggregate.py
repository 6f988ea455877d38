"""Aggregation of a benchmark grid on synthetic run folders of known IQM; the README's results section."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from stable_baselines3.common.monitor import ResultsWriter

from sb3_skills.benchmark import readme
from sb3_skills.benchmark.aggregate import (
    RESERVED_KEYS,
    RunCurve,
    aggregate,
    aggregate_grid,
    curve_estimates,
    load_run_curves,
    p_improvement_key,
    success_at,
)
from sb3_skills.benchmark.records import (
    RECORDS_FOLDER,
    read_record,
    record_of_run,
    record_path,
    update_record,
    wall_clock_seconds,
)
from sb3_skills.benchmark.statistics import improvement_probability, interquartile_mean
from sb3_skills.benchmark.training_episodes import TrainingEpisodes
from sb3_skills.common.errors import UserError
from sb3_skills.common.files import atomic_write_bytes
from sb3_skills.experiment.run_folder import ABANDONED_FILE, read_run_folder

MAZE = "sb3_skills/PointMaze40-v0"
RUN = "sb3_skills-PointMaze40-v0"
P_IMPROVEMENT_KEY = p_improvement_key("skimo", "spirl")
P_IMPROVEMENT_TRAINING_KEY = p_improvement_key("skimo", "spirl", training_episodes=True)
REPS = 1_000  # enough for these checks, and fast
REPO = Path(__file__).resolve().parents[1]


def write_run(
    root: Path,
    algo: str,
    seed: int,
    steps: list[int],
    success: list[float],
    n_episodes: int = 10,
    number: int | None = None,
    done: bool = True,
    elapsed: dict[str, float] | None = None,
) -> Path:
    """A run folder as scripts/train.py leaves it, with the evaluations ``success`` (rates) at ``steps``."""
    base = root / algo
    base.mkdir(parents=True, exist_ok=True)
    number = number if number is not None else len(list(base.glob(f"{RUN}_*"))) + 1
    folder = base / f"{RUN}_{number}"
    folder.mkdir()
    (folder / "config.yml").write_text(
        yaml.safe_dump({"algo": algo, "env": MAZE, "seed": seed, "n_timesteps": max(steps)})
    )
    (folder / "args.yml").write_text(
        yaml.safe_dump({"eval_freq": 50_000, "eval_episodes": n_episodes, "hyperparams": []})
    )
    successes = np.array([[i < round(rate * n_episodes) for i in range(n_episodes)] for rate in success])
    buffer = io.BytesIO()  # the keys and shapes of EnvStepEvalCallback
    np.savez(
        buffer,
        timesteps=np.array(steps),
        results=100.0 * successes,
        ep_lengths=np.where(successes, 500, 2000),
        successes=successes,
    )
    atomic_write_bytes(folder / "evaluations.npz", buffer.getvalue())
    if done:
        (folder / f"{RUN}.zip").write_bytes(b"")
    for name, seconds in (elapsed or {}).items():
        (folder / name).write_text(
            f"time/time_elapsed,time/total_timesteps\n{seconds / 2},10\n{seconds},20\n"
        )
    return folder


def write_monitor(
    folder: Path, rank: int, episodes: list[tuple[int, float, bool]], append: bool = False
) -> None:
    """``<rank>.monitor.csv`` as SB3's Monitor writes it, with ``(l, t, is_success)`` rows; ``append``: as a
    resumed run's Monitor continues it (no new header, ``t`` from its own start)."""
    writer = ResultsWriter(
        str(folder / str(rank)), header={"t_start": 1e9, "env_id": MAZE}, extra_keys=("is_success",),
        override_existing=not append,
    )  # fmt: skip
    for length, t, success in episodes:
        writer.write_row({"r": 100.0 * success, "l": length, "t": t, "is_success": success})
    writer.close()


def table(result, algo, budget):
    return result[algo][str(budget)]


def test_iqm_is_the_mean_of_the_middle_half_and_intervals_are_sane(tmp_path):
    finals = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    for seed, final in enumerate(finals):
        write_run(tmp_path, "skimo", seed, [500_003, 1_000_002], [0.1, final])
    curves, notes = load_run_curves(tmp_path)
    result = aggregate(curves, budgets=[500_000, 1_000_000], reps=REPS)
    assert notes == []
    at_1m = table(result, "skimo", 1_000_000)
    assert at_1m["iqm"] == pytest.approx(np.mean([0.2, 0.3, 0.4, 0.5]))  # the middle 4 of 8
    assert 0.0 <= at_1m["ci_low"] < at_1m["iqm"] < at_1m["ci_high"] <= 0.7
    assert at_1m["n_seeds"] == 8 and at_1m["seeds"] == list(range(8))
    at_half = table(result, "skimo", 500_000)  # every seed the same: a point interval
    assert at_half["iqm"] == at_half["ci_low"] == at_half["ci_high"] == pytest.approx(0.1)
    assert result["protocol"]["eval_episodes"] == 10 and result["protocol"]["eval_freq"] == 50_000


def test_the_interval_contains_the_population_iqm(tmp_path):
    # success rates drawn uniformly from 0.2, 0.3, ..., 0.8: a symmetric population with IQM 0.5
    rng = np.random.default_rng(3)
    for seed in range(16):
        write_run(tmp_path, "spirl", seed, [1_000_000], [rng.integers(2, 9) / 10])
    result = aggregate(load_run_curves(tmp_path)[0], budgets=[1_000_000], reps=REPS)
    cell = table(result, "spirl", 1_000_000)
    assert cell["ci_low"] < 0.5 < cell["ci_high"] and cell["ci_high"] - cell["ci_low"] < 0.4


def test_a_run_counts_only_at_the_budgets_it_has_reached(tmp_path):
    write_run(tmp_path, "sac", 0, [450_000, 500_004, 900_000], [0.1, 0.2, 0.3], done=False)  # killed at 900k
    write_run(tmp_path, "sac", 1, [450_000, 500_501, 1_000_000], [0.4, 0.5, 0.6])
    # its evaluation at 500k abandoned by a stop, and made at the checkpoint a rollout later
    write_run(tmp_path, "sac", 2, [450_000, 500_484, 1_000_000], [0.7, 0.8, 0.9])
    curves = {c.seed: c for c in load_run_curves(tmp_path)[0]}
    # an evaluation due at the budget lands up to a rollout past it and counts; one well past does not
    assert success_at(curves[0], 500_000) == pytest.approx(0.2)
    assert success_at(curves[1], 500_000) == pytest.approx(0.4)
    assert success_at(curves[2], 500_000) == pytest.approx(0.8)
    assert success_at(curves[0], 1_000_000) is None
    result = aggregate(list(curves.values()), budgets=[500_000, 1_000_000, 2_000_000], reps=REPS)
    assert table(result, "sac", 500_000)["n_seeds"] == 3
    assert table(result, "sac", 1_000_000)["n_seeds"] == 2 and table(result, "sac", 1_000_000)[
        "iqm"
    ] == pytest.approx(0.75)
    nothing = {"iqm": None, "ci_low": None, "ci_high": None, "n_seeds": 0, "seeds": []}
    assert table(result, "sac", 2_000_000) == {**nothing, "training_episodes": nothing}
    assert result[P_IMPROVEMENT_KEY] is None  # neither skimo nor spirl ran


def test_probability_of_improvement_at_every_budget_both_reached(tmp_path):
    for seed in range(5):
        write_run(tmp_path, "skimo", seed, [500_000, 1_000_000, 1_500_000], [0.5, 0.8, 0.9])
    for seed in range(4):
        write_run(tmp_path, "spirl", seed, [500_000, 1_000_000, 1_500_000, 2_000_000], [0.0, 0.1, 0.1, 0.2])
    result = aggregate(load_run_curves(tmp_path)[0], reps=REPS)
    p = result[P_IMPROVEMENT_KEY]
    at_every_budget = {"value": 1.0, "ci_low": 1.0, "ci_high": 1.0, "n_seeds": {"skimo": 5, "spirl": 4}}
    assert p == {
        **at_every_budget,
        "budget": 1_500_000,
        "by_budget": dict.fromkeys(["500000", "1000000", "1500000"], at_every_budget),
    }
    assert result[P_IMPROVEMENT_TRAINING_KEY] is None  # no run has its training episodes recorded
    assert list(result) == ["skimo", "spirl", *RESERVED_KEYS]
    assert result[p_improvement_key("skimo", "skimo_authors")] is None  # the authors' settings never ran
    # the default against the authors' settings, at the largest budget both reached
    for seed in range(3):
        write_run(tmp_path, "skimo_authors", seed, [500_000, 1_000_000], [0.9, 1.0])
    result = aggregate(load_run_curves(tmp_path)[0], reps=REPS)
    p = result[p_improvement_key("skimo", "skimo_authors")]
    assert {k: v for k, v in p.items() if k != "by_budget"} == {
        "value": 0.0,
        "ci_low": 0.0,
        "ci_high": 0.0,
        "budget": 1_000_000,
        "n_seeds": {"skimo": 5, "skimo_authors": 3},
    }
    assert p["by_budget"]["500000"]["value"] == 0.0 and list(p["by_budget"]) == ["500000", "1000000"]
    assert result[P_IMPROVEMENT_KEY]["budget"] == 1_500_000  # unchanged
    assert result["protocol"]["env_steps_reached"] == {  # by seed, as JSON keys them
        "skimo": dict.fromkeys("01234", 1_500_000),
        "spirl": dict.fromkeys("0123", 2_000_000),
        "skimo_authors": dict.fromkeys("012", 1_000_000),
    }


def test_the_bootstraps_metrics_are_rliables_to_the_last_bit():
    # the bootstrap calls these in place of rliable's own metrics, so each must give the very same float
    from rliable import metrics

    rng = np.random.default_rng(0)
    for _ in range(500):
        n_tasks = int(rng.integers(1, 4))
        shape_x, shape_y = (int(rng.integers(1, 9)), n_tasks), (int(rng.integers(1, 9)), n_tasks)
        x = rng.integers(0, 11, shape_x) / 10  # success rates of 10 episodes: many ties
        y = rng.integers(0, 11, shape_y) / 10 if rng.random() < 0.5 else rng.random(shape_y)
        assert interquartile_mean(x)[0] == metrics.aggregate_iqm(x)
        assert interquartile_mean(y)[0] == metrics.aggregate_iqm(y)
        assert improvement_probability(x, y) == metrics.probability_of_improvement(x, y)
        assert improvement_probability(x, x) == metrics.probability_of_improvement(x, x) == 0.5


def test_the_output_is_reproducible_and_leaves_numpy_alone(tmp_path):
    for seed, final in enumerate([0.1, 0.5, 0.3, 0.9, 0.6]):
        write_run(tmp_path, "skimo", seed, [1_000_000], [final])
        write_run(tmp_path, "spirl", seed, [1_000_000], [final / 2])
    np.random.seed(123)
    expected = np.random.rand()
    np.random.seed(123)
    first, curves_first, _ = aggregate_grid(tmp_path, MAZE, budgets=[1_000_000], reps=REPS, curve_reps=200)
    assert np.random.rand() == expected  # the bootstrap seeded and restored numpy's global generator
    second, curves_second, _ = aggregate_grid(tmp_path, MAZE, budgets=[1_000_000], reps=REPS, curve_reps=200)
    assert first == second and curves_first == curves_second
    assert (
        0
        < first[P_IMPROVEMENT_KEY]["ci_low"]
        < first[P_IMPROVEMENT_KEY]["value"]
        <= first[P_IMPROVEMENT_KEY]["ci_high"]
    )
    assert curves_first["skimo"]["env_steps"] == [1_000_000] and curves_first["skimo"]["n_seeds"] == [5]


def test_abandoned_and_duplicate_runs(tmp_path):
    abandoned = write_run(tmp_path, "sac", 0, [1_000_000], [1.0], done=False)
    (abandoned / ABANDONED_FILE).write_text("reason: test\n")
    write_run(tmp_path, "sac", 0, [500_000, 1_000_000], [0.2, 0.3])
    write_run(tmp_path, "sac", 0, [500_000], [0.9])  # the same seed started again by hand, shorter
    curves, notes = load_run_curves(tmp_path)
    assert len(curves) == 1 and curves[0].folder.name == f"{RUN}_2"
    assert len(notes) == 1 and f"{RUN}_3" in notes[0]
    with pytest.raises(ValueError, match="holds no run folder with evaluations"):
        aggregate_grid(tmp_path / "nothing")


def test_wall_clock_adds_up_the_progress_logs_of_a_resumed_run(tmp_path):
    folder = write_run(
        tmp_path,
        "skimo",
        0,
        [1_000_000],
        [0.5],
        elapsed={"progress.csv": 3600.0, "progress_from_500000.csv": 1800.0},
    )
    assert wall_clock_seconds(folder) == pytest.approx(5400.0)
    # a seed just started, much faster in its warm-up, is not the measure of a run
    write_run(tmp_path, "skimo", 1, [50_000], [0.1], elapsed={"progress.csv": 60.0})
    result = aggregate(load_run_curves(tmp_path)[0], budgets=[1_000_000], reps=REPS, machine="test machine")
    assert result["protocol"]["wall_clock_per_run"]["skimo"] == {
        "median_hours": 1.5, "median_env_steps": 1_000_000, "median_env_steps_per_s": 185.2, "runs": 1,
    }  # fmt: skip
    assert result["protocol"]["machine"] == "test machine"


def test_the_rate_of_a_run_stopped_between_evaluations_counts_its_training_episodes_after_the_last():
    """A run stopped at 190k env steps, evaluated last at 150k, went 190k env steps in its wall-clock."""
    stopped = RunCurve(
        algo="sac", seed=0, folder=Path("elsewhere"), env_steps=np.array([50_000, 100_000, 150_000]),
        success_rate=np.zeros(3), eval_episodes=10, eval_freq=50_000, wall_clock_s=1000.0,
        training=TrainingEpisodes(env_steps=np.arange(2000, 190_001, 2000), successes=np.zeros(95, bool)),
    )  # fmt: skip
    assert stopped.env_steps_run == 190_000
    # evaluated as far, its last training episode ended before its last evaluation: it still counts
    other = dataclasses.replace(
        stopped, seed=1, training=TrainingEpisodes(np.arange(2000, 148_001, 2000), np.zeros(74, bool))
    )
    rate = aggregate([stopped, other], budgets=[100_000], reps=REPS)["protocol"]["wall_clock_per_run"]["sac"]
    assert rate == {
        "median_hours": 0.28, "median_env_steps": 170_000, "median_env_steps_per_s": 170.0, "runs": 2,
    }  # fmt: skip
    before_training_episodes = dataclasses.replace(stopped, training=None)  # its evaluations alone
    assert before_training_episodes.env_steps_run == 150_000


def test_committed_records_alone_reproduce_the_aggregate(tmp_path):
    """A grid run in parts: the records written from the first part's run folders, which are then gone,
    aggregate with the second part's runs exactly as if all run folders were still there."""
    first, second, records = tmp_path / "first", tmp_path / "second", tmp_path / "runs"
    for seed, final in enumerate([0.1, 0.5, 0.3]):
        write_run(first, "skimo", seed, [500_000, 1_000_000], [0.1, final], elapsed={"progress.csv": 3600.0})
    for seed, final in enumerate([0.2, 0.9]):
        write_run(second, "skimo", seed + 3, [500_000, 1_000_000], [0.3, final])
        write_run(
            first, "skimo", seed + 3, [500_000, 1_000_000], [0.3, final]
        )  # the same runs, for reference
    kwargs = {"budgets": [500_000, 1_000_000], "reps": REPS, "curve_reps": 200}
    everything = aggregate_grid(first, MAZE, **kwargs)
    for seed in range(3):
        assert not record_path(records, "skimo", MAZE, seed).exists()
    aggregate_grid(first, MAZE, records=records, **kwargs)  # writes the records of the five runs
    for seed in range(3, 5):
        record_path(records, "skimo", MAZE, seed).unlink()  # the first part only had seeds 0-2
    record = read_record(record_path(records, "skimo", MAZE, 0))
    assert record["evaluations"]["successes"] == ["1000000000", "1000000000"]
    assert record["wall_clock_s"] == 3600.0 and record["finished"] is True
    in_parts = aggregate_grid(second, MAZE, records=records, **kwargs)
    assert in_parts[0]["skimo"] == everything[0]["skimo"] and in_parts[1] == everything[1]
    # the mean of the middle three of 0.1, 0.2, 0.3, 0.5, 0.9, from the runs' own numbers
    assert in_parts[0]["skimo"]["1000000"]["iqm"] == pytest.approx((0.2 + 0.3 + 0.5) / 3)
    assert in_parts[0]["skimo"]["1000000"]["seeds"] == [0, 1, 2, 3, 4]
    assert sorted(p.name for p in (records / "skimo").iterdir()) == [f"{RUN}_seed_{s}.json" for s in range(5)]
    # and with no run folder at all, the records give the same numbers
    assert (
        aggregate_grid(tmp_path / "gone", MAZE, records=records, **kwargs)[0]["skimo"]
        == everything[0]["skimo"]
    )


def test_a_record_is_replaced_only_by_a_run_that_got_as_far(tmp_path):
    records = tmp_path / "runs"
    write_run(tmp_path / "old", "spirl", 0, [500_000, 1_000_000], [0.4, 0.8])
    aggregate_grid(tmp_path / "old", MAZE, records=records, reps=REPS, curve_reps=100)
    write_run(tmp_path / "new", "spirl", 0, [500_000], [0.1], done=False)  # started again, not as far yet
    curves, notes = load_run_curves(tmp_path / "new", MAZE, records)
    assert [c.folder for c in curves] == [record_path(records, "spirl", MAZE, 0)]
    assert "got further than" in notes[0] and list(curves[0].success_rate) == [0.4, 0.8]
    aggregate_grid(tmp_path / "new", MAZE, records=records, reps=REPS, curve_reps=100)
    assert read_record(record_path(records, "spirl", MAZE, 0))["evaluations"]["env_steps"] == [
        500_000,
        1_000_000,
    ]
    write_run(tmp_path / "longer", "spirl", 0, [500_000, 1_000_000, 1_500_000], [0.1, 0.5, 1.0])
    aggregate_grid(tmp_path / "longer", MAZE, records=records, reps=REPS, curve_reps=100)
    assert read_record(record_path(records, "spirl", MAZE, 0))["evaluations"]["successes"][-1] == "1" * 10


def test_records_of_another_configuration_or_corrupt_ones_are_refused(tmp_path):
    records = tmp_path / "runs"
    write_run(tmp_path / "grid", "spirl", 0, [1_000_000], [0.5])
    aggregate_grid(tmp_path / "grid", MAZE, records=records, reps=REPS, curve_reps=100)
    other = write_run(tmp_path / "other", "spirl", 0, [1_000_000], [0.5], n_episodes=5)
    with pytest.raises(
        UserError, match=r"differs from its committed record .* in eval_episodes 5 \(not 10\); delete"
    ):
        aggregate_grid(tmp_path / "other", MAZE, records=records, reps=REPS, curve_reps=100)
    assert load_run_curves(tmp_path / "other", MAZE)[0][0].folder == other  # without records: fine
    retrained = write_run(tmp_path / "retrained", "spirl", 1, [1_000_000], [0.5])
    config = yaml.safe_load((retrained / "config.yml").read_text())
    for sha in ("a" * 64, "b" * 64):  # train.py hashes the skills it loads into config.yml
        skills = {"skills": "/somewhere/spirl.safetensors", "skills_sha256": sha}
        (retrained / "config.yml").write_text(yaml.safe_dump({**config, **skills}))
        if sha.startswith("a"):
            aggregate_grid(
                tmp_path / "retrained", MAZE, records=tmp_path / "runs2", reps=REPS, curve_reps=100
            )
    assert read_record(record_path(tmp_path / "runs2", "spirl", MAZE, 1))["skills_sha256"] == "a" * 64
    with pytest.raises(UserError, match="other skills of the same name 'spirl.safetensors'"):
        load_run_curves(tmp_path / "retrained", MAZE, tmp_path / "runs2")
    path = record_path(records, "spirl", MAZE, 0)
    path.write_text(path.read_text()[:100])
    with pytest.raises(UserError, match=f"{path} is not a readable run record"):
        load_run_curves(tmp_path / "grid", MAZE, records)
    path.write_text('{"algo": "spirl"}')
    with pytest.raises(UserError, match="is not a run record: it has no env, seed"):
        load_run_curves(tmp_path / "grid", MAZE, records)


def test_an_algorithms_seeds_must_share_one_configuration(tmp_path):
    records = tmp_path / "runs"
    write_run(tmp_path / "a", "spirl", 0, [1_000_000], [0.5])
    aggregate_grid(tmp_path / "a", MAZE, records=records, reps=REPS, curve_reps=100)
    write_run(tmp_path / "b", "spirl", 1, [1_000_000], [0.5], n_episodes=20)
    with pytest.raises(
        UserError, match=r"are spirl runs of different configurations \(eval_episodes 20 \(not 10\)"
    ):
        aggregate_grid(tmp_path / "b", MAZE, records=records, reps=REPS, curve_reps=100)
    assert not record_path(records, "spirl", MAZE, 1).exists()  # nothing written by a refused aggregate


def test_a_record_is_not_rolled_back_or_rewritten_for_nothing(tmp_path):
    records = tmp_path / "runs"
    folder = write_run(tmp_path / "grid", "skimo", 0, [500_000, 1_000_000], [0.1, 0.6])
    aggregate_grid(tmp_path / "grid", MAZE, records=records, reps=REPS, curve_reps=100)
    path = record_path(records, "skimo", MAZE, 0)
    finished = read_record(path)
    stale = {
        **finished,
        "finished": False,
        "evaluations": {k: v[:1] for k, v in finished["evaluations"].items()},
    }
    assert not update_record(records, stale)  # the grid's newer record stands against an older snapshot
    assert not update_record(records, {**finished, "recorded": "later", "machine": "another"})
    assert read_record(path) == finished
    assert (
        update_record(records, {**finished, "wall_clock_s": 1.0}) and read_record(path)["wall_clock_s"] == 1.0
    )
    copy = records / "skimo" / "copy.json"
    copy.write_text(path.read_text())
    with pytest.raises(UserError, match=f"{copy} holds the record of {path}; rename or delete it"):
        load_run_curves(folder.parent, MAZE, records)


def test_a_record_keeps_the_training_episodes_of_every_env_in_the_order_they_ended(tmp_path):
    folder = write_run(tmp_path, "skimo", 0, [500_000], [0.5])
    assert "training_episodes" not in record_of_run(read_run_folder(folder))  # no Monitor CSV: as before
    write_monitor(folder, 0, [(100, 1.0, False), (300, 5.0, True)])
    write_monitor(folder, 1, [(200, 2.0, True), (50, 3.0, False)])
    # resumed: both Monitors append, their time counted from the resume
    write_monitor(folder, 0, [(40, 0.5, True)], append=True)
    write_monitor(folder, 1, [(60, 0.7, False)], append=True)
    record = record_of_run(read_run_folder(folder))
    assert record["training_episodes"] == {"env_steps": [100, 300, 350, 650, 690, 750], "successes": "010110"}
    update_record(tmp_path / "runs", record)
    assert read_record(record_path(tmp_path / "runs", "skimo", MAZE, 0)) == record


def test_recording_a_run_folder_again_adds_its_training_episodes(tmp_path):
    import json

    records, grid = tmp_path / "runs", tmp_path / "grid"
    folder = write_run(grid, "skimo", 0, [500_000, 1_000_000], [0.1, 0.6])
    aggregate_grid(grid, MAZE, records=records, reps=REPS, curve_reps=100)  # recorded before they were kept
    path = record_path(records, "skimo", MAZE, 0)
    assert "training_episodes" not in read_record(path)
    write_monitor(folder, 0, [(2000, 1.0, False), (500, 2.0, True)])
    aggregate_grid(grid, MAZE, records=records, reps=REPS, curve_reps=100)  # the same evaluations
    assert read_record(path)["training_episodes"] == {"env_steps": [2000, 2500], "successes": "01"}
    (folder / "0.monitor.csv").unlink()  # a record without them, as far, does not take them away
    curves, notes = load_run_curves(grid, MAZE, records)
    assert "has the training episodes that" in notes[0] and curves[0].training is not None
    assert not update_record(records, record_of_run(read_run_folder(folder)))
    assert "training_episodes" in read_record(path)
    record = read_record(path)
    record["training_episodes"]["successes"] += "1"
    path.write_text(json.dumps(record))
    with pytest.raises(UserError, match="training_episodes lack env_steps and successes of one length"):
        read_record(path)


def handcrafted_record(algo: str, seed: int, reached: int, training: str | None = None) -> dict:
    """A run record with evaluations every 100k env steps to ``reached``, each at 0.5, and with ``training``
    (when given) one training episode ending every 20k env steps, of these successes."""
    steps = list(range(100_000, reached + 1, 100_000))
    record = {
        "algo": algo, "env": MAZE, "seed": seed, "n_timesteps": reached, "finished": True, "hyperparams": {},
        "skills": None, "skills_sha256": None, "trained_agent": None,
        "args": {"eval_freq": 100_000, "eval_episodes": 10, "hyperparams": []},
        "evaluations": {
            "env_steps": steps, "successes": ["1100110010"] * len(steps), "mean_return": [50.0] * len(steps),
        },
        "wall_clock_s": None, "machine": "test machine", "source": "elsewhere", "recorded": "now",
    }  # fmt: skip
    if training is not None:
        record["training_episodes"] = {
            "env_steps": [20_000 * (i + 1) for i in range(len(training))], "successes": training,
        }  # fmt: skip
    return record


def test_a_resumed_run_replaces_its_record_only_once_its_training_episodes_reach_as_far(tmp_path):
    records = tmp_path / "runs"
    path = record_path(records, "sac", MAZE, 0)
    stopped = {**handcrafted_record("sac", 0, 300_000, "0" * 19), "finished": False}  # episodes to 380k

    def with_last_episode_at(env_steps: int) -> dict:
        ends = stopped["training_episodes"]["env_steps"][:-1] + [env_steps]
        return {**stopped, "training_episodes": {"env_steps": ends, "successes": "0" * 19}}

    assert update_record(records, stopped)
    # resumed from its 360k checkpoint (past its last evaluation) and stopped again at 370k
    assert not update_record(records, with_last_episode_at(370_000))
    assert read_record(path) == stopped
    assert update_record(records, with_last_episode_at(390_000))
    assert read_record(path) == with_last_episode_at(390_000)


def test_the_training_episodes_success_is_a_window_before_each_budget(tmp_path):
    records = tmp_path / "runs"
    update_record(records, handcrafted_record("skimo", 0, 200_000, "0001101111"))
    update_record(records, handcrafted_record("skimo", 1, 200_000, "1111111111"))
    update_record(records, handcrafted_record("skimo", 2, 200_000))  # recorded before they were kept
    update_record(records, handcrafted_record("skimo", 3, 100_000, "1111111111"))  # evaluated to 100k only
    update_record(records, handcrafted_record("spirl", 0, 200_000, "0000000000"))
    curves, _ = load_run_curves(tmp_path / "gone", MAZE, records)
    result = aggregate(curves, budgets=[100_000, 200_000], reps=REPS)
    # seed 0: the episodes that ended at 20k ... 100k (00011) count at 100k, those at 120k ... 200k (01111) at
    # 200k; seed 3 counts only where its evaluations reach
    at_100k, at_200k = table(result, "skimo", 100_000), table(result, "skimo", 200_000)
    assert at_100k["training_episodes"]["iqm"] == pytest.approx((0.4 + 1.0 + 1.0) / 3)
    assert at_100k["training_episodes"]["seeds"] == [0, 1, 3] and at_100k["training_episodes"]["n_seeds"] == 3
    assert at_200k["training_episodes"]["iqm"] == pytest.approx((0.8 + 1.0) / 2)
    assert at_200k["training_episodes"]["seeds"] == [0, 1]
    low, high = at_200k["training_episodes"]["ci_low"], at_200k["training_episodes"]["ci_high"]
    assert low == pytest.approx(0.8) and high == pytest.approx(1.0)  # two seeds: a resample is 0.8, 0.9 or 1
    # the evaluations, of every seed, as before
    assert at_200k["iqm"] == pytest.approx(0.5) and at_200k["seeds"] == [0, 1, 2]
    assert table(result, "spirl", 200_000)["training_episodes"]["iqm"] == 0.0
    p_training = result[P_IMPROVEMENT_TRAINING_KEY]
    assert p_training["by_budget"]["200000"] == {
        "value": 1.0, "ci_low": 1.0, "ci_high": 1.0, "n_seeds": {"skimo": 2, "spirl": 1},
    }  # fmt: skip
    assert p_training["budget"] == 200_000 and p_training["by_budget"]["100000"]["n_seeds"]["skimo"] == 3
    assert result[P_IMPROVEMENT_KEY]["value"] == 0.5  # every evaluation alike: ties count half
    assert result[P_IMPROVEMENT_KEY]["n_seeds"] == {"skimo": 3, "spirl": 1}
    training = result["protocol"]["training_episodes"]
    assert training["seeds"] == {"skimo": [0, 1, 3], "spirl": [0]} and training["window_env_steps"] == 100_000
    assert "ended in the 100000 env steps up to each budget" in training["metric"]
    curve = curve_estimates(curves, step=100_000, reps=200)["skimo"]["training_episodes"]
    assert curve["env_steps"] == [100_000, 200_000] and curve["n_seeds"] == [3, 2]
    assert curve["iqm"] == pytest.approx([0.8, 0.9])


def test_the_records_folder_is_committed_not_ignored():
    """The records are the benchmark's data: git must not ignore them (a `runs/` rule once did)."""
    import shutil
    import subprocess

    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    probe = REPO / RECORDS_FOLDER / "spirl" / "probe.json"
    done = subprocess.run(["git", "check-ignore", "-q", str(probe)], cwd=REPO, check=False)
    assert done.returncode == 1, f"git ignores {probe.parent}: fix .gitignore"


def test_every_committed_record_is_of_its_algorithms_shipped_configuration():
    """A row of the README is what ``--algo NAME`` runs today: a record made under another configuration of
    its algorithm (a changed default, an entry renamed, skills trained again) must be moved or run again."""
    from sb3_skills.experiment.algos import get_algo
    from sb3_skills.experiment.hyperparams import algo_hyperparams
    from sb3_skills.experiment.run_folder import weights_sha256
    from sb3_skills.skills.checkpoint import load_skills

    paths = sorted((REPO / RECORDS_FOLDER).glob("*/*.json"))
    assert paths, "no committed records"
    sha_of: dict[Path, str] = {}
    for path in paths:
        record = json.loads(path.read_text())
        spec = get_algo(record["algo"])
        assert path.parent.name == spec.name, f"{path} is a record of {spec.name}"
        shipped = algo_hyperparams(spec, record["env"])
        shipped.pop("n_timesteps", None)
        assert record["hyperparams"] == shipped, f"{path} is not of {spec.config_path().name} + its kwargs"
        assert record["args"]["hyperparams"] == [], f"{path} was run with -params"
        if spec.uses_skill_env:
            skills_path = spec.default_skills_path()
            assert record["skills"] == skills_path.name, path
            if record["skills_sha256"] is None:
                continue  # recorded before the digest was kept
            if skills_path not in sha_of:
                sha_of[skills_path] = weights_sha256(load_skills(skills_path))
            assert record["skills_sha256"] == sha_of[skills_path], f"{path}: the shipped skills changed since"


def test_the_readme_section_comes_from_the_json(tmp_path):
    import json

    for seed in range(5):
        folder = write_run(tmp_path / "grid", "skimo", seed, [500_000, 1_000_000], [0.2, 0.6])
        if seed < 4:  # one episode every 50k env steps: at 450k and 500k "10", at 950k and 1M "11"
            episodes = enumerate("0" * 8 + "10" + "0" * 8 + "11")
            write_monitor(folder, 0, [(50_000, i + 1.0, c == "1") for i, c in episodes])
        write_run(tmp_path / "grid", "spirl", seed, [500_000, 1_000_000], [0.0, 0.1])
    success, _, _ = aggregate_grid(tmp_path / "grid", budgets=[500_000, 1_000_000], reps=REPS, curve_reps=200)
    bench = tmp_path / "benchmarks"
    bench.mkdir()
    (bench / "maze_success.json").write_text(json.dumps(success))
    (bench / "planner.json").write_text(
        json.dumps({"ms_per_decision": 117.94, "train_env_steps_per_s": 77.5})
    )
    end_to_end = {
        "minutes": 83.4,
        "install_minutes": 2.1,
        "train_minutes": 81.3,
        "trained_at_env_steps": 150_000,
        "success_threshold": 0.7,
        "evaluations": [{"env_steps": 150_000, "success_rate": 0.9}],
    }
    (bench / "end_to_end.json").write_text(json.dumps(end_to_end))
    skills = {
        "skimo": {"pretrain_minutes": 55.9, "pretrain_steps": 40_000},
        "skimo_long": {"pretrain_minutes": 248.7, "pretrain_steps": 70_000},
        "spirl": {"pretrain_minutes": None, "pretrain_steps": None},  # a checkpoint without the metadata
    }
    (bench / "skills.json").write_text(json.dumps(skills))
    section = readme.render(bench)
    assert (
        "- skill pretraining: SkiMo: 56 min for 40k steps; SkiMo on longer-pretrained skills: 249 min for "
        "70k steps (`benchmarks/skills.json`)"
    ) in section
    assert "trained SkiMo agent (its first evaluation with success >= 0.7): 83 min (install 2 min" in section
    assert "81 min of the main job to 150k env steps" in section
    end_to_end.update(minutes=None, train_minutes=None, trained_at_env_steps=None)
    (bench / "end_to_end.json").write_text(json.dumps(end_to_end))
    assert "not reached; no evaluation up to 150k env steps had success >= 0.7" in readme.render(bench)
    # the paper's value beside the training episodes', the same protocol; the evaluations beside them
    assert (
        "| SkiMo | train. **0.50** [0.50, 0.50]; eval. **0.20** [0.20, 0.20]; 5 seeds (train.: 4) "
        "| train. **1.00** [1.00, 1.00] (paper: 0.57); eval. **0.60** [0.60, 0.60]; 5 seeds (train.: 4) |"
    ) in section
    assert (
        "| SPiRL | train. not recorded; eval. **0.00** [0.00, 0.00]; 5 seeds "
        "| train. not recorded (paper: ~0.05); eval. **0.10** [0.10, 0.10]; 5 seeds |"
    ) in section
    assert (
        "| TD-MPC (flat SkiMo, H = 1) | - (paper: ~0) | - (paper: ~0) |" in section
    )  # not run: the gap shows
    assert "| SAC (flat) | - | - |" in section  # not run and no paper value: a row all the same
    on_the_evaluations = "beats a SPiRL run on the evaluations (rliable's probability of improvement): "
    assert (
        f"{on_the_evaluations}at 0.5M env steps **1.00** [1.00, 1.00] (5 against 5 seeds); "
        "at 1M env steps **1.00** [1.00, 1.00] (5 against 5 seeds)."
    ) in section
    # one budget with too few seeds on a side says so; a file from before by_budget shows its largest budget
    few = json.loads(json.dumps(success))
    few[P_IMPROVEMENT_KEY]["by_budget"]["1000000"]["n_seeds"]["skimo"] = 2
    (bench / "maze_success.json").write_text(json.dumps(few))
    assert (
        "at 1M env steps **1.00** [1.00, 1.00] (2 against 5 seeds, too few to settle it)."
        in readme.render(bench)
    )
    del few[P_IMPROVEMENT_KEY]["by_budget"]
    (bench / "maze_success.json").write_text(json.dumps(few))
    assert f"{on_the_evaluations}at 1M env steps **1.00** [1.00, 1.00] (5 against 5 seeds)." in readme.render(
        bench
    )
    assert (
        "on the training episodes (rliable's probability of improvement): not computed yet, as no budget has "
        "runs of both"
    ) in section
    # no skimo_long runs: its pair is in the JSON with no value
    assert (
        "Probability that a SkiMo on longer-pretrained skills run beats a SkiMo with log pi in its plans' "
        "score run on the evaluations "
        "(rliable's probability of improvement): not computed yet"
    ) in section
    (bench / "maze_success.json").write_text(json.dumps({**success, P_IMPROVEMENT_KEY: None}))
    assert (
        "beats a SPiRL run on the evaluations (rliable's probability of improvement): not computed yet"
    ) in readme.render(bench)
    assert (
        "train.: the fraction of a run's training episodes (the exploring policy) that ended in the 100k env "
        "steps up to the budget, the SkiMo paper's measure"
        in section
        and "recorded with their training episodes (skimo 0-3;" in section
        and "eval.: 10 deterministic evaluation episodes every 50k env steps" in section
        and "seeds: skimo 0-4" in section
    )
    # a maze_success.json from before the training episodes were kept: the evaluations alone
    before = {
        key: value
        for key, value in success.items()
        if key in ("skimo", "spirl", P_IMPROVEMENT_KEY, "protocol")
    }
    for algo in ("skimo", "spirl"):
        before[algo] = {
            budget: {k: v for k, v in cell.items() if k != "training_episodes"}
            for budget, cell in success[algo].items()
        }
    before["protocol"] = {k: v for k, v in success["protocol"].items() if k != "training_episodes"}
    (bench / "maze_success.json").write_text(json.dumps(before))
    old = readme.render(bench)
    assert "| SkiMo | train. not recorded; eval. **0.20** [0.20, 0.20]; 5 seeds |" in old
    assert "on the training episodes" not in old and "Protocol: 10 deterministic evaluation episodes" in old
    (bench / "maze_success.json").write_text(json.dumps(success))
    assert "118 ms per decision" in section and "77.5 env steps/s" in section
    text = f"# title\n\n{readme.START}\nold\n{readme.END}\n\n## next\n"
    updated = readme.replace_section(text, section)
    assert updated.startswith(f"# title\n\n{readme.START}\n<!-- generated") and updated.endswith(
        f"{readme.END}\n\n## next\n"
    )
    assert readme.replace_section(updated, section) == updated  # what --check compares
    with pytest.raises(ValueError, match="results:start"):
        readme.replace_section("# no markers\n", section)
    assert "No benchmark grid has been aggregated yet" in readme.render(tmp_path / "empty")
    old_protocol = {**success["protocol"], "env_steps_reached": {"skimo": [500_000, 1_000_000]}}
    (bench / "maze_success.json").write_text(json.dumps({**success, "protocol": old_protocol}))
    with pytest.raises(UserError, match="predates the env steps each seed reached"):
        readme.render(bench)


def test_the_aggregate_pictures_are_drawn_from_the_json(tmp_path):
    from sb3_skills.benchmark.plots import budgets_with_runs, plot_intervals, plot_sample_efficiency

    for seed in range(3):
        folder = write_run(tmp_path / "grid", "skimo", seed, [500_000, 1_000_000], [0.2, 0.6])
        write_monitor(folder, 0, [(50_000, i + 1.0, i % 2 == 0) for i in range(20)])
        write_run(tmp_path / "grid", "sac", seed, [500_000], [0.0])
    success, curves, _ = aggregate_grid(
        tmp_path / "grid", budgets=[500_000, 1_000_000, 2_000_000], reps=200, curve_reps=200
    )
    assert budgets_with_runs(success) == ["500000", "1000000"]  # no run reached 2M: no panel for it
    # at 500k the episodes that ended at 450k and 500k, "10"; at 1M "10" too: the dashed curve
    assert curves["skimo"]["training_episodes"]["iqm"] == pytest.approx([0.5, 0.5])
    assert curves["sac"]["training_episodes"]["env_steps"] == []
    for seed in range(2):  # SkiMo with its authors' settings shares SkiMo's paper values
        write_run(tmp_path / "grid", "skimo_authors", seed, [500_000], [0.0])
    _, curves, _ = aggregate_grid(tmp_path / "grid", budgets=[500_000], reps=200, curve_reps=200)
    figure = plot_sample_efficiency(curves, tmp_path / "curves.png")
    crosses = [line.get_xydata().tolist() for line in figure.axes[0].lines if line.get_marker() == "x"]
    assert crosses == [[[1.0, 0.57]], [[1.5, 0.96]], []]  # each drawn once, then the legend's marker
    plot_intervals(success, tmp_path / "intervals.png")
    for name in ("curves.png", "intervals.png"):
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")


def test_the_committed_readme_matches_the_committed_json():
    """The README's results section is what scripts/readme_results.py makes of benchmarks/*.json today."""
    text = (REPO / "README.md").read_text()
    section = readme.render(REPO / "benchmarks")
    assert readme.replace_section(text, section) == text, "run python scripts/readme_results.py"


def test_the_aggregate_script_runs_on_a_grid_and_prints_both_comparisons(tmp_path):
    """scripts/aggregate.py itself, end to end (its imports and printing, not only the library)."""
    import subprocess
    import sys

    for seed in range(3):
        for algo, final in (("skimo", 0.8), ("spirl", 0.2), ("skimo_authors", 0.5)):
            write_run(tmp_path / "grid", algo, seed, [500_000], [final])
    out, curves_out = tmp_path / "success.json", tmp_path / "curves.json"
    done = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "aggregate.py"), "-f", str(tmp_path / "grid"),
         "--records", "none", "--budgets", "500000", "--reps", "100", "--curve-reps", "50",
         "--out", str(out), "--curves-out", str(curves_out)],
        capture_output=True, text=True, check=False, cwd=REPO,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "P(skimo > spirl), eval. at 500000 env steps: 1.00" in done.stdout
    assert "P(skimo > skimo_authors), eval. at 500000 env steps: 1.00" in done.stdout
    success = json.loads(out.read_text())
    assert success["skimo"]["500000"]["iqm"] == pytest.approx(0.8)
    assert json.loads(curves_out.read_text())["spirl"]["iqm"] == pytest.approx([0.2])


def test_the_table_says_how_far_the_runs_that_stopped_short_of_a_budget_got():
    """A row whose runs have not reached a budget says, in the first such cell, how many seeds got how far;
    cells with a value, later cells and algorithms without runs stay as they are."""
    empty = {"iqm": None, "n_seeds": 0, "training_episodes": {"iqm": None, "n_seeds": 0}}
    done = {"iqm": 0.5, "ci_low": 0.4, "ci_high": 0.6, "n_seeds": 2, "training_episodes": {"iqm": None}}
    success = {
        "skimo": {"500000": done, "1000000": empty, "1500000": empty},
        "skimo_long": {"500000": empty, "1000000": empty, "1500000": empty},
        "protocol": {
            "env_steps_reached": {
                "skimo": {"0": 500_004, "1": 500_090},
                "skimo_long": {"0": 357_564, "1": 354_691},
            }
        },
    }
    rows = {}
    for line in readme.success_table(success)[2:]:
        label, *cells = line.strip("| ").split(" | ")
        rows[label] = cells
    assert rows["SkiMo"][0].startswith("train. not recorded") and "reached" not in rows["SkiMo"][0]
    assert rows["SkiMo"][1] == "- (paper: 0.57); 2 seeds reached 0.5M"
    assert rows["SkiMo"][2] == "- (paper: 0.96)"
    assert rows["SkiMo on longer-pretrained skills"][0] == "-; 2 seeds reached 0.35-0.36M"
    assert "reached" not in rows["SkiMo on longer-pretrained skills"][1]
    assert not any("reached" in cell for cell in rows["SAC (flat)"])


def test_the_cells_the_grid_has_still_to_fill_say_what_a_run_costs_and_whether_it_fits_a_stint():
    """With the grid file's runs, the table marks the cells whose runs take longer than a stint at the rate
    the algorithm's runs went, and a second table lists every algorithm with runs still to make."""
    empty = {"iqm": None, "n_seeds": 0, "training_episodes": {"iqm": None, "n_seeds": 0}}
    done = {"iqm": 0.5, "ci_low": 0.4, "ci_high": 0.6, "n_seeds": 2, "training_episodes": {"iqm": None}}
    success = {
        "skimo": {"500000": done, "1000000": empty},
        "spirl": {"500000": done, "1000000": done},
        "protocol": {
            "env_steps_reached": {"skimo": {"0": 500_004, "1": 500_090, "3": 210_000}, "spirl": {"0": 1e6}},
            "wall_clock_per_run": {  # skimo: 1M in 3.2 h, longer than a stint; spirl: 1M in 0.3 h
                "skimo": {"median_env_steps_per_s": 87.0},
                "spirl": {"median_env_steps_per_s": 836.8},
            },
        },
    }
    grid = {
        "skimo": {0: 1_000_000, 1: 1_000_000, 2: 500_000, 3: 500_000},
        "spirl": {0: 1_000_000},
        "sac": {0: 500_000},
    }
    rows = {}
    for line in readme.success_table(success, grid)[2:]:
        label, *cells = line.strip("| ").split(" | ")
        rows[label] = cells
    # 0.5M: seeds 2 and 3 to run, 1.6 h each, which fits; 1M: seeds 0 and 1, 3.2 h each, which does not
    assert not rows["SkiMo"][0].endswith(readme.LONGER_LIVED)
    assert rows["SkiMo"][1] == f"- (paper: 0.57); 3 seeds reached 0.21-0.5M; {readme.LONGER_LIVED}"
    assert readme.LONGER_LIVED not in " ".join(rows["SPiRL"] + rows["SAC (flat)"])  # done; not timed
    assert readme.LONGER_LIVED not in " ".join(readme.success_table(success))  # no grid: no marks
    remaining = readme.remaining_table(success, grid)
    assert remaining[0].startswith("Still to run (`benchmarks/comparison.yml`)")
    assert remaining[4:] == [
        "| SkiMo | seeds 0-1 to 1M; seeds 2-3 to 0.5M | seeds 0-1 at 0.5M, seed 2 not run, seed 3 at 0.21M "
        f"| about 3.2 h to 1M (87 env steps/s) | no: {readme.LONGER_LIVED}, or a GPU |",
        "| SAC (flat) | seed 0 to 0.5M | seed 0 not run | not timed yet: no runs | - |",
    ]  # SPiRL has nothing left to run: no row
    assert readme.remaining_table(success, {"spirl": {0: 1_000_000}}) == []
