"""MPPI-style CEM planning in skill space: SkiMo's (Shi et al., 2022), which is TD-MPC's (Hansen et al.).

The planner needs only a world model's ``encode``, ``next``, ``reward``, ``Q``, ``pi`` and ``rollout`` (D and
R along a skill sequence; :class:`WorldModel`). A decision from an observation s:

1. h_0 = E(s); ``n_policy`` actor trajectories z_t ~ pi(.|h_t), h_{t+1} = D(h_t, z_t); the sampling
   distribution starts at mean 0 (the previous plan shifted by one skill where there is one) and std
   ``max_std``, or at the actor trajectories' per-step mean and std (``init_from_actor``);
2. ``iterations`` times: ``n_samples`` skill sequences z_{0:T} ~ N(mean, std^2) clamped to [-0.999, 0.999],
   rolled out by the model (h_{0:T} and R(h_t, z_t) of the actor trajectories come from their own rollout);
   value v = sum_t gamma^t [R(h_t, z_t) + c log pi(z_t|h_t)] + gamma^T min_q Q_q(h_T, pi(h_T)), with
   c = ``actor_prior_coef`` (SkiMo and TD-MPC: c = 0); the ``n_elites`` best (actor trajectories included)
   weighted by w = exp(temperature (v - v_max)); mean <- momentum mean + (1 - momentum) sum w z / sum w,
   std <- sqrt(sum w (z - mean')^2 / sum w) clamped to [min_std, max_std];
3. the skill is the first of an elite drawn in proportion to w, plus N(0, std^2) noise when exploring
   (``exploration_noise``), as SkiMo's code acts in training and (without the noise) in evaluation; with
   ``deterministic_elite=False`` a deterministic decision is the first skill of the mean instead. The mean,
   shifted by one skill, warm-starts the next decision.

The defaults are SkiMo's code's (``--algo skimo_authors``). ``init_from_actor`` and no exploration noise bring
the actor into the plan, as ``--algo skimo`` plans (``actor_prior_coef > 0`` too, as ``--algo skimo_log_pi``):
with the code's settings the planner climbed the errors of the reward and value heads on this maze and never
learned it (docs/deviations.md has the measurements).

Everything is batched over envs and candidates; the Python loops are the iterations, the actor trajectories'
steps and, inside the model's ``rollout``, the candidates' steps. Nothing in a decision reads a tensor back to
the host (no ``.item()``, no boolean indexing, the elite drawn without ``th.multinomial``'s check of its
weights), so on a GPU the whole decision queues up without waiting for the device.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Protocol

import torch as th

from sb3_skills.common.errors import UserError
from sb3_skills.skills.distributions import SquashedDiagGaussian


class WorldModel(Protocol):
    """What the planner uses of a latent world model (TD-MPC's interface, plus ``rollout``, which the planner
    spends nearly all of its time in); every method accepts any leading batch shape."""

    def encode(self, obs: th.Tensor) -> th.Tensor: ...

    def next(self, h: th.Tensor, z: th.Tensor) -> th.Tensor: ...

    def reward(self, h: th.Tensor, z: th.Tensor) -> th.Tensor: ...

    def Q(self, h: th.Tensor, z: th.Tensor) -> th.Tensor: ...

    def pi(self, h: th.Tensor) -> SquashedDiagGaussian: ...

    def rollout(self, h: th.Tensor, z: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The latents h_{0:T} (..., T + 1, hdim) and rewards R(h_t, z_t) (..., T) of h_{t+1} = D(h_t, z_t)
        along skills z (..., T, zdim) from h (..., hdim), whose leading dimensions broadcast against z's.

        This plain loop over ``next`` and ``reward`` is what a model inherits by subclassing the protocol; a
        model may compute the same faster (:class:`~sb3_skills.skimo.world_model.SkillWorldModel` does).
        """
        lead = th.broadcast_shapes(h.shape[:-1], z.shape[:-2])
        latents, rewards = [h.expand(*lead, h.shape[-1])], []
        for t in range(z.shape[-2]):
            rewards.append(self.reward(latents[-1], z[..., t, :]))
            latents.append(self.next(latents[-1], z[..., t, :]))
        return th.stack(latents, -2), th.stack(rewards, -1)


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    """``start`` at step 0 moving linearly to ``end`` at ``duration``, then constant."""
    fraction = min(max(step / duration, 0.0), 1.0) if duration > 0 else 1.0
    return (1 - fraction) * start + fraction * end


