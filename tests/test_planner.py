"""The CEM planner: optimises a known problem better than random shooting, schedules, warm start,
determinism, the same plans as a plain implementation, and the world model's fast paths."""

import numpy as np
import pytest
import torch as th

from sb3_skills.common.errors import UserError
from sb3_skills.skills.distributions import SquashedDiagGaussian
from sb3_skills.skimo import native
from sb3_skills.skimo.planner import CEMPlanner, PlannerConfig, WorldModel, _sample
from sb3_skills.skimo.world_model import SkillWorldModel

GOAL = th.tensor([0.6, -0.4])
STEP = 0.25
TDMPC = {"init_from_actor": False, "exploration_noise": True, "actor_prior_coef": 0.0}  # TD-MPC's planner


class LinearQuadraticModel(WorldModel):
    """h = s, h' = h + STEP z, R(h, z) = -||h' - GOAL||^2, Q = 0, pi = squashed N(0, I): the best plan runs to
    GOAL as fast as the clamp allows and stays there."""

    def encode(self, obs):
        return obs

    def next(self, h, z):
        return h + STEP * z

    def reward(self, h, z):
        return -(self.next(h, z) - GOAL).pow(2).sum(-1)

    def Q(self, h, z):
        return th.zeros(h.shape[:-1])

    def pi(self, h):
        zeros = th.zeros(*h.shape[:-1], 2)
        return SquashedDiagGaussian(zeros, zeros)


def true_value(model, h, plan, gamma):
    value = th.zeros(plan.shape[:-2])
    for t in range(plan.shape[-2]):
        value = value + gamma**t * model.reward(h, plan[..., t, :])
        h = model.next(h, plan[..., t, :])
    return value


def optimum(model, horizon, gamma):
    """The best value by gradient ascent on atanh-parameterised plans from many starts."""
    u = th.randn(64, horizon, 2, generator=th.Generator().manual_seed(1), requires_grad=True)
    optimizer = th.optim.Adam([u], lr=0.05)
    for _ in range(1500):
        loss = -true_value(model, th.zeros(2), 0.999 * th.tanh(u), gamma).sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        return true_value(model, th.zeros(2), 0.999 * th.tanh(u), gamma).max().item()


def test_planner_beats_random_shooting_on_a_linear_quadratic_problem():
    model, horizon, gamma = LinearQuadraticModel(), 5, 0.99
    config = PlannerConfig(horizon=horizon, horizon_start=horizon, schedule_steps=0, gamma=gamma, **TDMPC)
    planner = CEMPlanner(model, latent_dim=2, config=config)
    best = optimum(model, horizon, gamma)
    budget = config.iterations * config.n_samples + config.n_policy
    cem_values, random_values = [], []
    for seed in range(5):
        generator = th.Generator().manual_seed(seed)
        _, plan = planner.plan(th.zeros(1, 2), env_steps=0, generator=generator)
        cem_values.append(true_value(model, th.zeros(2), plan[0], gamma).item())
        candidates = th.rand(budget, horizon, 2, generator=generator) * 1.998 - 0.999
        random_values.append(true_value(model, th.zeros(2), candidates, gamma).max().item())
    gap_cem, gap_random = best - np.mean(cem_values), best - np.mean(random_values)
    assert gap_cem < 0.15 * abs(best)  # CEM's plan is close to the optimum (measured: within 11 %)
    assert gap_cem < 0.2 * gap_random  # and five times closer to it than the best random plan (measured: 9x)


def make_planner(**overrides):
    overrides = {**TDMPC, **overrides}
    config = PlannerConfig(
        n_samples=32,
        n_policy=4,
        n_elites=8,
        iterations=3,
        horizon=4,
        horizon_start=4,
        schedule_steps=0,
        **overrides,
    )
    return CEMPlanner(LinearQuadraticModel(), latent_dim=2, config=config)


