"""The train/evaluate front end: configs, -params, run folders, env-step eval and checkpoints, errors."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th
import yaml
from torch import nn

import sb3_skills  # noqa: F401
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import ALGOS, AlgoSpec, get_algo
from sb3_skills.experiment.callbacks import EnvStepCheckpointCallback, EnvStepEvalCallback
from sb3_skills.experiment.cli import run_main
from sb3_skills.experiment.envs import make_env
from sb3_skills.experiment.evaluate import evaluate, evaluate_parser
from sb3_skills.experiment.hyperparams import eval_expression, parse_params
from sb3_skills.experiment.run_folder import new_run_folder
from sb3_skills.experiment.train import run_hyperparams, train, train_parser
from sb3_skills.skills.checkpoint import PRETRAINED_DIR, load_skills, save_skills
from sb3_skills.spirl import SPiRL
from tests.conftest import script_env
from tests.test_skill_env import tiny_skills

REPO = Path(__file__).resolve().parents[1]
MAZE = "sb3_skills/PointMaze40-v0"
TINY_HYPERPARAMS = {
    "policy": "MlpPolicy",
    "policy_kwargs": "dict(net_arch=[32, 32])",
    "batch_size": 16,
    "learning_starts": 100,
    "n_timesteps": 100_000,  # overridden by -n in every test
}


@pytest.fixture
def setup(tmp_path):
    """A tiny skill checkpoint and a config file with a maze entry for every algorithm's hyperparameters."""
    skills = tmp_path / "skills.safetensors"
    save_skills(tiny_skills(), skills)
    conf = tmp_path / "tiny.yml"
    conf.write_text(yaml.safe_dump({MAZE: TINY_HYPERPARAMS}))
    return tmp_path, skills, conf


def run(argv):
    return train(train_parser().parse_args(argv))


def tiny_argv(algo, tmp_path, skills, conf, *extra):
    argv = [
        "--algo",
        algo,
        "-f",
        str(tmp_path / "logs"),
        "-conf",
        str(conf),
        "--seed",
        "0",
        "--verbose",
        "0",
        "--eval-episodes",
        "1",
    ]
    if ALGOS[algo].uses_skill_env:
        argv += ["--skills", str(skills)]
    return [*argv, *extra]