@dataclass
class PlannerConfig:
    """CEM settings; the defaults are SkiMo's code's maze values, which are TD-MPC's except the schedules
    (docs/hyperparameters.md).

    :param n_samples: Gaussian candidate skill sequences per iteration
    :param n_policy: actor trajectories mixed into the candidates
    :param horizon: planning horizon T in skills once the schedule has grown it
    :param iterations: CEM iterations per decision
    :param n_elites: candidates the mean and std are refitted to
    :param temperature: w = exp(temperature (v - v_max))
    :param momentum: weight of the previous mean in the mean update
    :param max_std: upper clamp of the std, and its value at the first iteration
    :param min_std: lower clamp of the std once the schedule has lowered it
    :param horizon_start: planning horizon at env step 0
    :param min_std_start: lower clamp of the std at env step 0
    :param schedule_steps: env steps over which the horizon grows and the std floor falls, linearly
    :param gamma: discount per skill of the value of a candidate
    :param clamp: candidates are clamped to [-clamp, clamp]
    :param init_from_actor: start the sampling distribution at the actor trajectories' mean and std (else
        TD-MPC's mean 0 and std ``max_std``); a warm start still replaces the mean of the skills it covers
    :param exploration_noise: add N(0, std^2) to the drawn elite when exploring (SkiMo, TD-MPC)
    :param actor_prior_coef: c in the value's c sum_t gamma^t log pi(z_t | h_t), what leaving the actor costs
    :param deterministic_elite: a deterministic decision draws an elite too (from the caller's generator, so
        it is repeatable), without noise, as SkiMo's code evaluates; False: the first skill of the mean
    """

    n_samples: int = 512
    n_policy: int = 25
    horizon: int = 10
    iterations: int = 6
    n_elites: int = 64
    temperature: float = 0.5
    momentum: float = 0.1
    max_std: float = 2.0
    min_std: float = 0.01
    horizon_start: int = 1
    min_std_start: float = 0.5
    schedule_steps: int = 1_000_000
    gamma: float = 0.99
    clamp: float = 0.999
    init_from_actor: bool = False
    exploration_noise: bool = True
    actor_prior_coef: float = 0.0
    deterministic_elite: bool = True

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.n_elites < 1:
            raise UserError(f"The planner needs at least one iteration and one elite, got {self}.")
        if self.n_elites > self.n_samples + self.n_policy:
            raise UserError(
                f"The planner's n_elites ({self.n_elites}) exceeds its {self.n_samples + self.n_policy} "
                "candidates."
            )
        if self.init_from_actor and self.n_policy < 2:
            raise UserError(
                "init_from_actor takes the std of the actor trajectories, so n_policy must be at least 2, "
                f"got {self.n_policy}."
            )
        if not 1 <= self.horizon_start <= self.horizon:
            raise UserError(
                f"The planner's horizon_start must be in [1, horizon={self.horizon}], got "
                f"{self.horizon_start}."
            )

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> PlannerConfig:
        """The config of ``kwargs``; an unknown name is a one-sentence :class:`UserError`."""
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            raise UserError(f"Unknown planner settings {unknown}; use {names}.")
        return cls(**kwargs)

    def horizon_at(self, env_steps: int) -> int:
        """The planning horizon after ``env_steps`` env steps: horizon_start -> horizon (rounded down)."""
        return int(linear_schedule(self.horizon_start, self.horizon, self.schedule_steps, env_steps))

    def min_std_at(self, env_steps: int) -> float:
        """The std floor after ``env_steps`` env steps: min_std_start -> min_std."""
        return linear_schedule(self.min_std_start, self.min_std, self.schedule_steps, env_steps)


def _sample(dist: SquashedDiagGaussian, generator: th.Generator | None) -> th.Tensor:
    """z = tanh(mean + std * eps) with eps from ``generator`` (a reparameterised sample of ``dist``)."""
    eps = th.randn(dist.base_mean.shape, generator=generator, device=dist.base_mean.device)
    return th.tanh(dist.base_mean + dist.base_log_std.exp() * eps)