def test_schedules_in_env_steps():
    config = PlannerConfig()
    assert [config.horizon_at(s) for s in (0, 500_000, 1_000_000, 5_000_000)] == [1, 5, 10, 10]
    assert config.min_std_at(0) == 0.5 and config.min_std_at(2_000_000) == 0.01
    assert config.min_std_at(500_000) == pytest.approx(0.255)
    with pytest.raises(UserError, match="n_elites"):
        PlannerConfig(n_samples=10, n_policy=0, n_elites=11)
    with pytest.raises(UserError, match="at least one iteration"):
        PlannerConfig(iterations=0)
    with pytest.raises(UserError, match="n_policy must be at least 2"):
        PlannerConfig(n_policy=1, init_from_actor=True)
    with pytest.raises(UserError, match=r"Unknown planner settings \['samples'\]"):
        PlannerConfig.from_kwargs({"samples": 3})


def test_warm_start_is_the_previous_plan_shifted_and_zero_rows_start_cold():
    # the mean never moves: the plan is the initial mean, and a deterministic skill its first
    planner = make_planner(momentum=1.0, deterministic_elite=False)
    previous = th.arange(2 * 4 * 2, dtype=th.float32).reshape(2, 4, 2) / 100
    skill, plan = planner.plan(
        th.zeros(2, 2), 0, warm_start=previous, generator=th.Generator().manual_seed(0)
    )
    assert th.equal(plan[:, :-1], previous[:, 1:]) and th.equal(plan[:, -1], th.zeros(2, 2))
    assert th.equal(skill, previous[:, 1])

    planner = make_planner()
    cold = planner.plan(th.zeros(1, 2), 0, generator=th.Generator().manual_seed(3))
    reset = planner.plan(
        th.zeros(1, 2), 0, warm_start=th.zeros(1, 4, 2), generator=th.Generator().manual_seed(3)
    )
    warm = planner.plan(th.zeros(1, 2), 0, warm_start=previous[:1], generator=th.Generator().manual_seed(3))
    assert th.equal(cold[0], reset[0]) and th.equal(cold[1], reset[1])
    assert not th.equal(cold[1], warm[1])


def test_deterministic_without_exploration_and_noisy_with_it():
    planner = make_planner()
    obs = th.zeros(3, 2)
    a = planner.plan(obs, 0, generator=th.Generator().manual_seed(5))
    b = planner.plan(obs, 0, generator=th.Generator().manual_seed(5))
    assert th.equal(a[0], b[0]) and th.equal(a[1], b[1])  # repeatable on the same generator
    # SkiMo's evaluation: a drawn elite, not the mean, and without the exploring decision's noise
    assert not th.equal(a[0], a[1][:, 0])
    explored = planner.plan(obs, 0, explore=True, generator=th.Generator().manual_seed(5))[0]
    assert not th.allclose(explored, a[0]) and explored.abs().max() <= 1.0
    quiet = make_planner(exploration_noise=False)
    drawn = quiet.plan(obs, 0, explore=True, generator=th.Generator().manual_seed(5))[0]
    assert th.equal(drawn, quiet.plan(obs, 0, generator=th.Generator().manual_seed(5))[0])
    mean_planner = make_planner(deterministic_elite=False)
    skill, plan = mean_planner.plan(obs, 0, generator=th.Generator().manual_seed(5))
    assert th.equal(skill, plan[:, 0])  # deterministic_elite=False: the first skill of the final mean


class FlatModel(LinearQuadraticModel):
    """R = Q = 0 everywhere (a world model that has seen no reward yet), actor pi = squashed N(0.5, 0.3^2)."""

    def reward(self, h, z):
        return th.zeros(h.shape[:-1])

    def pi(self, h):
        mean = th.full((*h.shape[:-1], 2), 0.5)
        return SquashedDiagGaussian(mean, th.full_like(mean, np.log(0.3)))