@pytest.mark.parametrize("algo", ["spirl", "skill_sac", "sac"])
def test_run_folder_is_complete_and_counts_env_steps(setup, algo):
    tmp_path, skills, conf = setup
    run_dir = run(
        tiny_argv(algo, tmp_path, skills, conf, "-n", "300", "--eval-freq", "200", "--save-freq", "150")
    )
    assert run_dir == tmp_path / "logs" / algo / "sb3_skills-PointMaze40-v0_1"
    names = {p.name for p in run_dir.iterdir()}
    assert {
        "sb3_skills-PointMaze40-v0.zip",
        "best_model.zip",
        "config.yml",
        "args.yml",
        "command.txt",
        "0.monitor.csv",
        "evaluations.npz",
        "progress.csv",
        "rl_model_150_steps.zip",
        "rl_model_300_steps.zip",
        "train.lock",  # released: empty
    } <= names
    assert any(name.startswith("events.out.tfevents") for name in names)
    assert not any(name.endswith(".tmp") for name in names)

    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert config["algo"] == algo and config["seed"] == 0 and config["n_timesteps"] == 300
    assert config["skills"] == (str(skills) if ALGOS[algo].uses_skill_env else None)
    assert config["hyperparams"]["policy_kwargs"] == "dict(net_arch=[32, 32])"
    assert config["hyperparams"]["batch_size"] == 16

    evaluations = np.load(run_dir / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [200, 300]  # every 200 env steps, and at the end
    assert (
        evaluations["results"].shape
        == evaluations["ep_lengths"].shape
        == evaluations["successes"].shape
        == (2, 1)
    )
    assert evaluations["ep_lengths"][0, 0] in range(1, 2001)  # env steps, not skills

    progress = pd.read_csv(run_dir / "progress.csv")
    assert {"eval/success_rate", "eval/mean_reward", "time/env_steps"} <= set(progress.columns)
    assert list(progress["time/env_steps"].dropna()) == [200, 300]
    if algo == "spirl":
        assert {"train/kl", "train/kl_coef"} <= set(progress.columns)
        model = SPiRL.load(run_dir / "sb3_skills-PointMaze40-v0.zip", device="cpu")
        assert model.num_timesteps == 300 and model.replay_buffer is not None
        action, _ = model.predict(np.array([10.0, 24.0, 0.0, 0.0], np.float32), deterministic=True)
        assert action.shape == (10,)


def test_env_step_callbacks_continue_from_the_current_step(setup):
    tmp_path, skills, _ = setup
    spec = get_algo("spirl")
    model_skills = load_skills(skills)
    model = SPiRL(
        "MlpPolicy",
        make_env(spec, MAZE, model_skills, 1, 0),
        skills=model_skills,
        learning_starts=100,
        batch_size=16,
        policy_kwargs={"net_arch": [32]},
        device="cpu",
    )
    model.learn(200)
    evaluation = EnvStepEvalCallback(
        make_env(spec, MAZE, model_skills, 1, 1), 100, 1, log_path=tmp_path, verbose=0
    )
    checkpoints = EnvStepCheckpointCallback(100, tmp_path)
    model.learn(200, callback=[evaluation, checkpoints], reset_num_timesteps=False)
    assert evaluation.timesteps == [300, 400]
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [300, 400]
    assert sorted(p.name for p in tmp_path.glob("rl_model_*_steps.zip")) == [
        "rl_model_300_steps.zip",
        "rl_model_400_steps.zip",
    ]


def test_params_override_the_config_and_reach_the_model(setup):
    tmp_path, skills, conf = setup
    run_dir = run(
        tiny_argv(
            "spirl",
            tmp_path,
            skills,
            conf,
            "-n",
            "120",
            "--eval-freq",
            "-1",
            "-params",
            "target_kl:3.5",
            "policy_kwargs:dict(net_arch=[16])",
            "kl_coef:auto_0.5",
        )
    )
    model = SPiRL.load(run_dir / "sb3_skills-PointMaze40-v0.zip", device="cpu")
    assert model.target_kl == 3.5 and model.policy.net_arch == [16]
    assert model.kl_coefficient.value.item() == pytest.approx(0.5, rel=0.02)
    assert not (run_dir / "evaluations.npz").exists()
    assert th.get_num_threads() == 1  # --num-threads defaults to 1
    assert yaml.safe_load((run_dir / "config.yml").read_text())["hyperparams"]["target_kl"] == 3.5


def test_continue_from_a_trained_agent(setup):
    tmp_path, skills, conf = setup
    first = run(tiny_argv("spirl", tmp_path, skills, conf, "-n", "150", "--eval-freq", "-1"))
    # the model carries its skills, so the skill file is no longer needed
    skills.unlink()
    argv = [a for a in tiny_argv("spirl", tmp_path, skills, conf) if a not in ("--skills", str(skills))]
    second = run(
        [*argv, "-n", "120", "--eval-freq", "-1", "-i", str(first / "sb3_skills-PointMaze40-v0.zip")]
    )
    assert second.name == "sb3_skills-PointMaze40-v0_2"
    model = SPiRL.load(second / "sb3_skills-PointMaze40-v0.zip", device="cpu")
    assert model.num_timesteps == 120 and model.policy.skills_path == str(skills)
    assert yaml.safe_load((second / "config.yml").read_text())["skills"] == str(skills)


def test_evaluate_a_run_folder_and_a_zip(setup, capsys):
    tmp_path, skills, conf = setup
    run_dir = run(tiny_argv("skill_sac", tmp_path, skills, conf, "-n", "100", "--eval-freq", "-1"))
    result = evaluate(evaluate_parser().parse_args([str(run_dir), "--n-episodes", "2"]))
    assert result["episodes"] == 2 and 0 <= result["success_rate"] <= 1 and result["mean_length"] <= 2000
    assert Path(result["picture"]).is_file() and "success rate" in capsys.readouterr().out
    zip_path = run_dir / "sb3_skills-PointMaze40-v0.zip"
    again = evaluate(
        evaluate_parser().parse_args(
            [str(zip_path), "--n-episodes", "2", "--stochastic", "--picture", str(tmp_path / "p.png")]
        )
    )
    assert again["episodes"] == 2 and (tmp_path / "p.png").is_file()
    outside = tmp_path / "elsewhere.zip"
    outside.write_bytes(zip_path.read_bytes())
    with pytest.raises(UserError, match="--algo"):
        evaluate(evaluate_parser().parse_args([str(outside)]))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["-n", "0"], "positive number of env steps"),
        (["-n", "-5"], "positive number of env steps"),
        (["-params", "batch_sise:64"], "Unknown hyperparameter 'batch_sise'"),
        (["-params", "learning_rate:fast"], "learning_rate = 'fast'"),
        (["-params", "seed:3"], "set by the front end"),
        (["-params", "policy_kwargs:dict(net_arch=__import__('os').getcwd())"], "only literals"),
        (["-params", "nocolon"], "key:value"),
        (["--env", "Nope-v9"], "Unknown env id"),
        (["--skills", "missing.safetensors"], "does not exist"),
        (["-i", "missing.zip"], "not an existing .zip"),
        (
            ["-params", "kl_coef:fast"],
            r"kl_coef must be a positive number, 'auto' or 'auto_<start>', got 'fast'",
        ),
        (["-params", "kl_coef:auto_-1"], "must be positive"),
    ],
)
def test_one_sentence_errors(setup, extra, message):
    tmp_path, skills, conf = setup
    argv = tiny_argv("spirl", tmp_path, skills, conf, "-n", "100")
    if "--skills" in extra:
        argv = argv[: argv.index("--skills")] + argv[argv.index("--skills") + 2 :]
    with pytest.raises(UserError, match=message):
        run([*argv, *extra])
    assert not list(tmp_path.glob("logs/spirl/*"))  # no run folder is left behind


