"""Callbacks of the training front end that count low-level env steps, and atomic model saving.

SB3's ``EvalCallback`` and ``CheckpointCallback`` fire every ``n`` *calls*, which on a SkillEnv are skills,
not env steps. These fire when ``num_timesteps`` (env steps, see :mod:`sb3_skills.common.env_steps`)
crosses a multiple of their frequency, so every algorithm is evaluated and saved at the same env steps.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_skills.skills.checkpoint import atomic_write_bytes


def save_model_atomic(model: BaseAlgorithm, path: str | Path) -> None:
    """``model.save(path)``, written to a temporary file first and moved into place (no half-written zips)."""
    buffer = io.BytesIO()
    model.save(buffer)
    atomic_write_bytes(path, buffer.getvalue())


class EnvStepCheckpointCallback(BaseCallback):
    """Saves ``save_path/rl_model_<env steps>_steps.zip`` every ``save_freq`` env steps (zoo naming)."""

    def __init__(
        self, save_freq: int, save_path: str | Path, name_prefix: str = "rl_model", verbose: int = 0
    ):
        super().__init__(verbose)
        self.save_freq = save_freq
        self.save_path = Path(save_path)
        self.name_prefix = name_prefix

    def _on_training_start(self) -> None:
        self._next_save = (self.model.num_timesteps // self.save_freq + 1) * self.save_freq

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_save:
            path = self.save_path / f"{self.name_prefix}_{self.num_timesteps}_steps.zip"
            save_model_atomic(self.model, path)
            if self.verbose:
                print(f"Saving model checkpoint to {path}")
            self._next_save = (self.num_timesteps // self.save_freq + 1) * self.save_freq
        return True


class EnvStepEvalCallback(BaseCallback):
    """Evaluates the policy every ``eval_freq`` env steps and once more at the end of training.

    Records ``eval/mean_reward``, ``eval/mean_ep_length`` (env steps, when the low-level env is wrapped in a
    Monitor), ``eval/success_rate`` (``info["is_success"]`` at episode end) and ``time/env_steps``; writes
    ``log_path/evaluations.npz`` (``timesteps`` in env steps, ``results``, ``ep_lengths``, ``successes``,
    one row per evaluation) and ``best_model_save_path/best_model.zip`` when the mean return improves.

    :param eval_env: a VecEnv like the training env (its own instance)
    :param eval_freq: env steps between evaluations
    :param n_eval_episodes: episodes per evaluation
    :param deterministic: act with the policy's mean
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_freq: int,
        n_eval_episodes: int = 5,
        deterministic: bool = True,
        log_path: str | Path | None = None,
        best_model_save_path: str | Path | None = None,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose)
        self.eval_env = eval_env
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.deterministic = deterministic
        self.log_path = Path(log_path) if log_path is not None else None
        self.best_model_save_path = Path(best_model_save_path) if best_model_save_path is not None else None
        self.best_mean_reward = -np.inf
        self.timesteps: list[int] = []
        self.results: list[list[float]] = []
        self.ep_lengths: list[list[int]] = []
        self.successes: list[list[bool]] = []

    def _on_training_start(self) -> None:
        self._next_eval = (self.model.num_timesteps // self.eval_freq + 1) * self.eval_freq

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self.evaluate()
            self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq
        return True

    def _on_training_end(self) -> None:
        if self.n_calls > 0 and (not self.timesteps or self.timesteps[-1] != self.num_timesteps):
            self.evaluate()

    def evaluate(self) -> None:
        """One evaluation: logs, appends to evaluations.npz, and keeps the best model."""
        episode_successes: list[bool] = []

        def record_success(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
            if locals_["done"]:
                episode_successes.append(bool(locals_["info"].get("is_success", False)))

        rewards, lengths = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=self.deterministic,
            return_episode_rewards=True,
            callback=record_success,
            warn=False,
        )
        assert isinstance(rewards, list) and isinstance(lengths, list)
        self.timesteps.append(self.num_timesteps)
        self.results.append(rewards)
        self.ep_lengths.append(lengths)
        self.successes.append(episode_successes)
        mean_reward = float(np.mean(rewards))
        if self.log_path is not None:
            buffer = io.BytesIO()
            np.savez(
                buffer,
                timesteps=np.array(self.timesteps),
                results=np.array(self.results),
                ep_lengths=np.array(self.ep_lengths),
                successes=np.array(self.successes),
            )
            atomic_write_bytes(self.log_path / "evaluations.npz", buffer.getvalue())
        if self.verbose:
            print(
                f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean_reward:.2f} "
                f"+/- {np.std(rewards):.2f}, success rate {np.mean(episode_successes):.2f}"
            )
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", float(np.mean(lengths)))
        self.logger.record("eval/success_rate", float(np.mean(episode_successes)))
        self.logger.record("time/env_steps", self.num_timesteps)
        self.logger.dump(self.num_timesteps)
        if mean_reward > self.best_mean_reward:
            self.best_mean_reward = mean_reward
            if self.best_model_save_path is not None:
                save_model_atomic(self.model, self.best_model_save_path / "best_model.zip")
