"""SB3 and Gymnasium conventions: skills from the SkillEnv, your own env by `module:EnvId` or --gym-packages,
the user's matplotlib backend left alone, and short trials that are not dominated by their evaluation."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

import sb3_skills
from sb3_skills import SkillEnv, SkiMo, SPiRL
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.envs import check_env_id
from sb3_skills.experiment.run_folder import EVALUATIONS_FILE, read_evaluations
from sb3_skills.experiment.train import train, train_parser
from sb3_skills.skill_sac import SkillSAC
from tests.conftest import script_env
from tests.test_skill_env import tiny_skills

MAZE = "sb3_skills/PointMaze40-v0"
REPO = Path(__file__).resolve().parents[1]
TINY_SKIMO = {
    "learning_starts": 50,
    "batch_size": 4,
    "sequence_length": 2,
    "planner_kwargs": {"n_samples": 8, "n_policy": 2, "n_elites": 2, "iterations": 1, "horizon": 2},
    "device": "cpu",
}


def test_spirl_takes_the_skills_of_its_skill_env():
    skills = tiny_skills()
    model = SPiRL(
        "MlpPolicy", SkillEnv(gym.make(MAZE), skills), learning_starts=10, batch_size=8, device="cpu"
    )
    assert model.policy.skill_config == skills.config
    vec = make_vec_env(MAZE, n_envs=2, wrapper_class=SkillEnv, wrapper_kwargs={"skills": skills})
    assert SPiRL("MlpPolicy", vec, device="cpu").policy.skill_config == skills.config


def test_skimo_on_a_skill_env_is_skimo_not_flat_tdmpc():
    skills = tiny_skills(method="skimo")
    model = SkiMo("SkiMoPolicy", SkillEnv(gym.make(MAZE), skills), **TINY_SKIMO)
    assert model.skills is not None and model.skill_horizon == skills.config.horizon
    flat = SkiMo("SkiMoPolicy", gym.make(MAZE), **TINY_SKIMO)
    assert flat.skills is None and flat.skill_horizon == 1


def test_skills_other_than_the_env_runs_are_refused():
    env = SkillEnv(gym.make(MAZE), tiny_skills(method="skimo"))
    with pytest.raises(UserError, match="other skills"):
        SPiRL("MlpPolicy", env, skills=tiny_skills(method="spirl"), device="cpu")


def test_skill_sac_needs_a_skill_env():
    with pytest.raises(UserError, match="SkillEnv"):
        SkillSAC("MlpPolicy", gym.make(MAZE))
    skills = tiny_skills()
    assert SkillSAC("MlpPolicy", SkillEnv(gym.make(MAZE), skills), device="cpu").skills is skills


MY_MAZE = textwrap.dedent(
    """
    import gymnasium as gym

    from sb3_skills import PointMazeTaskEnv

    LAYOUT = ["#######", "#.....#", "#.###.#", "#.....#", "#######"]

    gym.register(
        id="MyMaze-v0",
        entry_point=lambda **kw: PointMazeTaskEnv(
            layout=LAYOUT, start=(1, 1), goal=(3, 5), goal_radius=0.5, **kw
        ),
        max_episode_steps=100,
    )
    """
)


@pytest.fixture
def my_maze_module(tmp_path, monkeypatch):
    name = f"my_maze_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(MY_MAZE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    gym.registry.pop("MyMaze-v0", None)
    sys.modules.pop(name, None)


def test_env_ids_by_module_or_gym_packages(my_maze_module):
    with pytest.raises(UserError, match="Unknown env id 'MyMaze-v0'.*--gym-packages"):
        check_env_id("MyMaze-v0")
    check_env_id(f"{my_maze_module}:MyMaze-v0")
    gym.registry.pop("MyMaze-v0")
    sys.modules.pop(my_maze_module)
    check_env_id("MyMaze-v0", [my_maze_module])
    with pytest.raises(UserError, match="cannot be imported"):
        check_env_id("MyMaze-v0", ["no_such_module_here"])


def test_train_on_your_own_maze(my_maze_module, tmp_path):
    common = ["--algo", "sac", "-n", "200", "--seed", "0", "-f", str(tmp_path / "logs"), "--verbose", "0"]
    common += ["-params", "learning_starts:100", "batch_size:16", "policy_kwargs:dict(net_arch=[16])"]
    run = train(
        train_parser().parse_args([*common, "--env", f"{my_maze_module}:MyMaze-v0", "--eval-freq", "100"])
    )
    assert run.name == "MyMaze-v0_1" and (run / "MyMaze-v0.zip").is_file()
    gym.registry.pop("MyMaze-v0")
    sys.modules.pop(my_maze_module)
    run = train(train_parser().parse_args([*common, "--env", "MyMaze-v0", "--gym-packages", my_maze_module]))
    assert (run / "MyMaze-v0.zip").is_file()


def test_importing_the_package_leaves_the_matplotlib_backend_alone(tmp_path):
    code = textwrap.dedent(
        f"""
        import matplotlib
        matplotlib.use("svg")
        import sb3_skills, sb3_skills.benchmark.plots, sb3_skills.benchmark.curves
        import sb3_skills.experiment.evaluate
        from sb3_skills.envs.picture import draw_maze
        import gymnasium as gym
        env = gym.make("{MAZE}", render_mode="rgb_array")
        env.reset(seed=0)
        assert env.render().shape[2] == 3
        ax = draw_maze(env.unwrapped.walls)
        ax.figure.savefig(r"{tmp_path / "maze.png"}")
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        import matplotlib.pyplot as plt
        assert plt.get_fignums() == []  # no figure was left in pyplot's care
        """
    )
    subprocess.run([sys.executable, "-c", code], env=script_env(), check=True, timeout=120)
    assert (tmp_path / "maze.png").read_bytes().startswith(b"\x89PNG")


def test_a_short_trial_is_not_dominated_by_its_evaluation(tmp_path):
    """With the default --eval-freq (20k), a 3000-step trial runs no evaluation episodes (they can take
    minutes each for a planner); a run of half a period or more since its last evaluation ends with one."""
    base = ["--algo", "skimo", "--seed", "0", "-f", str(tmp_path), "--verbose", "0"]
    base += ["-params", *(f"{k}:{v!r}" for k, v in TINY_SKIMO.items() if k != "device")]
    # SkiMo collects train_every = 500 env steps between updates, so it ends on a multiple of 500
    short = train(train_parser().parse_args([*base, "-n", "500", "--eval-freq", "2000"]))
    assert not (short / EVALUATIONS_FILE).exists()
    longer = train(train_parser().parse_args([*base, "-n", "1000", "--eval-freq", "1500"]))
    evaluations = read_evaluations(longer)
    assert evaluations is not None and np.array_equal(evaluations["timesteps"], [1000])


def test_the_package_still_exports_its_public_names():
    assert {"SkiMo", "SPiRL", "SkillEnv", "load_skills", "PointMazeTaskEnv"} <= set(sb3_skills.__all__)


@pytest.mark.parametrize("script", sorted(p.name for p in (REPO / "scripts").glob("*.py")))
def test_every_script_imports_what_it_uses(script):
    """Each script's module level (its imports from the package, which a rename can break without any
    library test noticing) runs; ``main`` is not called."""
    import runpy

    runpy.run_path(str(REPO / "scripts" / script), run_name="not_main")
