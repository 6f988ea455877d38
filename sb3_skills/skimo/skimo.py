"""SkiMo (Shi et al., 2022): skill-dynamics world model, CEM planning in skill space, prior-regularised actor.

An SB3 off-policy algorithm acting in :class:`~sb3_skills.SkillEnv` (docs/method.md, "SkiMo"). Per update, on
B sequences of N skill transitions (s_i, z_i, r_i, s_{i+1}) and the latent rollout h_0 = E(s_0),
h_{i+1} = D(h_i, z_i):

- model loss  sum_i rho^i [c_L ||D(h_i, z_i) - E_target(s_{i+1})||^2 + c_R (R(h_i, z_i) - r_i)^2
  + c_Q sum_q (Q_q(h_i, z_i) - y_i)^2],  y_i = r_i + gamma (1 - term_i) min_q Q_target_q(E_target(s_{i+1}),
  z'), z' ~ pi(.|E_target(s_{i+1}));
- actor loss  sum_i rho^i [alpha KL(pi(.|E(s_i)) || p(.|E_0(s_i))) - min_q Q_q(h_i, z~pi(.|h_i))]: the value
  term on the rollout latents h_i (detached), the KL on the real states s_i, with the prior on the frozen
  pretrained encoder E_0 (see :meth:`SkiMo.actor_loss` and :mod:`sb3_skills.skimo.policies` for why);
- alpha tuned towards the target divergence: min over log alpha of log alpha (target - KL) (SAC's entropy
  tuning with KL for -log pi, :class:`~sb3_skills.common.kl_coefficient.KLCoefficient`, as SPiRL).

The same class gives the ablations: ``use_planner=False`` (skimo_no_cem, acts with the actor), a checkpoint
pretrained without joint training (skimo_no_joint), and ``skills=None`` (flat TD-MPC: H = 1 in the raw action
space, world model from scratch, prior the squashed N(0, I)); and the variants of sb3_skills.experiment.algos
(skimo_authors, skimo_long, skimo_log_pi).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_skills.common.env_steps import EnvStepCountingMixin
from sb3_skills.common.errors import UserError, check_finite
from sb3_skills.common.kl_coefficient import KLCoefficient
from sb3_skills.skills.checkpoint import load_skills
from sb3_skills.skills.distributions import kl_squashed
from sb3_skills.skills.model import SkillModel
from sb3_skills.skills.skill_env import skills_for
from sb3_skills.skimo.buffers import SequenceReplayBuffer, SequenceSamples
from sb3_skills.skimo.policies import SkiMoPolicy


class SkiMo(EnvStepCountingMixin, OffPolicyAlgorithm):
    """SkiMo; defaults are SkiMo's maze values (docs/hyperparameters.md). Every count of steps is in low-level
    env steps.

    :param policy: "SkiMoPolicy" (or its alias "MlpPolicy")
    :param env: a :class:`~sb3_skills.SkillEnv` built with ``skills`` (or the raw env when ``skills`` is None)
    :param skills: the SkiMo skill model, or the path of its checkpoint: E, D, the normaliser and the prior
        come from it, and its H sets the cadence; None takes the SkillEnv's, and on an env without skills is
        the flat TD-MPC baseline (H = 1)
    :param learning_rate: of the model and the actor (Adam)
    :param buffer_size: skill transitions kept
    :param learning_starts: env steps of warm-up, acting with the actor (the prior at first), before updates
    :param batch_size: sequences per update
    :param sequence_length: N, skill transitions per sequence (SkiMo's n_skill)
    :param tau: Polyak coefficient of E_target and Q_target
    :param target_update_interval: updates between target updates
    :param gamma: discount per skill (per env step when flat)
    :param train_every: env steps between rounds of ``gradient_steps`` updates (train_freq is this over H *
        n_envs env.step calls; a skill cut short by an episode end counts as H)
    :param gradient_steps: updates per round
    :param catch_up: the first round, at the end of the warm-up, makes the updates the warm-up would have
        earned at the usual rate, ``learning_starts * gradient_steps / train_every`` (SkiMo's code: 50,000 x
        10 / 500 = 1,000), so that R and Q have learned from the warm-up's data before the planner relies on
        them
    :param rho: discount of the loss terms along a sequence
    :param consistency_coef: c_L
    :param reward_coef: c_R
    :param value_coef: c_Q
    :param target_kl: the divergence KL(pi || p) that alpha is tuned towards
    :param kl_coef: alpha; "auto" tunes it from 1.0, "auto_0.1" from 0.1, a float fixes it
    :param kl_coef_lr: learning rate of log alpha
    :param max_grad_norm: gradient clipping of the model and the actor
    :param use_planner: act with CEM; False acts with the actor (skimo_no_cem)
    :param train_encoder: fine-tune E with the model loss (SkiMo's code); False freezes the pretrained E, as
        ``--algo skimo`` does (docs/deviations.md has the measurement behind it)
    :param planner_kwargs: :class:`~sb3_skills.skimo.planner.PlannerConfig` fields (gamma defaults to
        ``gamma``)
    :param policy_kwargs: more :class:`SkiMoPolicy` arguments (``world_model_kwargs`` override the sizes read
        from ``skills``); a loaded model exposes its skill model as :attr:`skills`
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "SkiMoPolicy": SkiMoPolicy,
        "MlpPolicy": SkiMoPolicy,
    }
    policy: SkiMoPolicy
    replay_buffer: SequenceReplayBuffer

    def __init__(
        self,
        policy: str | type[SkiMoPolicy],
        env: GymEnv | str | None,
        skills: SkillModel | str | Path | None = None,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 50_000,
        batch_size: int = 128,
        sequence_length: int = 10,
        tau: float = 0.01,
        target_update_interval: int = 2,
        gamma: float = 0.99,
        train_every: int = 500,
        gradient_steps: int = 10,
        catch_up: bool = True,
        rho: float = 0.5,
        consistency_coef: float = 2.0,
        reward_coef: float = 0.5,
        value_coef: float = 0.1,
        target_kl: float = 3.0,
        kl_coef: str | float = "auto",
        kl_coef_lr: float = 3e-4,
        max_grad_norm: float = 100.0,
        use_planner: bool = True,
        train_encoder: bool = True,
        planner_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            gradient_steps=gradient_steps,
            replay_buffer_class=SequenceReplayBuffer,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            support_multi_env=True,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.sequence_length = sequence_length
        self.target_update_interval = target_update_interval
        self.train_every = train_every
        self.catch_up = catch_up
        self.rho = rho
        self.consistency_coef = consistency_coef
        self.reward_coef = reward_coef
        self.value_coef = value_coef
        self.target_kl = target_kl
        self.kl_coef = kl_coef
        self.kl_coef_lr = kl_coef_lr
        self.max_grad_norm = max_grad_norm
        self.use_planner = use_planner
        self.train_encoder = train_encoder
        self.planner_kwargs = dict(planner_kwargs or {})
        self.planner_kwargs.setdefault("gamma", gamma)

        self._initial_skills = skills_for(
            "SkiMo", self.env, load_skills(skills) if isinstance(skills, (str, Path)) else skills
        )
        if env is not None:
            self._check_spaces()
        self.skill_horizon = 1
        self.policy_kwargs.update(
            planner_kwargs=self.planner_kwargs,
            use_planner=use_planner,
            train_encoder=train_encoder,
        )
        if self._initial_skills is not None:
            self.skill_horizon = self._initial_skills.config.horizon
            self.policy_kwargs.update(
                skill_config=self._initial_skills.config.to_dict(),
                skills_path=self._initial_skills.checkpoint_path,
            )
        if env is not None:  # SB3 counts train_freq in env.step calls: n_envs skills of H env steps each
            self.train_freq = max(1, round(train_every / (self.skill_horizon * self.n_envs)))
        # Which envs start an episode at the next action, and their warm starts; sized in _setup_learn.
        self._episode_starts = np.ones(1, dtype=bool)
        self._plan_state: np.ndarray | None = None
        if _init_setup_model:
            self._setup_model()

    def _check_spaces(self) -> None:
        obs_space, action_space = self.observation_space, self.action_space
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise UserError(f"SkiMo needs flat Box observations, but the env's are {obs_space}.")
        assert isinstance(action_space, spaces.Box)
        if not (np.all(action_space.low == -1) and np.all(action_space.high == 1)):
            raise UserError(f"SkiMo needs actions in [-1, 1], but the env's are {action_space}.")
        if self._initial_skills is None:
            return
        c = self._initial_skills.config
        if c.method != "skimo":
            raise UserError(f"SkiMo needs a skimo skill checkpoint (with E and D), got a {c.method} one.")
        if obs_space.shape[0] != c.obs_dim or action_space.shape != (c.latent_dim,):
            raise UserError(
                f"The env (observations {obs_space.shape}, actions {action_space.shape}) does not fit the "
                "skill "
                f"model ({c.obs_dim}-d states, {c.latent_dim}-d skills): wrap the env in SkillEnv(env, "
                "skills)."
            )

    def _setup_model(self) -> None:
        super()._setup_model()
        if self._initial_skills is not None:
            self.policy.init_from_skills(self._initial_skills)
        self.kl_coefficient = KLCoefficient(self.kl_coef, self.target_kl, self.kl_coef_lr).to(self.device)

    @property
    def skills(self) -> SkillModel | None:
        """The frozen skill model inside the policy (decoder included, so a SkillEnv can be rebuilt); None
        when flat."""
        return self.policy.skills

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_initial_skills", "_plan_state", "_episode_starts"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "policy.model_optimizer", "policy.actor_optimizer", "kl_coefficient"]
        if self.kl_coefficient.optimizer is not None:
            state_dicts.append("kl_coefficient.optimizer")
        return state_dicts, []

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)
        self._episode_starts = np.ones(self.n_envs, dtype=bool)
        self._plan_state = None
        self._on_step()
        return result

    def _on_step(self) -> None:
        """Keeps the policy's env-step count (the planner's schedules, saved with the policy) current."""
        self.policy.env_steps.fill_(self.num_timesteps)

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Warm-up: a sample of the actor; then a plan with exploration, warm-started unless an episode
        began."""
        obs, _ = self.policy.obs_to_tensor(self._last_obs)  # type: ignore[arg-type]
        assert isinstance(obs, th.Tensor)
        plan = self.num_timesteps >= learning_starts
        skills, self._plan_state = self.policy.act(
            obs, self._plan_state, self._episode_starts, explore=True, plan=plan
        )
        self._episode_starts[:] = False
        return skills, skills

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        self._episode_starts = np.asarray(dones, dtype=bool).copy()  # these envs were reset by the VecEnv

    def model_loss(self, batch: SequenceSamples) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        """The rho-weighted multi-step model loss (module docstring) over the latent rollout from E(s_0).

        :return: the loss to minimise, the rollout latents h_i (B, N, hdim) (the actor's states), and the
            unweighted terms for logging
        """
        wm = self.policy.world_model
        n = batch.rewards.shape[1]
        with th.no_grad():
            next_h = wm.encode_target(batch.next_observations)  # E_target(s_{i+1}), (B, N, hdim)
            next_z = wm.pi(next_h).sample()
            y = batch.rewards + self.gamma * (1 - batch.terminations) * wm.Q(next_h, next_z, target=True)
        # The latent rollout h_0 = E(s_0), h_{i+1} = D(h_i, z_i); then every term on each step's own h_i at
        # once.
        latents = [wm.encode(batch.observations[:, 0])]
        for i in range(n):
            latents.append(wm.next(latents[-1], batch.actions[:, i]))
        h, h_next = th.stack(latents[:-1], 1), th.stack(latents[1:], 1)  # h_i and D(h_i, z_i): (B, N, hdim)
        weight = self.rho ** th.arange(n, device=h.device) * batch.mask  # rho^i on the real steps
        consistency = (weight * (h_next - next_h).pow(2).mean(-1)).sum(1)
        reward_loss = (weight * (wm.reward(h, batch.actions) - batch.rewards).pow(2)).sum(1)
        value_loss = (weight * (wm.Q(h, batch.actions, both=True) - y).pow(2).sum(0)).sum(1)
        # SkiMo and TD-MPC scale the sum over the sequence by 1 / N.
        loss = (
            self.consistency_coef * consistency
            + self.reward_coef * reward_loss
            + self.value_coef * value_loss
        ).mean() / n
        terms = {
            "consistency": consistency.mean() / n,
            "reward_loss": reward_loss.mean() / n,
            "value_loss": value_loss.mean() / n,
            "q_target": (batch.mask * y).sum() / batch.mask.sum(),
        }
        return loss, h, terms

    def actor_loss(
        self, latents: th.Tensor, observations: th.Tensor, mask: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """sum_i rho^i [alpha KL(pi(.|E(s_i)) || p(.|E_0(s_i))) - min_q Q_q(h_i, z ~ pi(.|h_i))]: the value
        term on the detached rollout latents h_i (B, N, hdim), the KL on the encoded real states s_i (B, N,
        obs_dim).

        The prior reads real states (through E_0, :mod:`sb3_skills.skimo.policies`), so the KL is taken where
        the actor reads the same states, E(s_i), which is also where it acts: on the rollout latents it
        carried the model's prediction error (measured on the maze at 0.1M env steps: KL 5 to 17 nats on
        h_1..h_9 against 1.5 to 2.3 on E(s_i)), which the actor cannot reduce, so alpha rose without end.

        :return: the loss and the mean KL over the real steps (detached, for alpha's update)
        """
        wm = self.policy.world_model
        with th.no_grad():
            encoded, prior = wm.encode(observations), self.policy.prior(observations)
        kl = kl_squashed(wm.pi(encoded), prior)  # (B, N)
        q = wm.Q(latents.detach(), wm.pi(latents.detach()).rsample())
        weight = self.rho ** th.arange(mask.shape[1], device=mask.device) * mask
        alpha = self.kl_coefficient.value
        loss = (weight * (alpha * kl - q)).sum(1).mean() / mask.shape[1]
        return loss, ((mask * kl).sum() / mask.sum()).detach()

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """``gradient_steps`` updates; a non-finite loss term raises
        :class:`~sb3_skills.common.errors.NonFiniteError` before its optimiser steps."""
        self.policy.set_training_mode(True)
        wm = self.policy.world_model
        self._update_learning_rate([self.policy.model_optimizer, self.policy.actor_optimizer])
        logs: dict[str, list[th.Tensor]] = defaultdict(list)  # read back once per round, not per update
        if self.catch_up and self._n_updates == 0:
            gradient_steps = max(
                gradient_steps, self.learning_starts * self.gradient_steps // self.train_every
            )
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample_sequences(batch_size, self.sequence_length)

            model_loss, latents, terms = self.model_loss(batch)
            check_finite(self.num_timesteps, **terms, model_loss=model_loss)
            self.policy.model_optimizer.zero_grad()
            model_loss.backward()
            model_grad = th.nn.utils.clip_grad_norm_(wm.model_parameters(), self.max_grad_norm)
            self.policy.model_optimizer.step()

            wm.qs.requires_grad_(False)  # the actor loss trains pi only
            actor_loss, kl = self.actor_loss(latents, batch.observations, batch.mask)
            check_finite(self.num_timesteps, kl=kl, actor_loss=actor_loss)
            self.policy.actor_optimizer.zero_grad()
            actor_loss.backward()
            actor_grad = th.nn.utils.clip_grad_norm_(wm.actor.parameters(), self.max_grad_norm)
            self.policy.actor_optimizer.step()
            wm.qs.requires_grad_(True)

            kl_coef_loss = self.kl_coefficient.loss(kl)
            if kl_coef_loss is not None:
                check_finite(self.num_timesteps, kl_coef_loss=kl_coef_loss)
                self.kl_coefficient.step(kl_coef_loss)
                logs["kl_coef_loss"].append(kl_coef_loss.detach())

            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                wm.update_targets(self.tau)
            for name, value in {
                "model_loss": model_loss,
                "actor_loss": actor_loss,
                "kl": kl,
                "kl_coef": self.kl_coefficient.value,
                "model_grad_norm": model_grad,
                "actor_grad_norm": actor_grad,
                **terms,
            }.items():
                logs[name].append(th.as_tensor(value).detach())

        planner = self.policy.planner.config
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/plan_horizon", planner.horizon_at(self.num_timesteps))
        self.logger.record("train/plan_min_std", planner.min_std_at(self.num_timesteps))
        means = (
            th.stack([th.stack(values).float().mean() for values in logs.values()]).tolist() if logs else []
        )
        for name, mean in zip(logs, means, strict=True):
            self.logger.record(f"train/{name}", mean)