@pytest.mark.skipif(th.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_a_gpu_is_an_error(setup):
    with pytest.raises(UserError, match="no CUDA GPU"):
        run(tiny_argv("spirl", *setup, "-n", "100", "--device", "cuda"))


def test_config_errors(tmp_path):
    bad_entry = tmp_path / "other.yml"
    bad_entry.write_text(yaml.safe_dump({"CartPole-v1": {"batch_size": 4}}))
    with pytest.raises(UserError, match="no entry for sb3_skills/PointMaze40-v0"):
        run(["--algo", "sac", "-conf", str(bad_entry), "-n", "10"])
    with pytest.raises(UserError, match="does not exist"):
        run(["--algo", "sac", "-conf", str(tmp_path / "none.yml"), "-n", "10"])
    no_budget = tmp_path / "default.yml"
    no_budget.write_text(yaml.safe_dump({"default": {"batch_size": 4}}))
    with pytest.raises(UserError, match="Give -n"):
        run(["--algo", "sac", "-conf", str(no_budget)])


def test_shipped_configs_hold_valid_hyperparameters():
    from sb3_skills.experiment.hyperparams import prepare_hyperparameters, read_config

    for name in ("spirl", "sac", "skill_sac"):
        spec = get_algo(name)
        hyperparams = read_config(spec.config_path(), MAZE)
        assert hyperparams["n_timesteps"] == 1_000_000
        policy, kwargs = prepare_hyperparameters(spec, hyperparams)
        assert policy == "MlpPolicy" and kwargs["policy_kwargs"] == {"net_arch": [256, 256]}
        assert kwargs["batch_size"] == 128 and kwargs["tau"] == 0.005 and kwargs["learning_rate"] == 3e-4
    assert read_config(get_algo("spirl").config_path(), MAZE)["target_kl"] == 1.0  # SPiRL's maze value


def test_registry_entries():
    with pytest.raises(UserError, match="Unknown algorithm 'nope'; choose one of"):
        get_algo("nope")
    assert get_algo("spirl").default_skills_path() == PRETRAINED_DIR / "spirl.safetensors"
    assert not get_algo("sac").uses_skill_env and get_algo("skill_sac").uses_skill_env
    variant = AlgoSpec(
        "spirl_v",
        SPiRL,
        "SPiRL variant",
        "tab:red",
        skill_method="spirl",
        takes_skills=True,
        checkpoint="v.safetensors",
        config="spirl",
        kwargs={"target_kl": 1.0},
    )
    assert variant.default_skills_path() == PRETRAINED_DIR / "v.safetensors"
    assert variant.config_path() == get_algo("spirl").config_path()


def test_every_entry_on_skills_ships_a_checkpoint_of_its_method():
    from sb3_skills.experiment.run_folder import weights_sha256

    digests = {}
    for spec in ALGOS.values():
        if spec.uses_skill_env:
            skills = load_skills(spec.default_skills_path())
            assert skills.config.method == spec.skill_method, spec.name
            assert skills.config.joint == (spec.name != "skimo_no_joint"), spec.name
            digests.setdefault(spec.default_skills_path().name, weights_sha256(skills))
    assert len(set(digests.values())) == len(digests), "two shipped checkpoints hold the same weights"
    # skimo_long is skimo's recipe trained longer: the same settings but the steps
    short, long = (load_skills(get_algo(name).default_skills_path()) for name in ("skimo", "skimo_long"))
    assert short.config == long.config
    assert (short.metadata["pretrain_steps"], long.metadata["pretrain_steps"]) == (40_000, 70_000)
    timing = ("pretrain_steps", "pretrain_minutes", "iterations_per_s")
    recipe = [{k: v for k, v in m.metadata.items() if k not in timing} for m in (short, long)]
    assert recipe[0] == recipe[1] and recipe[0]["batch_size"] == 64, recipe


def test_the_skimo_variants_change_only_what_their_entry_says():
    """skimo_log_pi is skimo.yml with the plan's score alone changed, skimo_long skimo_log_pi's settings on
    its own skills."""
    from sb3_skills.experiment.hyperparams import algo_hyperparams

    skimo = algo_hyperparams(get_algo("skimo"), MAZE)
    log_pi = algo_hyperparams(get_algo("skimo_log_pi"), MAZE)
    assert skimo["planner_kwargs"]["actor_prior_coef"] == 0.0
    assert log_pi == {**skimo, "planner_kwargs": {**skimo["planner_kwargs"], "actor_prior_coef": 1.0}}
    assert algo_hyperparams(get_algo("skimo_long"), MAZE) == log_pi


def test_params_change_a_dict_of_the_config_key_by_key():
    """-params "planner_kwargs:{'horizon': 5}" changes the horizon and keeps the rest of skimo.yml's planner
    (its departures from the class defaults included), as a registry entry's kwargs do."""
    shipped = run_hyperparams(get_algo("skimo"), train_parser().parse_args(["--algo", "skimo"]))
    argv = ["--algo", "skimo", "-n", "1000", "-params", "planner_kwargs:{'horizon': 5}", "gamma:0.9"]
    changed = run_hyperparams(get_algo("skimo"), train_parser().parse_args(argv))
    assert changed["planner_kwargs"] == {**shipped["planner_kwargs"], "horizon": 5}
    assert changed["planner_kwargs"]["init_from_actor"] is True and changed["gamma"] == 0.9
    assert changed["n_timesteps"] == 1000 and shipped["n_timesteps"] == 1_500_000
    authors_argv = train_parser().parse_args(["--algo", "skimo_authors"])
    authors = run_hyperparams(get_algo("skimo_authors"), authors_argv)
    assert authors["planner_kwargs"]["actor_prior_coef"] == 0.0 and authors["train_encoder"] is True


def test_value_parsing():
    assert parse_params(["gamma:0.98", "train_freq:(1, 'episode')", "kl_coef:auto", "x:a:b"]) == {
        "gamma": 0.98,
        "train_freq": (1, "episode"),
        "kl_coef": "auto",
        "x": "a:b",
    }
    assert eval_expression("dict(net_arch=[64, 64], activation_fn=nn.ELU, n_critics=-(-2))", "p") == {
        "net_arch": [64, 64],
        "activation_fn": nn.ELU,
        "n_critics": 2,
    }
    assert eval_expression("{'optimizer_class': th.optim.AdamW}", "p") == {"optimizer_class": th.optim.AdamW}
    for code in ("open('x')", "nn.__class__", "nn.Module.__subclasses__()", "os.system"):
        with pytest.raises(UserError):
            eval_expression(code, "p")


def test_run_folders_number_like_the_zoo(tmp_path):
    first = new_run_folder(tmp_path, "sac", MAZE)
    (tmp_path / "sac" / "sb3_skills-PointMaze40-v0_7").mkdir()
    assert first.name == "sb3_skills-PointMaze40-v0_1"
    assert new_run_folder(tmp_path, "sac", MAZE).name == "sb3_skills-PointMaze40-v0_8"


def test_train_script_smoke(setup):
    """scripts/train.py as a user runs it: reads the config and writes the run folder."""
    tmp_path, skills, conf = setup
    argv = tiny_argv("spirl", tmp_path, skills, conf, "-n", "100", "--eval-freq", "100", "-P")
    done = subprocess.run(
        [sys.executable, "scripts/train.py", *argv],
        cwd=REPO,
        env=script_env(),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    run_dir = tmp_path / "logs" / "spirl" / "sb3_skills-PointMaze40-v0_1"
    assert (run_dir / "sb3_skills-PointMaze40-v0.zip").is_file() and (run_dir / "evaluations.npz").is_file()
    assert "scripts/train.py" in (run_dir / "command.txt").read_text()
    assert "env steps" in done.stderr  # the progress bar counts env steps


def test_errors_reach_the_user_as_one_line(setup, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_main(lambda: run(tiny_argv("spirl", *setup, "-n", "0")))
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        "error: -n/--n-timesteps must be a positive number of env steps, got 0."
    ]
    with pytest.raises(SystemExit) as exit_info:  # --algo is checked by the registry, not by argparse
        run_main(lambda: run(["--algo", "nope"]))
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith("error: Unknown algorithm 'nope'; choose one of")
