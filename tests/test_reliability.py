"""Reliability: one-sentence errors of the tools, resuming killed runs, non-finite values, same seed same
run."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
import yaml
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.save_util import load_from_pkl

import sb3_skills  # noqa: F401
from sb3_skills.common.errors import NonFiniteError, UserError, check_finite
from sb3_skills.common.files import AtomicCSVOutputFormat
from sb3_skills.data import collect_dataset
from sb3_skills.envs.maze import PointMazeTaskEnv
from sb3_skills.experiment import callbacks
from sb3_skills.experiment.algos import ALGOS
from sb3_skills.experiment.callbacks import EnvStepCheckpointCallback, stop_at_checkpoint_on_signal
from sb3_skills.experiment.evaluate import evaluate, evaluate_parser
from sb3_skills.experiment.run_folder import lock_run_folder, run_folder_holder
from sb3_skills.experiment.train import train, train_parser
from sb3_skills.skills.checkpoint import save_skills
from sb3_skills.skimo.buffers import SequenceReplayBuffer
from sb3_skills.skimo.world_model import SkillWorldModel
from sb3_skills.spirl.policies import SPiRLPolicy
from tests.conftest import script_env
from tests.test_data import NaNAfter30Steps, _write_dataset
from tests.test_skill_env import tiny_skills
from tests.test_train import MAZE, TINY_HYPERPARAMS

REPO = Path(__file__).resolve().parents[1]
RUN = "sb3_skills-PointMaze40-v0"

# --- bad inputs to the command-line tools ----------------------------------------------------------------

# (id, script, arguments, what the one line on stderr must say). {fix} is a folder of prepared inputs
# shared by all rows, {work} the row's own empty working directory (the subprocess's cwd).
TRAIN = ["--algo", "spirl", "-conf", "{fix}/tiny.yml", "--seed", "0", "--verbose", "0", "-f", "{work}/logs"]
HELD = "{fix}/held/spirl/" + RUN + "_1"  # a finished run folder, locked while the rows run
BAD_INPUTS = [
    ("missing skills", "train", [*TRAIN, "--skills", "{fix}/none.safetensors"], "does not exist"),
    ("truncated skills", "train", [*TRAIN, "--skills", "{fix}/cut.safetensors"], "truncated or corrupt"),
    (
        "skills of other state size",
        "train",
        [*TRAIN, "--skills", "{fix}/six_d.safetensors"],
        "expects 6-d obs",
    ),
    (
        "skills longer than an episode",
        "train",
        [*TRAIN, "--skills", "{fix}/long.safetensors"],
        "longer than an",
    ),
    (
        "spirl skills for skimo",
        "train",
        [*TRAIN, "--algo", "skimo", "--skills", "{fix}/spirl.safetensors"],
        "needs a skimo skill checkpoint",
    ),
    ("unknown algorithm", "train", [*TRAIN, "--algo", "nope"], "Unknown algorithm 'nope'; choose one of"),
    ("unknown algorithm to evaluate", "evaluate", ["{fix}/agent.zip", "--algo", "nope"], "Unknown algorithm"),
    ("unknown env", "train", [*TRAIN, "--env", "Nope-v9"], "Unknown env id 'Nope-v9'"),
    (
        "unknown hyperparameter",
        "train",
        [*TRAIN, "-params", "batch_sise:64"],
        "Unknown hyperparameter 'batch_sise'",
    ),
    ("bad value in a zoo config", "train", [*TRAIN, "-conf", "{fix}/bad_value.yml"], "buffer_size = 'big'"),
    ("zero env steps", "train", [*TRAIN, "-n", "0"], "must be a positive number of env steps, got 0"),
    ("cuda without a gpu", "train", [*TRAIN, "--device", "cuda"], "no CUDA GPU"),
    ("resume a folder that is no run", "train", ["--resume", "{fix}"], "is not a run folder"),
    ("log folder under a file", "train", [*TRAIN, "-f", "{fix}/a_file/logs"], "cannot be written"),
    (
        "evaluate a corrupt zip",
        "evaluate",
        ["{fix}/agent.zip", "--algo", "spirl"],
        "is not a readable spirl model",
    ),
    (
        "evaluate truncated skills",
        "evaluate_skills",
        ["--skills", "{fix}/cut.safetensors"],
        "truncated or corrupt",
    ),
    ("missing dataset", "pretrain", ["--dataset", "test/none-v0"], "No local Minari dataset 'test/none-v0'"),
    (
        "dataset of 6-d observations",
        "pretrain",
        ["--dataset", "test/six-v0"],
        r"observations of shape \(6,\)",
    ),
    ("truncated dataset", "pretrain", ["--dataset", "test/cut-v0"], "corrupt or truncated"),
    (
        "dataset with a NaN observation",
        "pretrain",
        ["--dataset", "test/nan-v0"],
        r"^error: The dataset test/nan-v0 cannot be used: episode 0 has nan in its observations at step 7\.$",
    ),
    (
        "dataset whose loss overflows",
        "pretrain",
        ["--dataset", "test/huge-v0", "--no-progress"],
        r"^error: Pretraining stopped: bc became inf at step 1; no checkpoint of this run was written\.$",
    ),
    (
        "skills with a NaN tensor",
        "train",
        [*TRAIN, "--skills", "{fix}/nan.safetensors"],
        r"nan\.safetensors cannot be used: tensor 'prior_net\.0\.weight' holds nan, so pretrain again",
    ),
    (
        "resume a run folder being written",
        "train",
        ["--resume", HELD, "-n", "200"],  # an extension, which would rewrite config.yml and args.yml
        r"^error: The run folder \S+_1 is being written by pid \d+ on \S+; wait for that run to end",
    ),
    (
        "trained agent in a run folder being written",
        "train",
        [*TRAIN, "-i", f"{HELD}/{RUN}.zip"],
        r"is in the run folder \S+_1, which pid \d+ on \S+ is writing; wait for that run to end\.$",
    ),
    (
        "collect no episodes",
        "collect_data",
        ["--episodes", "0", "--dataset-id", "test/x-v0"],
        "--episodes must be",
    ),
]


def _listing(folder: Path) -> list[tuple[str, bytes | None]]:
    """Every path under ``folder``, with a file's bytes."""
    paths = folder.rglob("*")
    return sorted((str(p.relative_to(folder)), p.read_bytes() if p.is_file() else None) for p in paths)


