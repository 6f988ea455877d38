"""SkiMo: initialisation from the skill checkpoint, cadence, episode tracking, the losses, save/load,
ablations."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_skills  # noqa: F401
from sb3_skills.common.errors import UserError
from sb3_skills.skills import SkillEnv
from sb3_skills.skills.distributions import kl_squashed
from sb3_skills.skimo import SkiMo
from tests.test_skill_env import CountingEnv, tiny_skills

TINY = {
    "learning_starts": 100,
    "train_every": 100,
    "gradient_steps": 2,
    "batch_size": 8,
    "sequence_length": 3,
    "planner_kwargs": {
        "n_samples": 16,
        "n_policy": 4,
        "n_elites": 4,
        "iterations": 2,
        "horizon": 3,
        "schedule_steps": 500,
    },
    "seed": 0,
}


def maze_skimo(**overrides):
    skills = tiny_skills(method="skimo")
    env = SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), skills)
    return SkiMo("SkiMoPolicy", env, skills=skills, **{**TINY, **overrides}), skills, env


def test_world_model_starts_from_the_skill_checkpoint():
    algo, skills, _ = maze_skimo()
    wm = algo.policy.world_model
    for mine, theirs in [
        (wm.encoder, skills.encoder),
        (wm.target_encoder, skills.encoder),
        (wm.dynamics, skills.dynamics),
        (wm.actor, skills.prior_net),
        (algo.policy.skills, skills),
        (wm.normalizer, skills.normalizer),
    ]:
        for a, b in zip(mine.state_dict().values(), theirs.state_dict().values(), strict=True):
            assert th.equal(a, b)
    assert not any(p.requires_grad for p in algo.policy.skills.parameters())
    optimised = {
        id(p)
        for opt in (algo.policy.model_optimizer, algo.policy.actor_optimizer)
        for g in opt.param_groups
        for p in g["params"]
    }
    assert not optimised & {id(p) for p in algo.policy.skills.parameters()}
    assert optimised >= {id(p) for p in wm.actor.parameters()} | {id(p) for p in wm.dynamics.parameters()}
    assert optimised >= {id(p) for p in wm.encoder.parameters()}  # fine-tuned, as in SkiMo's code
    h, z = th.randn(5, 16), th.rand(5, 10)
    assert th.equal(wm.reward(h, z), th.zeros(5)) and th.equal(wm.Q(h, z, both=True), th.zeros(2, 5))


def test_cadence_is_in_env_steps_whatever_h_and_the_number_of_envs():
    skills = tiny_skills(method="skimo")

    def make():
        return SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), skills)

    assert SkiMo("SkiMoPolicy", make(), skills=skills).train_freq.frequency == 50  # 500 env steps = 50 skills
    assert SkiMo("SkiMoPolicy", DummyVecEnv([make, make]), skills=skills).train_freq.frequency == 25
    flat = SkiMo("SkiMoPolicy", gym.make("sb3_skills/PointMaze40-v0"))
    assert flat.train_freq.frequency == 500 and flat.learning_starts == 50_000 and flat.gradient_steps == 10


def test_short_run_trains_saves_loads_and_plans_the_same(tmp_path):
    algo, skills, env = maze_skimo()
    algo.learn(400)
    assert algo.num_timesteps == 400 and algo.replay_buffer.size() == 40
    assert algo._n_updates == 6  # 2 updates after each of the rollouts ending at 200, 300 and 400 env steps
    wm = algo.policy.world_model
    assert not th.equal(wm.dynamics[0].weight, skills.dynamics[0].weight)  # fine-tuned (E is frozen)
    algo.train(gradient_steps=1, batch_size=4)
    logged = algo.logger.name_to_value
    for key in (
        "model_loss",
        "consistency",
        "reward_loss",
        "value_loss",
        "actor_loss",
        "kl",
        "kl_coef",
        "plan_horizon",
    ):
        assert np.isfinite(logged[f"train/{key}"]), key

    obs, _ = env.reset(seed=3)
    skill, state = algo.predict(obs, deterministic=True)
    warm, _ = algo.predict(obs, state=state, deterministic=True)
    assert skill.shape == (10,) and state.shape == (1, 3, 10)
    algo.save(tmp_path / "skimo.zip")
    loaded = SkiMo.load(tmp_path / "skimo.zip", env=env)
    assert int(loaded.policy.env_steps) == 400
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], skill)
    np.testing.assert_array_equal(loaded.predict(obs, state=state, deterministic=True)[0], warm)
    assert loaded.kl_coefficient.log_alpha.item() == algo.kl_coefficient.log_alpha.item()
    for name, tensor in skills.state_dict().items():  # the frozen skill model travels in the zip
        assert th.equal(loaded.skills.state_dict()[name], tensor), name
    SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), loaded.skills)
    loaded.learn(100, reset_num_timesteps=False)  # optimisers and buffer setup came back too
    assert loaded.num_timesteps == 500


def test_same_seed_same_run():
    weights = []
    for _ in range(2):
        algo, _, _ = maze_skimo()
        algo.learn(300)
        weights.append(algo.policy.state_dict())
    for name, tensor in weights[0].items():
        assert th.equal(tensor, weights[1][name]), name


def test_policy_episode_start_turns_the_warm_start_cold():
    algo, _, env = maze_skimo()
    algo.policy.env_steps.fill_(1000)  # horizon 3 (at horizon 1 a shifted plan is empty: every start is cold)
    obs = th.as_tensor(np.stack([env.reset(seed=1)[0], env.reset(seed=2)[0]]))
    cold, state = algo.policy.act(obs)
    mixed, _ = algo.policy.act(obs, state, episode_start=np.array([True, False]))
    warm, _ = algo.policy.act(obs, state, episode_start=np.array([False, False]))
    np.testing.assert_array_equal(mixed[0], cold[0])
    np.testing.assert_array_equal(mixed[1], warm[1])
    assert not np.array_equal(warm[0], cold[0])


def test_training_loop_tells_the_planner_of_episode_starts_in_each_env():
    skills = tiny_skills(method="skimo")
    env = DummyVecEnv([lambda: SkillEnv(CountingEnv(25), skills), lambda: SkillEnv(CountingEnv(15), skills)])
    algo = SkiMo("SkiMoPolicy", env, skills=skills, **{**TINY, "learning_starts": 0, "train_every": 20})
    seen = []
    act = algo.policy.act

    def spy(obs, state=None, episode_start=None, explore=False, plan=True):
        seen.append((episode_start.copy(), state is not None))
        return act(obs, state, episode_start, explore, plan)

    algo.policy.act = spy
    algo.learn(140)  # episodes last 3 skills (25 env steps) and 2 skills (15 env steps)
    starts = np.array([s for s, _ in seen])
    assert len(starts) >= 7
    np.testing.assert_array_equal(starts[:, 0], np.arange(len(starts)) % 3 == 0)
    np.testing.assert_array_equal(starts[:, 1], np.arange(len(starts)) % 2 == 0)
    assert [has_state for _, has_state in seen] == [False] + [True] * (len(seen) - 1)


def test_each_loss_term_reads_its_own_rollout_latent():
    algo, _, _ = maze_skimo()
    algo.learn(150)
    wm = algo.policy.world_model
    batch = algo.replay_buffer.sample_sequences(4, 3)
    with th.no_grad():
        expected = [wm.encode(batch.observations[:, 0])]
        for i in range(2):
            expected.append(wm.next(expected[-1], batch.actions[:, i]))
        expected = th.stack(expected, 1)
    assert not th.allclose(expected[:, 1], expected[:, 0])
    calls = {"reward": [], "Q": [], "next": [], "pi": []}
    for name in calls:
        method = getattr(wm, name)

        def record(h, *args, _method=method, _name=name, **kwargs):
            calls[_name].append((h.detach().clone(), kwargs))
            return _method(h, *args, **kwargs)

        setattr(wm, name, record)
    _, latents, _ = algo.model_loss(batch)
    th.testing.assert_close(th.stack([h for h, _ in calls["next"]], 1), expected)  # D(h_i, z_i)
    (reward_input, _), *_ = calls["reward"]
    th.testing.assert_close(reward_input, expected)  # R(h_i, z_i)
    online_q = [h for h, kwargs in calls["Q"] if not kwargs.get("target")]
    assert len(online_q) == 1
    th.testing.assert_close(online_q[0], expected)  # Q_q(h_i, z_i)
    th.testing.assert_close(latents, expected)
    calls["pi"].clear()
    calls["Q"].clear()
    algo.actor_loss(latents, batch.observations, batch.mask)
    ((q_input, _),) = calls["Q"]
    th.testing.assert_close(q_input, expected)  # Q(h_i, z ~ pi(.|h_i)) in the actor loss
    pi_inputs = [h for h, _ in calls["pi"]]
    assert any(th.allclose(h, expected, atol=1e-5) for h in pi_inputs)  # the value term's pi(.|h_i)
    with th.no_grad():
        real = wm.encode(batch.observations)
    assert any(
        th.allclose(h, real, atol=1e-5) for h in pi_inputs
    )  # the KL's pi(.|E(s_i)), on the real states


def test_fine_tuning_the_encoder_leaves_the_prior_alone():
    """The prior reads the frozen pretrained encoder E_0: updates move E (and pi) but not p(z | E_0(s))."""
    algo, skills, _ = maze_skimo(learning_starts=10_000, train_encoder=True)
    algo.learn(200)
    wm = algo.policy.world_model
    obs = algo.replay_buffer.sample_sequences(16, 1).observations[:, 0]
    with th.no_grad():
        encoded, prior = wm.encode(obs), algo.policy.prior(obs).base_mean
        pretrained = skills.prior(obs).base_mean  # SkillModel.prior: p(z | E(s)) with the pretrained E
    algo.train(gradient_steps=20, batch_size=8)
    with th.no_grad():
        assert not th.allclose(wm.encode(obs), encoded)
        th.testing.assert_close(algo.policy.prior(obs).base_mean, prior)
    th.testing.assert_close(prior, pretrained)


def test_the_encoder_is_fine_tuned_by_default_and_frozen_on_request():
    """SkiMo's code fine-tunes E downstream (the class default); ``train_encoder=False`` (``--algo skimo``)
    keeps the pretrained E."""
    for train_encoder in (True, False):
        algo, skills, _ = maze_skimo(
            learning_starts=10_000, **({} if train_encoder else {"train_encoder": False})
        )
        algo.learn(200)
        wm = algo.policy.world_model
        before = {name: p.clone() for name, p in wm.named_parameters()}
        algo.train(gradient_steps=5, batch_size=8)
        changed = {name for name, p in wm.named_parameters() if not th.equal(p, before[name])}
        assert any(name.startswith("encoder.") for name in changed) == train_encoder
        assert any(name.startswith("dynamics.") for name in changed)  # D is fine-tuned either way

    flat = SkiMo("SkiMoPolicy", gym.make("sb3_skills/PointMaze40-v0"), **{**TINY, "learning_starts": 50})
    encoder = [p.clone() for p in flat.policy.world_model.encoder.parameters()]
    flat.learn(100)
    assert flat._n_updates > 0
    assert not all(th.equal(a, b) for a, b in zip(encoder, flat.policy.world_model.encoder.parameters()))


@pytest.mark.parametrize("catch_up", [True, False])
def test_the_first_round_after_the_warm_up_catches_up(catch_up):
    """SkiMo's code: the first round after a 50k warm-up makes 50,000 x 10 / 500 = 1,000 updates, later rounds
    10."""
    skills = tiny_skills(method="skimo")
    env = SkillEnv(gym.make("sb3_skills/PointMaze40-v0"), skills)
    algo = SkiMo(
        "SkiMoPolicy", env, learning_starts=50_000, train_every=500, gradient_steps=10, batch_size=2,
        sequence_length=2, use_planner=False, catch_up=catch_up, seed=0,
    )  # fmt: skip
    algo.learn(50_500)  # rounds end every 500 env steps: the first one after the warm-up ends at 50,500
    assert algo._n_updates == (1_000 if catch_up else 10)
    algo.learn(500, reset_num_timesteps=False)
    assert algo._n_updates == (1_010 if catch_up else 20)


def test_kl_coefficient_moves_toward_the_target():
    algo, _, _ = maze_skimo(learning_starts=10_000)
    algo.learn(200)  # fills the buffer, no updates
    start = algo.kl_coefficient.log_alpha.item()
    algo.train(gradient_steps=5, batch_size=8)  # the actor starts as the prior: KL 0 < target 3
    assert (
        algo.logger.name_to_value["train/kl"] < algo.target_kl
        and algo.kl_coefficient.log_alpha.item() < start
    )

    wm = algo.policy.world_model
    with th.no_grad():
        wm.actor[-1].bias[:10] += 3.0  # pi's mean far from the prior's: KL > 3
    obs = algo.replay_buffer.sample_sequences(8, 1).observations[:, 0]
    assert kl_squashed(wm.pi(wm.encode(obs)), algo.policy.prior(obs)).mean() > algo.target_kl
    start = algo.kl_coefficient.log_alpha.item()
    algo.train(gradient_steps=5, batch_size=8)
    assert algo.kl_coefficient.log_alpha.item() > start


def test_no_cem_ablation_acts_with_the_actor():
    algo, _, env = maze_skimo(use_planner=False)
    obs, _ = env.reset(seed=0)
    skill, state = algo.predict(obs, deterministic=True)
    wm = algo.policy.world_model
    with th.no_grad():
        expected = wm.pi(wm.encode(th.as_tensor(obs)[None])).mean_action[0].numpy()
    assert state is None
    np.testing.assert_allclose(skill, expected, rtol=1e-6)
    algo.learn(200)


def test_flat_tdmpc_baseline_plans_raw_actions_from_scratch():
    algo = SkiMo(
        "SkiMoPolicy",
        gym.make("sb3_skills/PointMaze40-v0"),
        **{**TINY, "learning_starts": 50, "train_every": 50},
    )
    wm = algo.policy.world_model
    assert algo.skill_horizon == 1 and algo.skills is None
    np.testing.assert_allclose(wm.normalizer.mean.numpy(), [20.5, 20.5, 0, 0])
    prior = algo.policy.prior(th.zeros(3, 4))
    assert th.equal(prior.base_mean, th.zeros(3, 2)) and th.equal(prior.base_log_std, th.zeros(3, 2))
    algo.learn(150)
    assert algo._n_updates == 4
    action, _ = algo.predict(np.zeros(4, np.float32), deterministic=True)
    assert action.shape == (2,)


def test_bad_settings_are_one_sentence_errors():
    maze = gym.make("sb3_skills/PointMaze40-v0")
    with pytest.raises(UserError, match="wrap the env in SkillEnv"):
        SkiMo("SkiMoPolicy", maze, skills=tiny_skills(method="skimo"))
    spirl = tiny_skills(method="spirl")
    with pytest.raises(UserError, match="skimo skill checkpoint"):
        SkiMo("SkiMoPolicy", SkillEnv(maze, spirl), skills=spirl)
    with pytest.raises(UserError, match="Unknown world model settings"):
        SkiMo("SkiMoPolicy", maze, policy_kwargs={"world_model_kwargs": {"width": 3}})
