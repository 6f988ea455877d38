"""The CEM planner: optimises a known problem better than random shooting, schedules, warm start, determinism."""

import numpy as np
import pytest
import torch as th

from sb3_skills.common.errors import UserError
from sb3_skills.skills.distributions import SquashedDiagGaussian
from sb3_skills.skimo.planner import CEMPlanner, PlannerConfig

GOAL = th.tensor([0.6, -0.4])
STEP = 0.25
TDMPC = {"init_from_actor": False, "exploration_noise": True, "actor_prior_coef": 0.0}  # TD-MPC's planner


class LinearQuadraticModel:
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
    assert config.min_std_at(0) == 0.05 and config.min_std_at(2_000_000) == 0.01
    assert config.min_std_at(500_000) == pytest.approx(0.03)
    with pytest.raises(UserError, match="n_elites"):
        PlannerConfig(n_samples=10, n_policy=0, n_elites=11)
    with pytest.raises(UserError, match="at least one iteration"):
        PlannerConfig(iterations=0)
    with pytest.raises(UserError, match="n_policy must be at least 2"):
        PlannerConfig(n_policy=1, init_from_actor=True)
    with pytest.raises(UserError, match=r"Unknown planner settings \['samples'\]"):
        PlannerConfig.from_kwargs({"samples": 3})


def test_warm_start_is_the_previous_plan_shifted_and_zero_rows_start_cold():
    planner = make_planner(momentum=1.0)  # the mean never moves: the plan is the initial mean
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
    assert th.equal(a[0], b[0]) and th.equal(a[1], b[1])
    assert th.equal(a[0], a[1][:, 0])  # deterministic: the first skill of the final mean
    explored = planner.plan(obs, 0, explore=True, generator=th.Generator().manual_seed(5))[0]
    assert not th.allclose(explored, a[0]) and explored.abs().max() <= 1.0


class FlatModel(LinearQuadraticModel):
    """R = Q = 0 everywhere (a world model that has seen no reward yet) and an actor pi = squashed N(0.5, 0.3^2)."""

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
    """With R pulling towards GOAL and an actor at squashed N(0, 0.3^2), c = 0 heads for GOAL and a large c stays
    near the actor's mode 0."""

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