@pytest.fixture(scope="module")
def bad_input_outcomes(tmp_path_factory):
    """Runs every row of BAD_INPUTS as a subprocess, four at a time (most of a row's time is imports)."""
    fix = tmp_path_factory.mktemp("inputs")
    save_skills(tiny_skills(), fix / "spirl.safetensors")
    save_skills(tiny_skills(obs_dim=6), fix / "six_d.safetensors")
    save_skills(tiny_skills(horizon=2500), fix / "long.safetensors")
    broken = tiny_skills()
    with th.no_grad():
        broken.prior_net[0].weight[3, 1] = float("nan")
    save_skills(broken, fix / "nan.safetensors")
    whole = (fix / "spirl.safetensors").read_bytes()
    (fix / "cut.safetensors").write_bytes(whole[: len(whole) // 2])
    (fix / "agent.zip").write_bytes(b"PK\x03\x04 a cut-off zip")
    (fix / "a_file").write_text("a regular file")
    (fix / "tiny.yml").write_text(yaml.safe_dump({MAZE: {**TINY_HYPERPARAMS, "n_timesteps": 100}}))
    (fix / "bad_value.yml").write_text(yaml.safe_dump({MAZE: {**TINY_HYPERPARAMS, "buffer_size": "big"}}))
    datasets = fix / "datasets"
    # No PYTHONWARNINGS=ignore: no row prints a library warning, and the test would see it if one did.
    env = script_env(MINARI_DATASETS_PATH=str(datasets))
    with pytest.MonkeyPatch.context() as patch, warnings.catch_warnings():
        patch.setenv("MINARI_DATASETS_PATH", str(datasets))
        warnings.simplefilter("ignore", UserWarning)  # Minari: no author, e-mail or code permalink
        collect_dataset("test/cut-v0", n_episodes=2, seed=0, progress=False)
        _write_dataset("test/six-v0", np.zeros((61, 6), dtype=np.float32), gym.spaces.Box(-10, 10, (6,)))
        unbounded = gym.spaces.Box(-np.inf, np.inf, (4,))
        nan_at_step_7 = np.ones((61, 4), dtype=np.float32)
        nan_at_step_7[7, 2] = np.nan
        _write_dataset("test/nan-v0", nan_at_step_7, unbounded)
        # finite, but the squared error of actions of 1e20 overflows float32 in the first batch
        huge = np.full((120, 2), 1e20, dtype=np.float32)
        _write_dataset("test/huge-v0", np.ones((121, 4), np.float32), unbounded, actions=huge, n_episodes=3)
    data_file = next((datasets / "test" / "cut-v0" / "data").iterdir())
    with open(data_file, "r+b") as f:
        f.truncate(data_file.stat().st_size // 2)
    held = Path(HELD.format(fix=fix))
    spirl = ["--algo", "spirl", "-conf", str(fix / "tiny.yml"), "--skills", str(fix / "spirl.safetensors")]
    argv = [*spirl, "--seed", "0", "--verbose", "0", "-f", str(fix / "held"), "--save-freq", "100"]
    assert train(train_parser().parse_args(argv)) == held

    def run_row(row):
        name, script, argv, _ = row
        work = tmp_path_factory.mktemp("work")
        argv = [a.format(fix=fix, work=work) for a in argv]
        done = subprocess.run(
            [sys.executable, str(REPO / "scripts" / f"{script}.py"), *argv],
            cwd=work,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
        return name, (done, _listing(work))

    rows = [row for row in BAD_INPUTS if not (row[0] == "cuda without a gpu" and th.cuda.is_available())]
    with lock_run_folder(held), ThreadPoolExecutor(max_workers=4) as pool:  # this process holds it
        before = _listing(fix)
        outcomes = dict(pool.map(run_row, rows))
        return outcomes, before, _listing(fix)


@pytest.mark.parametrize(("name", "script", "argv", "message"), BAD_INPUTS, ids=[r[0] for r in BAD_INPUTS])
def test_bad_input_is_one_sentence_and_leaves_nothing(bad_input_outcomes, name, script, argv, message):
    if name == "cuda without a gpu" and th.cuda.is_available():
        pytest.skip("a GPU is present")
    outcomes, inputs_before, inputs_after = bad_input_outcomes
    done, left = outcomes[name]
    lines = done.stderr.splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in done.stderr
    assert re.search(message, lines[0]), lines[0]
    assert lines[0].endswith("."), lines[0]  # a sentence, not a cut-off library message
    assert done.stdout == ""
    assert left == []  # nothing written in the working directory (no run folder, no dataset, no picture)
    assert inputs_after == inputs_before


# --- resuming a killed run --------------------------------------------------------------------------------

TINY_SKIMO = {
    "policy": "SkiMoPolicy",
    "learning_starts": 100,
    "train_every": 100,
    "gradient_steps": 2,
    "batch_size": 8,
    "sequence_length": 3,
    "planner_kwargs": {"n_samples": 16, "n_policy": 4, "n_elites": 4, "iterations": 2, "horizon": 3},
}


def _tiny_run_argv(tmp_path, algo, log_folder, n_timesteps, *extra):
    """A tiny run of ``algo`` on the maze: its skills and config file are made once in ``tmp_path``."""
    skills, conf = tmp_path / f"{algo}.safetensors", tmp_path / f"{algo}.yml"
    if not skills.exists():
        save_skills(tiny_skills(method=algo), skills)
        conf.write_text(yaml.safe_dump({"default": TINY_SKIMO if algo == "skimo" else TINY_HYPERPARAMS}))
    return [
        "--algo", algo, "--skills", str(skills), "-conf", str(conf), "-f", str(log_folder), "--seed", "0",
        "-n", str(n_timesteps), "--verbose", "0", "--eval-episodes", "1", *extra,
    ]  # fmt: skip


def _train(tmp_path, algo, log_folder, n_timesteps, *extra):
    return train(train_parser().parse_args(_tiny_run_argv(tmp_path, algo, log_folder, n_timesteps, *extra)))


# The maze with episodes of 150 env steps, so that some end before the kill and some after
gym.register("tests/ShortMaze-v0", entry_point=PointMazeTaskEnv, max_episode_steps=150)
SHORT = "tests-ShortMaze-v0"
LAUNCH_SHORT_MAZE = (  # scripts/train.py in a process that knows the short maze
    "import runpy, sys, gymnasium as gym; import sb3_skills.envs.maze as maze; "
    "gym.register('tests/ShortMaze-v0', entry_point=maze.PointMazeTaskEnv, max_episode_steps=150); "
    f"sys.argv = ['train.py', *sys.argv[1:]]; runpy.run_path({str(REPO / 'scripts' / 'train.py')!r}, "
    "run_name='__main__')"
)


@pytest.mark.parametrize("algo", ["spirl", "skimo"])
def test_a_killed_run_resumes_to_where_it_would_have_ended(tmp_path, algo):
    n, flags = 800, ["--env", "tests/ShortMaze-v0", "--save-freq", "200", "--eval-freq", "400"]
    argv = _tiny_run_argv(tmp_path, algo, tmp_path / "killed", n, *flags)
    run_dir = tmp_path / "killed" / algo / f"{SHORT}_1"
    process = subprocess.Popen(
        [sys.executable, "-c", LAUNCH_SHORT_MAZE, *argv], cwd=tmp_path, env=script_env()
    )
    try:
        while not (run_dir / "resume.yml").exists() and process.poll() is None:
            time.sleep(0.01)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL and not (run_dir / f"{SHORT}.zip").exists()
    killed_at = yaml.safe_load((run_dir / "resume.yml").read_text())["env_steps"]
    assert killed_at in (200, 400, 600)
    config = (run_dir / "config.yml").read_text()

    assert train(train_parser().parse_args(["--resume", str(run_dir), "--verbose", "0"])) == run_dir
    reference = _train(tmp_path, algo, tmp_path / "whole", n, *flags)
    updates, buffers = [], []
    for folder in (run_dir, reference):
        assert (folder / "config.yml").read_text() == config
        model = ALGOS[algo].algo_class.load(folder / f"{SHORT}.zip", device="cpu")
        assert model.num_timesteps == n
        updates.append(model._n_updates)
        buffers.append(load_from_pkl(folder / f"rl_model_replay_buffer_{n}_steps.pkl"))
        assert buffers[-1].size() == n // 10  # skills of H = 10 env steps (150 is a multiple of 10)
        assert list(np.load(folder / "evaluations.npz")["timesteps"]) == [400, 800]
        assert sorted(p.name for p in folder.glob("*.pkl")) == [f"rl_model_replay_buffer_{n}_steps.pkl"]
        assert not list(folder.glob(".*.tmp"))
    assert updates[0] == updates[1] > 0
    # the Monitor CSV keeps the episodes that ended by the checkpoint, loses the interrupted one, continues
    episodes = pd.read_csv(run_dir / "0.monitor.csv", skiprows=1)
    assert list(episodes["l"]) == [150] * (killed_at // 150 + (n - killed_at) // 150)
    assert len((run_dir / "command.txt").read_text().splitlines()) == 2  # the first command and the resume
    assert (run_dir / f"progress_from_{killed_at}.csv").is_file()
    # the episode cut by the kill ends in the buffer, so no sequence joins it to the next one
    cut = killed_at // 10 - 1
    assert buffers[0].dones[cut, 0] == buffers[0].timeouts[cut, 0] == 1 and buffers[1].dones[cut, 0] == 0
    if algo == "skimo":  # SkiMo's sequence buffer round-trips through SB3's pickle
        assert isinstance(buffers[0], SequenceReplayBuffer)
        assert buffers[0].sample_sequences(4, 3).mask.shape == (4, 3)


@pytest.mark.parametrize(("algo", "rollout"), [("spirl", 10), ("skimo", 100)])
def test_a_sigterm_stops_the_run_after_a_checkpoint_at_its_next_rollout_boundary(tmp_path, algo, rollout):
    """No env step is lost: the run saves where it stopped (a rollout is one skill of SPiRL, train_every env
    steps of SkiMo), exits 130 saying so, and resumes to the run of the whole budget (the same updates)."""
    n, flags = 800, ["--env", "tests/ShortMaze-v0", "--save-freq", "100000", "--eval-freq", "-1"]
    argv = _tiny_run_argv(tmp_path, algo, tmp_path / "stopped", n, *flags)
    run_dir = tmp_path / "stopped" / algo / f"{SHORT}_1"
    monitor = run_dir / "0.monitor.csv"
    process = subprocess.Popen(
        [sys.executable, "-c", LAUNCH_SHORT_MAZE, *argv],
        cwd=tmp_path,
        env=script_env(),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:  # once the first episode has ended (the Monitor's two header lines, then a row)
        while process.poll() is None and (not monitor.exists() or len(monitor.read_text().splitlines()) < 3):
            time.sleep(0.01)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 130 and not (run_dir / f"{SHORT}.zip").exists(), err
    stopped_at = yaml.safe_load((run_dir / "resume.yml").read_text())["env_steps"]
    assert 150 <= stopped_at < n and stopped_at % rollout == 0, stopped_at
    assert "Stopping at the next rollout boundary, after a checkpoint" in err
    assert err.strip().endswith(
        f"interrupted: stopped after the checkpoint of {stopped_at} env steps in {run_dir}; "
        f"`--resume {run_dir}` continues the run"
    )

    assert train(train_parser().parse_args(["--resume", str(run_dir), "--verbose", "0"])) == run_dir
    reference = _train(tmp_path, algo, tmp_path / "whole", n, *flags)
    resumed, whole = (
        ALGOS[algo].algo_class.load(f / f"{SHORT}.zip", device="cpu") for f in (run_dir, reference)
    )
    assert resumed.num_timesteps == whole.num_timesteps == n
    assert resumed._n_updates == whole._n_updates > 0


@pytest.mark.parametrize("interrupted", ["at 200", "at the budget"])
@pytest.mark.parametrize("algo", ["spirl", "skimo"])
def test_a_signal_at_an_evaluation_leaves_it_to_the_resumed_run(
    tmp_path, monkeypatch, capfd, algo, interrupted
):
    """A SIGTERM during an evaluation ends it without a record. At 200 env steps the run goes on to its
    checkpoint at the next rollout boundary (at 200 for SPiRL, whose rollout is one skill; at 300 for SkiMo,
    which trains every 150 env steps here) and stops there; at the budget, the last rollout ends, the final
    checkpoint is taken, and the run stops without its final model. The resumed run makes the evaluation on
    that checkpoint's model first, and goes on to the same end."""
    budget_evaluation = interrupted == "at the budget"
    evaluations_made = []

    def evaluation_interrupted_by_sigterm(*args, **kwargs):
        if budget_evaluation and not evaluations_made:
            evaluations_made.append(True)
            return evaluate_policy(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30)  # the handler raises in this thread, ending the sleep
        raise AssertionError("the SIGTERM did not stop the evaluation")

    monkeypatch.setattr(callbacks, "evaluate_policy", evaluation_interrupted_by_sigterm)
    flags = ["--save-freq", "100", "--eval-freq", "200"]
    if algo == "skimo":
        flags += ["-params", "train_every:150"]
    with pytest.raises(callbacks.TrainingStopped, match=r"stopped after the checkpoint of \d+ env steps"):
        _train(tmp_path, algo, tmp_path / "logs", 400, *flags)
    assert "the evaluation in progress is abandoned (the resumed run makes it)" in capfd.readouterr().err
    run_dir = tmp_path / "logs" / algo / f"{RUN}_1"
    stopped_at = yaml.safe_load((run_dir / "resume.yml").read_text())["env_steps"]
    expected = {"spirl": 400, "skimo": 450} if budget_evaluation else {"spirl": 200, "skimo": 300}
    assert stopped_at == expected[algo]
    assert not (run_dir / f"{RUN}.zip").exists()
    before = []
    if budget_evaluation:
        with np.load(run_dir / "evaluations.npz") as evaluations:
            before = evaluations["timesteps"].tolist()
        assert before == [200]

    monkeypatch.undo()
    resume = train_parser().parse_args(["--resume", str(run_dir), "--verbose", "0"])
    assert train(resume) == run_dir
    with np.load(run_dir / "evaluations.npz") as evaluations:
        made = evaluations["timesteps"].tolist()
    assert made == [*before, stopped_at, *([400] * (stopped_at < 400))]
    model = ALGOS[algo].algo_class.load(run_dir / f"{RUN}.zip", device="cpu")
    assert model.num_timesteps == {"spirl": 400, "skimo": 450}[algo]

    # resumed at its end with no evaluation left out (killed before its final model): nothing is made again
    (run_dir / f"{RUN}.zip").unlink()
    assert train(resume) == run_dir and (run_dir / f"{RUN}.zip").is_file()
    with np.load(run_dir / "evaluations.npz") as evaluations:
        assert evaluations["timesteps"].tolist() == made


def test_a_stop_before_an_evaluation_skips_it():
    evaluation = callbacks.EnvStepEvalCallback(eval_env=None, eval_freq=200)  # type: ignore[arg-type]
    evaluation.stop_requested = True
    evaluation.evaluate()  # returns before it touches the model or the env
    assert evaluation.timesteps == [] and evaluation.left_to_the_resumed_run and not evaluation.evaluating


def test_a_second_ctrl_c_stops_at_once_and_a_signal_in_an_evaluation_abandons_it(tmp_path):
    checkpoint = EnvStepCheckpointCallback(100, tmp_path)
    # all the handler reads and sets of an EnvStepEvalCallback
    evaluation = SimpleNamespace(evaluating=False, stop_requested=False, left_to_the_resumed_run=False)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with stop_at_checkpoint_on_signal(checkpoint, evaluation):  # type: ignore[arg-type]
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.1)
        assert checkpoint.stop_requested and evaluation.stop_requested
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # the handler raises in this thread, ending the sleep
    checkpoint.stop_requested = evaluation.stop_requested = False
    with stop_at_checkpoint_on_signal(checkpoint, evaluation):  # type: ignore[arg-type]
        evaluation.evaluating = True  # abandoned; the run goes on to its checkpoint
        with pytest.raises(callbacks.EvaluationAbandoned):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        assert checkpoint.stop_requested and evaluation.stop_requested
        os.kill(os.getpid(), signal.SIGTERM)  # the second changes nothing, in an evaluation or not
        time.sleep(0.1)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_resume_refuses_other_flags_and_finished_runs(tmp_path):
    run_dir = _train(tmp_path, "spirl", tmp_path / "logs", 200, "--save-freq", "100", "--eval-freq", "-1")
    with pytest.raises(UserError, match=r"--resume continues a run with its own flags, so drop --seed\."):
        train(train_parser().parse_args(["--resume", str(run_dir), "-n", "500", "--seed", "3"]))
    with pytest.raises(UserError, match=f"has finished \\(it has {RUN}.zip\\); extend it with --resume"):
        train(train_parser().parse_args(["--resume", str(run_dir)]))
    with pytest.raises(UserError, match=r"-n 100 is below the budget of the run .* \(200 env steps\)"):
        train(train_parser().parse_args(["--resume", str(run_dir), "-n", "100"]))
    # a run whose last checkpoint is before its end (as saved before checkpoints were taken at the end)
    state = yaml.safe_load((run_dir / "resume.yml").read_text())
    assert state["env_steps"] == 200  # the end of training is always checkpointed
    earlier = {**state, "env_steps": 100, "model": "rl_model_100_steps.zip"}
    (run_dir / "resume.yml").write_text(yaml.safe_dump(earlier))
    with pytest.raises(UserError, match=r"cannot be extended: its last checkpoint, of 100 env steps, is"):
        train(train_parser().parse_args(["--resume", str(run_dir), "-n", "400"]))
    assert (run_dir / f"{RUN}.zip").is_file()  # refused before anything changed
    (run_dir / "resume.yml").unlink()
    with pytest.raises(UserError, match=r"cannot be extended: it ran without --save-freq"):
        train(train_parser().parse_args(["--resume", str(run_dir), "-n", "400"]))


def test_the_end_of_training_is_a_checkpoint(tmp_path):
    run_dir = _train(tmp_path, "spirl", tmp_path / "logs", 250, "--save-freq", "200", "--eval-freq", "-1")
    assert sorted(p.name for p in run_dir.glob("rl_model_*_steps.zip")) == [
        "rl_model_200_steps.zip",
        "rl_model_250_steps.zip",
    ]
    assert yaml.safe_load((run_dir / "resume.yml").read_text())["env_steps"] == 250
    # a continued run may checkpoint at another frequency (the grid passes its own), and keeps its other flags
    extend = ["--resume", str(run_dir), "-n", "450", "--save-freq", "100", "--verbose", "0"]
    assert train(train_parser().parse_args(extend)) == run_dir
    steps = sorted(int(p.name.split("_")[2]) for p in run_dir.glob("rl_model_*_steps.zip"))
    assert steps == [200, 250, 300, 400, 450]
    assert yaml.safe_load((run_dir / "args.yml").read_text())["save_freq"] == 200


@pytest.mark.parametrize("algo", ["spirl", "skimo"])
def test_extending_a_finished_run_is_the_longer_run(tmp_path, algo):
    """A run of 400 env steps extended to 800 with --resume -n ends as a run of 800 does."""
    flags = ["--env", "tests/ShortMaze-v0", "--save-freq", "200", "--eval-freq", "400"]
    run_dir = _train(tmp_path, algo, tmp_path / "extended", 400, *flags)
    extend = ["--resume", str(run_dir), "-n", "800", "--verbose", "0"]
    assert train(train_parser().parse_args(extend)) == run_dir
    reference = _train(tmp_path, algo, tmp_path / "whole", 800, *flags)
    configs, updates, buffers = [], [], []
    for folder in (run_dir, reference):
        configs.append(yaml.safe_load((folder / "config.yml").read_text()))
        assert yaml.safe_load((folder / "args.yml").read_text())["n_timesteps"] == 800
        model = ALGOS[algo].algo_class.load(folder / f"{SHORT}.zip", device="cpu")
        assert model.num_timesteps == 800
        updates.append(model._n_updates)
        buffers.append(load_from_pkl(folder / "rl_model_replay_buffer_800_steps.pkl"))
        assert buffers[-1].size() == 80
        assert list(np.load(folder / "evaluations.npz")["timesteps"]) == [400, 800]
    assert configs[0] == configs[1] and configs[0]["n_timesteps"] == 800
    assert updates[0] == updates[1] > 0
    # as after a kill, the episode running at the old end ends there (400 is no multiple of 150)
    assert buffers[0].dones[39, 0] == buffers[0].timeouts[39, 0] == 1 and buffers[1].dones[39, 0] == 0
    assert (run_dir / "progress_from_400.csv").is_file()
    with pytest.raises(UserError, match="has finished"):  # now at its new budget
        train(train_parser().parse_args(["--resume", str(run_dir), "-n", "800"]))


def test_a_kill_between_the_budget_rewrites_is_mended_on_the_next_resume(tmp_path):
    run_dir = _train(tmp_path, "spirl", tmp_path / "logs", 200, "--save-freq", "100", "--eval-freq", "-1")
    (run_dir / f"{RUN}.zip").unlink()  # as the extension to 300 does first, then config.yml, then args.yml
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    (run_dir / "config.yml").write_text(yaml.safe_dump({**config, "n_timesteps": 300}))
    train(train_parser().parse_args(["--resume", str(run_dir), "--verbose", "0"]))
    assert yaml.safe_load((run_dir / "args.yml").read_text())["n_timesteps"] == 300
    assert ALGOS["spirl"].algo_class.load(run_dir / f"{RUN}.zip", device="cpu").num_timesteps == 300


# --- a run folder is written by one process at a time -------------------------------------------------------

HOLD = """
import sys, time
from pathlib import Path
from sb3_skills.experiment.run_folder import lock_run_folder
with lock_run_folder(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_run_folder_being_written_is_refused_until_its_holder_is_killed(tmp_path, capsys):
    run_dir = _train(tmp_path, "spirl", tmp_path / "logs", 200, "--save-freq", "100", "--eval-freq", "-1")
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True, env=script_env()
    )
    try:
        assert holder.stdout.readline() == "held\n"
        named = f"pid {holder.pid} on {socket.gethostname()}"
        assert run_folder_holder(run_dir) == named
        before = _listing(run_dir)
        extend = train_parser().parse_args(["--resume", str(run_dir), "-n", "300", "--verbose", "0"])
        refusal = f"^The run folder {re.escape(str(run_dir))} is being written by {re.escape(named)};"
        with pytest.raises(UserError, match=refusal):
            train(extend)
        assert _listing(run_dir) == before  # refused before the extension rewrote config.yml
    finally:
        holder.kill()
        holder.wait()
    assert run_folder_holder(run_dir) is None  # the kernel dropped the dead holder's lock
    capsys.readouterr()
    assert train(extend) == run_dir
    assert capsys.readouterr().err == f"Taking over the lock of {run_dir} from {named}, killed holding it.\n"
    assert (run_dir / "train.lock").read_text() == ""  # released, naming nobody
    assert yaml.safe_load((run_dir / "config.yml").read_text())["n_timesteps"] == 300


# --- files rewritten in place -------------------------------------------------------------------------------

# Writes two rows of key a to a progress CSV, then a row with a new key b, whose rewrite of the file is cut by
# SIGKILL just before the new file replaces the old one (at its fsync), or just after.
KILLED_CSV_WRITER = """
import os, signal, sys
from sb3_skills.common.files import AtomicCSVOutputFormat
from tests.test_data import NaNAfter30Steps
log = AtomicCSVOutputFormat(sys.argv[1])
log.write({"a": 1}, {})
log.write({"a": 2}, {})
honest = getattr(os, sys.argv[2])
def kill(*args):
    if sys.argv[2] == "replace":
        honest(*args)
    os.kill(os.getpid(), signal.SIGKILL)
setattr(os, sys.argv[2], kill)
log.write({"a": 3, "b": 4}, {})
"""


@pytest.mark.parametrize(("killed_at", "columns"), [("fsync", ["a"]), ("replace", ["a", "b"])])
def test_a_kill_while_progress_csv_is_rewritten_leaves_the_old_or_the_new_file(tmp_path, killed_at, columns):
    path = tmp_path / "progress.csv"
    done = subprocess.run(
        [sys.executable, "-c", KILLED_CSV_WRITER, str(path), killed_at],
        env=script_env(),
        timeout=120,
        check=False,
    )
    assert done.returncode == -signal.SIGKILL
    progress = pd.read_csv(path)
    assert list(progress.columns) == columns and list(progress["a"]) == [1, 2]
    assert progress.drop(columns="a").isna().all().all()


def test_the_progress_csv_goes_on_after_a_rewrite(tmp_path):
    path = tmp_path / "progress.csv"
    log = AtomicCSVOutputFormat(str(path))
    for row in ({"a": 1}, {"c": 2, "b": 3}, {"a": 4, "b": 5}, {"d": "x,y"}):
        log.write(row, {})
    log.close()
    expected = pd.DataFrame({"a": [1, None, 4, None], "b": [None, 3, 5, None], "c": [None, 2, None, None]})
    pd.testing.assert_frame_equal(pd.read_csv(path).drop(columns="d"), expected, check_dtype=False)
    assert pd.read_csv(path)["d"].iloc[-1] == "x,y"
    assert [p.name for p in tmp_path.iterdir()] == ["progress.csv"]  # no temporary file left


# --- non-finite values --------------------------------------------------------------------------------------


class NaNAfter250Steps(NaNAfter30Steps):
    nan_after = 250


gym.register("tests/NaNAfter250Steps-v0", entry_point=NaNAfter250Steps, max_episode_steps=2000)


@pytest.mark.parametrize(
    ("algo", "env", "patch", "message"),
    [
        ("spirl", "tests/NaNAfter250Steps-v0", None, "an observation became nan at env step 260"),
        ("spirl", MAZE, (SPiRLPolicy, "kl_to_prior"), "kl became nan at env step 210"),
        ("skimo", MAZE, (SkillWorldModel, "reward"), "reward_loss became nan at env step 300"),
    ],
)
def test_non_finite_values_stop_training_and_keep_the_last_checkpoint(
    tmp_path, monkeypatch, algo, env, patch, message
):
    argv = ["--env", env, "--save-freq", "200", "--eval-freq", "-1"]
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT where it is stepped with NaN actions
    if patch is not None:  # the loss term turns NaN in the updates after the checkpoint at 200 env steps
        algo_class, honest_train = ALGOS[algo].algo_class, ALGOS[algo].algo_class.train

        def train_then_nan(self, *args, **kwargs):
            if self.num_timesteps > 200:
                monkeypatch.setattr(*patch, lambda *a, **k: th.full((1,), float("nan")))
            return honest_train(self, *args, **kwargs)

        monkeypatch.setattr(algo_class, "train", train_then_nan)
    with pytest.raises(UserError, match=message) as err:
        _train(tmp_path, algo, tmp_path / "logs", 400, *argv)
    name = env.replace("/", "-")
    run_dir = tmp_path / "logs" / algo / f"{name}_1"
    assert str(err.value).endswith(
        f"{run_dir} keeps its last good checkpoint, of 200 env steps, for --resume."
    )
    assert yaml.safe_load((run_dir / "resume.yml").read_text())["env_steps"] == 200
    assert (run_dir / "rl_model_200_steps.zip").is_file() and not (run_dir / f"{name}.zip").exists()


# --- determinism --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["spirl", "skimo"])
def test_same_seed_on_cpu_gives_the_same_run(tmp_path, algo):
    runs = [
        _train(tmp_path, algo, tmp_path / "logs", 300, "--eval-freq", "200", "--device", "cpu") for _ in "ab"
    ]
    evaluations = [dict(np.load(run / "evaluations.npz")) for run in runs]
    assert list(evaluations[0]["timesteps"]) == [200, 300]
    for key, value in evaluations[0].items():
        np.testing.assert_array_equal(value, evaluations[1][key], err_msg=key)
    # the logs (but for wall-clock columns), and the weights, which every update of the run has changed
    clock = ["time/fps", "time/time_elapsed"]
    progress = [pd.read_csv(run / "progress.csv").drop(columns=clock, errors="ignore") for run in runs]
    pd.testing.assert_frame_equal(progress[0], progress[1])
    models = [ALGOS[algo].algo_class.load(run / f"{RUN}.zip", device="cpu").policy for run in runs]
    for name, tensor in models[0].state_dict().items():
        assert th.equal(tensor, models[1].state_dict()[name]), name


def test_a_non_finite_logged_loss_of_any_algorithm_stops_training():
    """SB3's own SAC (sac, skill_sac) has no loss checks of ours: the callback checks what it logged."""
    from stable_baselines3 import SAC

    from sb3_skills.common.errors import NonFiniteError
    from sb3_skills.experiment.callbacks import FiniteCheckCallback

    model = SAC("MlpPolicy", gym.make("sb3_skills/PointMaze40-v0"), policy_kwargs={"net_arch": [8]})
    callback = FiniteCheckCallback()
    model.learn(20, callback=callback)  # sets up the logger and the callback
    model.logger.record("train/critic_loss", 1.0)
    callback.on_rollout_start()
    model.logger.record("train/critic_loss", float("nan"))
    with pytest.raises(NonFiniteError, match="train/critic_loss"):
        callback.on_rollout_start()


def test_evaluate_a_skimo_checkpoint_with_its_actor_alone_or_other_planner_settings(tmp_path, capsys):
    """scripts/evaluate.py --no-planner / --planner-kwargs: what a diagnosis of a SkiMo run needs."""
    env = ["--env", "tests/ShortMaze-v0"]
    run_dir = _train(tmp_path, "skimo", tmp_path / "logs", 300, *env, "--eval-freq", "-1")
    base = [str(run_dir), *env, "--n-episodes", "1", "--picture", str(tmp_path / "e.png")]
    planned = evaluate(evaluate_parser().parse_args(base))
    assert (
        planned["planner"]["actor_prior_coef"] == 0.0 and planned["planner"]["iterations"] == 2
    )  # TINY_SKIMO
    alone = evaluate(evaluate_parser().parse_args([*base, "--no-planner"]))
    assert alone["planner"] == "off" and "skimo (actor alone)" in capsys.readouterr().out
    settings = '{"actor_prior_coef": 1.0, "iterations": 1}'
    changed = evaluate(evaluate_parser().parse_args([*base, "--planner-kwargs", settings]))["planner"]
    assert changed == {**planned["planner"], "actor_prior_coef": 1.0, "iterations": 1}
    with pytest.raises(UserError, match=r"Unknown planner settings \['iteration'\]"):
        evaluate(evaluate_parser().parse_args([*base, "--planner-kwargs", '{"iteration": 1}']))
    for bad, message in [("[1]", "a JSON object of planner settings is needed"), ("{bad", "not JSON")]:
        with pytest.raises(SystemExit):
            evaluate_parser().parse_args([*base, "--planner-kwargs", bad])
        assert message in capsys.readouterr().err
    spirl = _train(tmp_path, "spirl", tmp_path / "logs", 200, *env, "--eval-freq", "-1")
    assert "planner" not in evaluate(evaluate_parser().parse_args([str(spirl), *env, "--n-episodes", "1"]))
    with pytest.raises(UserError, match="are for planning models; spirl has no planner"):
        evaluate(evaluate_parser().parse_args([str(spirl), *env, "--no-planner"]))


def test_check_finite_names_the_first_non_finite_value_of_tensors_and_numbers():
    finite = {"a": th.tensor(1.0), "b": th.zeros(3, dtype=th.int64), "c": th.ones(2, dtype=th.bool)}
    check_finite(7, **finite, empty=th.empty(0))  # tensors only: checked together
    check_finite(7, **finite, number=2.5, array=np.ones(2))  # mixed: one by one
    for values in (
        {"a": th.tensor(1.0), "b": th.tensor([0.0, float("nan")]), "c": th.tensor(float("inf"))},
        {"a": 1.0, "b": th.tensor([0.0, float("nan")]), "c": th.tensor(float("inf"))},
    ):
        with pytest.raises(NonFiniteError, match="b became nan at env step 7"):
            check_finite(7, **values)