def test_with_uninformative_values_the_actor_initialised_planner_acts_like_the_actor():
    actor = th.tanh(0.5 + 0.3 * th.randn(100_000, generator=th.Generator().manual_seed(0)))
    obs = th.zeros(400, 2)

    def explored(**overrides):
        planner = CEMPlanner(FlatModel(), 2, make_planner(min_std=0.01, **overrides).config)
        return planner.plan(obs, 0, explore=True, generator=th.Generator().manual_seed(1))[0]

    tdmpc, guided, noisy = (
        explored(),
        explored(init_from_actor=True, exploration_noise=False),
        explored(init_from_actor=True),
    )
    penalised = explored(init_from_actor=True, exploration_noise=False, actor_prior_coef=1.0)
    # TD-MPC's N(0, 2^2) start: noise centred far from the actor
    assert abs(tdmpc.mean() - actor.mean()) > 0.3
    assert guided.mean().item() == pytest.approx(actor.mean().item(), abs=0.05)
    assert guided.std().item() == pytest.approx(actor.std().item(), rel=0.15)
    assert noisy.std() > 1.1 * guided.std()  # TD-MPC's extra N(0, std^2) on top of the drawn elite
    # the log pi term prefers likely skills: centred on the actor's mode tanh(0.5), narrower than its samples
    assert penalised.mean().item() == pytest.approx(np.tanh(0.5), abs=0.05)
    assert penalised.std() < 0.8 * guided.std()


def test_the_actor_log_likelihood_term_trades_value_for_staying_near_the_actor():
    """With R pulling towards GOAL and an actor at squashed N(0, 0.3^2), c = 0 heads for GOAL and a large c
    stays near the actor's mode 0."""

    class NarrowActorModel(LinearQuadraticModel):
        def pi(self, h):
            zeros = th.zeros(*h.shape[:-1], 2)
            return SquashedDiagGaussian(zeros, zeros + np.log(0.3))

    def first_skill(coef):
        config = make_planner(init_from_actor=True, exploration_noise=False, actor_prior_coef=coef).config
        planner = CEMPlanner(NarrowActorModel(), 2, config)
        return planner.plan(th.zeros(1, 2), 0, generator=th.Generator().manual_seed(2))[0][0]

    free, moderate, strong = first_skill(0.0), first_skill(0.1), first_skill(100.0)
    assert th.sign(free).tolist() == th.sign(GOAL).tolist() and free.abs().min() > 0.25
    assert free.norm() > moderate.norm() > strong.norm() and strong.abs().max() < 0.1


# --- the optimised planner against a plain one -------------------------------------------------------------

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not th.cuda.is_available(), reason="needs a GPU")),
]
ACTOR_IN_THE_PLAN = {"init_from_actor": True, "exploration_noise": False, "actor_prior_coef": 1.0}


