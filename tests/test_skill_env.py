"""SkillEnv semantics: H low-level steps per skill, reward sum, early stop, fast decoder, checkers,
VecEnvs."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_skills  # noqa: F401
from sb3_skills.common.errors import UserError
from sb3_skills.skills.checkpoint import PRETRAINED_DIR, load_skills
from sb3_skills.skills.model import SkillConfig, SkillModel
from sb3_skills.skills.skill_env import SkillEnv


def tiny_skills(obs_dim=4, method="spirl", horizon=10, seed=0):
    th.manual_seed(seed)
    model = SkillModel(
        SkillConfig(
            obs_dim=obs_dim,
            action_dim=2,
            method=method,
            horizon=horizon,
            hidden_dim=32,
            n_layers=2,
            state_dim=16,
        )
    )
    model.set_normalizer(
        np.array([20.0, 20.0, 0.0, 0.0][:obs_dim] + [0.0] * (obs_dim - 4)), np.full(obs_dim, 5.0)
    )
    return model


class CountingEnv(gym.Env):
    """Reward 1 per step; the state counts steps; terminates after ``length`` steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self, length=25):
        self.length = length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(4, np.float32), {}

    def step(self, action):
        assert self.action_space.contains(action)
        self.t += 1
        return np.full(4, self.t, np.float32), 1.0, self.t >= self.length, False, {"t": self.t}


def make_maze_skill_env():
    return SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), tiny_skills())


def test_one_skill_is_h_low_level_steps():
    env = make_maze_skill_env()
    obs, _ = env.reset(seed=0)
    assert env.action_space.shape == (10,) and env.observation_space == env.env.observation_space
    for k in range(1, 4):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert info["low_level_steps"] == 10
        assert info["low_level_observations"].shape == (10, 4)
        assert np.array_equal(info["low_level_observations"][-1], obs)
        assert env.episode_observations.shape == (1 + 10 * k, 4)
    assert not (terminated or truncated)


def test_reward_is_summed_and_episode_end_stops_the_skill_early():
    env = SkillEnv(CountingEnv(length=25), tiny_skills())
    env.reset()
    results = [env.step(np.zeros(10, np.float32)) for _ in range(3)]
    assert [r[1] for r in results] == [10.0, 10.0, 5.0]
    assert [r[4]["low_level_steps"] for r in results] == [10, 10, 5]
    assert [r[2] for r in results] == [False, False, True]
    assert results[-1][4]["t"] == 25  # the last low-level info is passed on
    truncating = SkillEnv(gym.wrappers.TimeLimit(CountingEnv(length=100), 15), tiny_skills())
    truncating.reset()
    first, second = truncating.step(np.zeros(10)), truncating.step(np.zeros(10))
    assert first[3] is False and second[3] is True and second[2] is False
    assert second[4]["low_level_steps"] == 5 and second[1] == 5.0


def _check_fast_path(model, rng: np.random.Generator, n: int = 50) -> None:
    fast = model.decoder_fast_path()
    for _ in range(n):
        z = rng.uniform(-1, 1, model.config.latent_dim)
        state = np.concatenate([rng.uniform(0, 40, 2), rng.uniform(-5, 5, 2)]).astype(np.float32)
        fast.set_skill(z)
        with th.no_grad():
            expected = model.decode(th.as_tensor(state)[None], th.as_tensor(z, dtype=th.float32)[None])[
                0
            ].numpy()
        np.testing.assert_allclose(fast(state), expected, rtol=1e-4, atol=1e-5)


def test_fast_decoder_matches_the_torch_decoder():
    _check_fast_path(tiny_skills(method="skimo"), np.random.default_rng(0))


@pytest.mark.parametrize("checkpoint", sorted(PRETRAINED_DIR.glob("*.safetensors")), ids=lambda p: p.stem)
def test_fast_decoder_matches_every_shipped_checkpoint(checkpoint):
    _check_fast_path(load_skills(checkpoint), np.random.default_rng(1))


def test_fast_decoder_refuses_a_decoder_it_does_not_compute():
    model = tiny_skills()
    model.decoder[1] = th.nn.ReLU()
    with pytest.raises(TypeError, match="ELU"):
        model.decoder_fast_path()


def test_skill_env_uses_the_decoder_closed_loop():
    """The action at each low-level step is the decoder's output for that step's own observation."""
    model = tiny_skills()
    env = SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), model)
    obs, _ = env.reset(seed=1)
    z = np.full(10, 0.5, np.float32)
    reference = gym.make("sb3_skills/PointMaze40-v0")
    ref_obs, _ = reference.reset(seed=1)
    assert np.array_equal(obs, ref_obs)
    env.step(z)
    for t in range(10):
        with th.no_grad():
            action = model.decode(th.as_tensor(ref_obs)[None], th.as_tensor(z)[None])[0].numpy()
        ref_obs, *_ = reference.step(action)
        np.testing.assert_allclose(env.episode_observations[t + 1], ref_obs, atol=1e-4)


# SkillEnv is a wrapper and is checked as one: Gymnasium's advice to check env.unwrapped does not apply
@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version:UserWarning")
def test_env_checkers_pass_on_skill_env():
    gym_check_env(make_maze_skill_env(), skip_render_check=True)
    sb3_check_env(make_maze_skill_env())


def test_bad_skills_and_actions():
    with pytest.raises(UserError, match="4-d observations|observations"):
        SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), tiny_skills(obs_dim=6))
    env = make_maze_skill_env()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(10))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_skill_env_in_vec_envs(vec_env_cls):
    model = tiny_skills()
    vec_env = make_vec_env(
        "sb3_skills/PointMaze40-v0",
        n_envs=2,
        seed=0,
        wrapper_class=SkillEnv,
        wrapper_kwargs={"skills": model},
        vec_env_cls=vec_env_cls,
    )
    obs = vec_env.reset()
    assert obs.shape == (2, 4)
    for _ in range(3):
        obs, rewards, dones, infos = vec_env.step(np.stack([vec_env.action_space.sample() for _ in range(2)]))
        assert obs.shape == (2, 4) and rewards.shape == (2,)
        assert all(info["low_level_steps"] == 10 for info in infos)
    trajectories = vec_env.get_attr("episode_observations")
    assert [len(t) for t in trajectories] == [31, 31]
    vec_env.close()