class CEMPlanner:
    """Plans skills for a batch of observations with :class:`PlannerConfig`'s CEM (module docstring).

    :param model: the world model (:class:`WorldModel`)
    :param latent_dim: size of a skill z
    :param config: the CEM settings
    """

    def __init__(self, model: WorldModel, latent_dim: int, config: PlannerConfig | None = None) -> None:
        self.model = model
        self.latent_dim = latent_dim
        self.config = config or PlannerConfig()

    def _value(
        self, latents: th.Tensor, rewards: th.Tensor, z: th.Tensor, generator: th.Generator | None
    ) -> th.Tensor:
        """v = sum_t gamma^t [R(h_t, z_t) + c log pi(z_t|h_t)] + gamma^T min_q Q_q(h_T, pi(h_T)) of candidates
        z (B, N, T, zdim) from their rollout's latents h_{0:T} (B, N, T + 1, hdim), whose h_0 is the same for
        all N candidates of a row, and rewards R(h_t, z_t) (B, N, T), with c = ``actor_prior_coef``."""
        horizon = z.shape[-2]
        discount = self.config.gamma ** th.arange(horizon + 1, device=z.device)
        step_value = rewards
        if self.config.actor_prior_coef:
            # pi(.|h_0) once per row, not once per candidate: at the short horizons of a run's start the
            # actor at h_0 is a large part of the decision's arithmetic
            log_pi = self.model.pi(latents[:, :1, 0]).log_prob(z[:, :, 0]).unsqueeze(-1)
            if horizon > 1:
                log_pi_after = self.model.pi(latents[:, :, 1:horizon]).log_prob(z[:, :, 1:])
                log_pi = th.cat([log_pi, log_pi_after], -1)
            step_value = step_value + self.config.actor_prior_coef * log_pi
        h_end = latents[..., horizon, :]
        end_value = self.model.Q(h_end, _sample(self.model.pi(h_end), generator))
        return (discount[:horizon] * step_value).sum(-1) + discount[horizon] * end_value

    def _actor_trajectories(
        self, h: th.Tensor, horizon: int, generator: th.Generator | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """``n_policy`` skill sequences z_t ~ pi(.|h_t), h_{t+1} = D(h_t, z_t) from h (B, hdim): the skills
        (B, n_policy, T, zdim) and their latents h_{0:T} (B, n_policy, T + 1, hdim)."""
        latents = [h.unsqueeze(1).expand(-1, self.config.n_policy, -1)]
        skills = []
        for _ in range(horizon):
            z = _sample(self.model.pi(latents[-1]), generator).clamp(-self.config.clamp, self.config.clamp)
            skills.append(z)
            latents.append(self.model.next(latents[-1], z))
        return th.stack(skills, 2), th.stack(latents, 2)

    @th.inference_mode()
    def plan(
        self,
        obs: th.Tensor,
        env_steps: int,
        warm_start: th.Tensor | None = None,
        explore: bool = False,
        generator: th.Generator | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        """One decision for each of B observations.

        :param obs: raw observations (B, obs_dim)
        :param env_steps: env steps so far, for the horizon and std-floor schedules
        :param warm_start: the means (B, horizon, zdim) returned by the previous decision, or None for a cold
            start; zero rows are cold starts (what an episode start sets)
        :param explore: draw an elite, plus std noise if ``exploration_noise`` (training), instead of
            returning the mean's first skill
        :param generator: the source of all sampling noise (None: torch's global generator)
        :return: skills (B, zdim) in [-1, 1], and the final means (B, horizon, zdim) to warm-start the next
            decision (padded with zeros beyond the current planning horizon)
        """
        c = self.config
        horizon, min_std = c.horizon_at(env_steps), c.min_std_at(env_steps)
        h = self.model.encode(obs)
        batch, device = obs.shape[0], obs.device
        actor_z, actor_h = self._actor_trajectories(h, horizon, generator)
        actor_value = self._value(actor_h, self.model.reward(actor_h[:, :, :-1], actor_z), actor_z, generator)
        if c.init_from_actor:
            mean = actor_z.mean(1)
            std = actor_z.std(1).clamp(min_std, c.max_std)
        else:
            mean = th.zeros(batch, horizon, self.latent_dim, device=device)
            std = th.full_like(mean, c.max_std)
        if warm_start is not None:  # the previous plan shifted by one skill (zero rows are cold starts)
            warm = (warm_start.flatten(1).abs().sum(1) > 0)[:, None, None]
            mean[:, :-1] = th.where(warm, warm_start[:, 1:horizon], mean[:, :-1])
        for _ in range(c.iterations):
            eps = th.randn(batch, c.n_samples, horizon, self.latent_dim, generator=generator, device=device)
            z = (mean.unsqueeze(1) + std.unsqueeze(1) * eps).clamp(-c.clamp, c.clamp)
            latents, rewards = self.model.rollout(h.unsqueeze(1), z)
            value = th.cat([actor_value, self._value(latents, rewards, z, generator)], 1)
            z = th.cat([actor_z, z], 1)
            elite_value, elite_index = value.topk(c.n_elites, dim=1)
            elite_z = z[th.arange(batch, device=device)[:, None], elite_index]  # (B, K, T, zdim)
            # w = exp(temperature (v - v_max)), normalised over the elites
            weight = th.softmax(c.temperature * elite_value, dim=1)[:, :, None, None]
            new_mean = (weight * elite_z).sum(1)
            std = (weight * (elite_z - new_mean.unsqueeze(1)).pow(2)).sum(1).sqrt().clamp(min_std, c.max_std)
            mean = c.momentum * mean + (1 - c.momentum) * new_mean

        if explore or c.deterministic_elite:  # an elite in proportion to its weight
            # argmax_k w_k / E_k with E_k ~ Exp(1): th.multinomial's own single draw, without its check of w,
            # which waits for a GPU
            race = th.empty_like(weight[:, :, 0, 0]).exponential_(generator=generator)
            chosen = (weight[:, :, 0, 0] / race).argmax(1)
            skill = elite_z[th.arange(batch, device=device), chosen, 0]
            if explore and c.exploration_noise:
                skill = skill + std[:, 0] * th.randn(skill.shape, generator=generator, device=device)
        else:
            skill = mean[:, 0]
        plan = th.zeros(batch, c.horizon, self.latent_dim, device=device)
        plan[:, :horizon] = mean
        return skill.clamp(-1.0, 1.0), plan