def reference_plan(model, latent_dim, c, obs, env_steps, warm_start, explore, generator):
    """The planner's algorithm written plainly: a Python loop over the horizon calling D, R and pi step by
    step, through the world model's autograd path (its nn.Sequential), drawing the noise in the planner's
    order."""
    with th.enable_grad():
        horizon, min_std = c.horizon_at(env_steps), c.min_std_at(env_steps)
        h0 = model.encode(obs)
        batch, device = obs.shape[0], obs.device

        def value(z):
            h = h0.unsqueeze(1).expand(-1, z.shape[1], -1)
            total, discount = 0.0, 1.0
            for t in range(z.shape[2]):
                step = model.reward(h, z[:, :, t])
                if c.actor_prior_coef:
                    step = step + c.actor_prior_coef * model.pi(h).log_prob(z[:, :, t])
                total = total + discount * step
                h = model.next(h, z[:, :, t])
                discount *= c.gamma
            return total + discount * model.Q(h, _sample(model.pi(h), generator))

        h = h0.unsqueeze(1).expand(-1, c.n_policy, -1)
        actor_z = []
        for _ in range(horizon):
            actor_z.append(_sample(model.pi(h), generator).clamp(-c.clamp, c.clamp))
            h = model.next(h, actor_z[-1])
        actor_z = th.stack(actor_z, 2)
        actor_value = value(actor_z)
        if c.init_from_actor:
            mean, std = actor_z.mean(1), actor_z.std(1).clamp(min_std, c.max_std)
        else:
            mean = th.zeros(batch, horizon, latent_dim, device=device)
            std = th.full_like(mean, c.max_std)
        if warm_start is not None:
            for b in range(batch):
                if warm_start[b].abs().sum() > 0:
                    mean[b, :-1] = warm_start[b, 1:horizon]
        for _ in range(c.iterations):
            eps = th.randn(batch, c.n_samples, horizon, latent_dim, generator=generator, device=device)
            z = (mean.unsqueeze(1) + std.unsqueeze(1) * eps).clamp(-c.clamp, c.clamp)
            values = th.cat([actor_value, value(z)], 1)
            z = th.cat([actor_z, z], 1)
            elite_value, elite_index = values.topk(c.n_elites, dim=1)
            elite_z = th.stack([z[b, elite_index[b]] for b in range(batch)])
            weight = th.softmax(c.temperature * elite_value, dim=1)
            new_mean = th.einsum("bk,bktd->btd", weight, elite_z)
            var = th.einsum("bk,bktd->btd", weight, (elite_z - new_mean.unsqueeze(1)) ** 2)
            std = var.sqrt().clamp(min_std, c.max_std)
            mean = c.momentum * mean + (1 - c.momentum) * new_mean
        if explore or c.deterministic_elite:
            chosen = th.multinomial(weight, 1, generator=generator).squeeze(1)
            skill = elite_z[th.arange(batch, device=device), chosen, 0]
            if explore and c.exploration_noise:
                skill = skill + std[:, 0] * th.randn(skill.shape, generator=generator, device=device)
        else:
            skill = mean[:, 0]
        return skill.clamp(-1.0, 1.0).detach(), mean.detach()


def random_world_model(device, obs_dim=6, latent_dim=10):
    """A SkillWorldModel of the maze's sizes whose every weight, the zero-initialised heads of R and Q
    included, is random: values that tell candidates apart."""
    model = SkillWorldModel(obs_dim, latent_dim).to(device)
    generator = th.Generator().manual_seed(0)
    for parameter in model.parameters():
        parameter.data.copy_(0.1 * th.randn(parameter.shape, generator=generator))
    return model


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("settings", [TDMPC, ACTOR_IN_THE_PLAN], ids=["skimo_authors", "skimo"])
@pytest.mark.parametrize("explore", [True, False], ids=["explore", "deterministic"])
@pytest.mark.parametrize("batch", [3, 1], ids=["3 envs", "1 env"])  # 1: the rollouts share one start
def test_optimised_planner_plans_what_a_plain_one_does_on_the_same_noise(device, settings, explore, batch):
    model = random_world_model(device)
    config = PlannerConfig(
        n_samples=64, n_policy=6, n_elites=12, iterations=3, horizon=5, schedule_steps=10, **settings
    )
    obs = th.randn(batch, 6, generator=th.Generator().manual_seed(1)).to(device)
    warm_start = th.randn(batch, 5, 10, generator=th.Generator().manual_seed(2)).clamp(-1, 1).to(device)
    warm_start[1:2] = 0.0  # an episode start
    for env_steps, warm in [(4, None), (20, warm_start)]:  # horizon 3 on a cold start, then 5 warm
        planned = CEMPlanner(model, 10, config).plan(
            obs, env_steps, warm, explore, th.Generator(device).manual_seed(3)
        )
        skill, mean = reference_plan(
            model, 10, config, obs, env_steps, warm, explore, th.Generator(device).manual_seed(3)
        )
        horizon = config.horizon_at(env_steps)
        assert planned[0].device.type == device and planned[1].shape == (batch, 5, 10)
        # float32 rounding (measured: 4e-7); with the log pi term, which reaches 100 here, the values differ
        # by ~1e-6 relative between the paths, and the softmax over 0.5 v passes that on to the means (1.5e-4)
        atol = 1e-3 if config.actor_prior_coef else 1e-5
        th.testing.assert_close(planned[0], skill, rtol=0.0, atol=atol)
        th.testing.assert_close(planned[1][:, :horizon], mean, rtol=0.0, atol=atol)
        assert not planned[1][:, horizon:].any()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel", ["native", "torch"])
def test_world_model_fast_paths_equal_the_plain_ones(device, kernel, monkeypatch, request):
    """rollout, Q, pi and next without gradients (feature-major, fused first layers, in place, the hidden
    layers' bias and ELU by the compiled kernel or by torch) against the plain nn.Sequential path with
    autograd on."""
    if kernel == "native":
        if device != "cpu":
            pytest.skip("the bias-and-ELU kernel is a CPU one")
        kernel_calls = request.getfixturevalue("bias_elu_calls")
    else:
        monkeypatch.setattr(native, "_torch_path_only", True)
    model = random_world_model(device)
    generator = th.Generator().manual_seed(4)
    h, z = th.randn(2, 1, 128, generator=generator), th.rand(2, 7, 4, 10, generator=generator) * 2 - 1
    h, z = h.to(device), z.to(device)
    with th.inference_mode():
        latents, rewards = model.rollout(h, z)
        q, pi = model.Q(latents, z[..., :1, :].expand(-1, -1, 5, -1), both=True), model.pi(latents)
        # one h for all rollouts (one env's candidates): the first layer's h part is made once
        one_start = model.rollout(h[:1], z[:1])
    plain_latents, plain_rewards = WorldModel.rollout(model, h, z)
    assert latents.shape == (2, 7, 5, 128) and rewards.shape == (2, 7, 4)
    th.testing.assert_close(latents, plain_latents.detach(), rtol=1e-5, atol=1e-5)
    th.testing.assert_close(rewards, plain_rewards.detach(), rtol=1e-5, atol=1e-5)
    th.testing.assert_close(one_start[0], plain_latents[:1].detach(), rtol=1e-5, atol=1e-5)
    th.testing.assert_close(one_start[1], plain_rewards[:1].detach(), rtol=1e-5, atol=1e-5)
    plain_q = model.Q(latents.clone(), z[..., :1, :].expand(-1, -1, 5, -1).clone(), both=True)
    th.testing.assert_close(q, plain_q.detach(), rtol=1e-5, atol=1e-5)
    th.testing.assert_close(pi.base_mean, model.pi(latents.clone()).base_mean.detach(), rtol=1e-5, atol=1e-5)
    with th.inference_mode():
        h_next = model.next(h[:, 0], z[:, 0, 0])
    th.testing.assert_close(h_next, model.next(h[:, 0], z[:, 0, 0]).detach(), rtol=1e-5, atol=1e-5)
    assert model.Q(h[:, 0], z[:, 0, 0]).requires_grad  # the plain path still trains
    if kernel == "native":
        assert len(kernel_calls) > 10  # every hidden layer of D, R, Q and pi went through it


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a GPU")
def test_planning_on_the_gpu_never_waits_for_it():
    model = random_world_model("cuda")
    planner = CEMPlanner(model, 10, PlannerConfig(schedule_steps=1, **TDMPC))
    obs, generator = th.randn(2, 6, device="cuda"), th.Generator("cuda").manual_seed(0)
    _, plan = planner.plan(obs, 10, explore=True, generator=generator)  # warm up the kernels
    th.cuda.set_sync_debug_mode("error")
    try:
        skill, plan = planner.plan(obs, 10, plan, explore=True, generator=generator)
    finally:
        th.cuda.set_sync_debug_mode("default")
    assert skill.device.type == "cuda" and plan.device.type == "cuda"
