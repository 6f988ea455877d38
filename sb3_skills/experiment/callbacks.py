"""Callbacks of the training front end that count low-level env steps, atomic model saving, and a stop on
SIGINT or SIGTERM at a fresh checkpoint.

SB3's ``EvalCallback`` and ``CheckpointCallback`` fire every ``n`` *calls*, which on a SkillEnv are skills,
not env steps. These fire when ``num_timesteps`` (env steps, see :mod:`sb3_skills.common.env_steps`)
crosses a multiple of their frequency, so every algorithm is evaluated and saved at the same env steps.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_skills.common.errors import check_finite
from sb3_skills.common.files import atomic_write_bytes
from sb3_skills.experiment.run_folder import BEST_MODEL_FILE, EVALUATIONS_FILE, RESUME_FILE

# How the lines a run prints at an evaluation and at a checkpoint begin (with --verbose): the benchmark grid
# reports a run's progress when it sees one
EVALUATION_LINE = "Eval num_timesteps="
CHECKPOINT_LINE = "Saving model checkpoint to "


def save_model_atomic(model: BaseAlgorithm, path: str | Path) -> None:
    """``model.save(path)``, written to a temporary file first and moved into place (no half-written zips)."""
    buffer = io.BytesIO()
    model.save(buffer)
    atomic_write_bytes(path, buffer.getvalue())


class FiniteCheckCallback(BaseCallback):
    """Stops training with :class:`~sb3_skills.common.errors.NonFiniteError` at the first NaN or infinite
    observation or reward of the training env, before it reaches the replay buffer, and at the first
    non-finite ``train/`` value that the last update logged (so SB3's own SAC losses are checked too; SPiRL
    and SkiMo also check every loss term before its optimiser step)."""

    def _on_rollout_start(self) -> None:
        logged = self.model.logger.name_to_value
        check_finite(
            self.num_timesteps, **{key: value for key, value in logged.items() if key.startswith("train/")}
        )

    def _on_step(self) -> bool:
        new_obs = self.locals["new_obs"]
        observations = new_obs if isinstance(new_obs, dict) else {"": new_obs}
        for key, value in observations.items():
            check_finite(self.num_timesteps, **{f"an observation{key and ' ' + key}": value})
        check_finite(self.num_timesteps, **{"a reward": self.locals["rewards"]})
        return True


class TrainingStopped(KeyboardInterrupt):
    """Raised at the rollout boundary where a run asked to stop (:func:`stop_at_checkpoint_on_signal`) saved
    its checkpoint, or after the final checkpoint of a run that a stop left without an evaluation; its message
    says where, for ``--resume``."""


class EvaluationAbandoned(KeyboardInterrupt):
    """Raised by :func:`stop_at_checkpoint_on_signal` inside an evaluation, which then records nothing
    (:meth:`EnvStepEvalCallback.evaluate`); a KeyboardInterrupt, so that no ``except Exception`` swallows
    it."""


class EnvStepCheckpointCallback(BaseCallback):
    """Saves a checkpoint at the first rollout boundary after every ``save_freq`` env steps, and at the end of
    training, holding everything ``train.py --resume`` needs (zoo naming):

    ``rl_model_<steps>_steps.zip`` (the model with its optimisers, KL coefficients and env-step and update
    counters), ``rl_model_replay_buffer_<steps>_steps.pkl`` (SB3's ``save_replay_buffer``; only the newest is
    kept) and, last, :data:`RESUME_FILE`, which names the two and records how many lines each ``*.csv`` log
    of ``save_path`` had. Every file is written atomically and the older buffer is deleted only after
    ``resume.yml`` names the newer one, so a kill at any moment leaves a whole checkpoint to resume from.

    Once ``stop_requested`` is set (by :func:`stop_at_checkpoint_on_signal`), the next rollout boundary saves
    a checkpoint and raises :class:`TrainingStopped`.
    """

    def __init__(
        self, save_freq: int, save_path: str | Path, name_prefix: str = "rl_model", verbose: int = 0
    ):
        super().__init__(verbose)
        self.save_freq = save_freq
        self.save_path = Path(save_path)
        self.name_prefix = name_prefix
        self.stop_requested = False

    def _on_training_start(self) -> None:
        self._next_save = (self.model.num_timesteps // self.save_freq + 1) * self.save_freq
        self._saved_at = self.model.num_timesteps  # a resumed run starts at its checkpoint

    # Between rollouts, not in _on_step: there the newest transition is not yet in the replay buffer, and the
    # updates of the rollout are still to come, so a run resumed from there would lose both.
    def _on_rollout_start(self) -> None:
        stopping = self.stop_requested  # read once: a signal may set it at any bytecode
        # the file test only when stopping: this runs at every env step of a run that trains at each
        unsaved = stopping and (
            self.num_timesteps > self._saved_at or not (self.save_path / RESUME_FILE).is_file()
        )
        if self.num_timesteps >= self._next_save or unsaved:
            self.save()
            self._next_save = (self.num_timesteps // self.save_freq + 1) * self.save_freq
        if stopping:
            raise TrainingStopped(
                f"stopped after the checkpoint of {self._saved_at} env steps in {self.save_path}; "
                f"`--resume {self.save_path}` continues the run"
            )

    def _on_step(self) -> bool:
        return True

    # Always, not only on a multiple of save_freq: the last checkpoint is then the final model, which is what
    # lets `train.py --resume RUN -n N` extend a finished run without losing a step
    def _on_training_end(self) -> None:
        if self.num_timesteps > self._saved_at:
            self.save()

    def save(self) -> None:
        steps = self._saved_at = self.num_timesteps
        model_path = self.save_path / f"{self.name_prefix}_{steps}_steps.zip"
        state: dict[str, Any] = {"env_steps": steps, "model": model_path.name, "replay_buffer": None}
        if isinstance(self.model, OffPolicyAlgorithm) and self.model.replay_buffer is not None:
            buffer_path = self.save_path / f"{self.name_prefix}_replay_buffer_{steps}_steps.pkl"
            data = io.BytesIO()
            self.model.save_replay_buffer(data)
            atomic_write_bytes(buffer_path, data.getvalue())
            state["replay_buffer"] = buffer_path.name
        save_model_atomic(self.model, model_path)
        state["csv_lines"] = {}
        for log in sorted(self.save_path.glob("*.csv")):
            with open(log, "rb") as f:
                state["csv_lines"][log.name] = sum(1 for _ in f)
        atomic_write_bytes(self.save_path / RESUME_FILE, yaml.safe_dump(state, sort_keys=False).encode())
        for old in self.save_path.glob(f"{self.name_prefix}_replay_buffer_*_steps.pkl"):
            if old.name != state["replay_buffer"]:
                old.unlink()
        if self.verbose:
            print(f"{CHECKPOINT_LINE}{model_path}")


class EnvStepEvalCallback(BaseCallback):
    """Evaluates the policy every ``eval_freq`` env steps, and at the end of training when at least half a
    period has passed since the last evaluation; a resumed run (:meth:`continue_from`) first makes the
    evaluation that a stop left out (:meth:`evaluate`).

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
        self.evaluating = False
        self.stop_requested = False  # set by stop_at_checkpoint_on_signal
        self.left_to_the_resumed_run = False  # an evaluation a stop skipped or abandoned
        self._resumed = False

    def continue_from(self, env_steps: int) -> None:
        """Takes up the evaluations in ``log_path/evaluations.npz`` up to ``env_steps`` (a resumed run)."""
        assert self.log_path is not None
        self._resumed = True
        path = self.log_path / EVALUATIONS_FILE
        if not path.is_file():
            return
        with np.load(path) as data:
            keep = data["timesteps"] <= env_steps
            self.timesteps = data["timesteps"][keep].tolist()
            self.results = data["results"][keep].tolist()
            self.ep_lengths = data["ep_lengths"][keep].tolist()
            self.successes = data["successes"][keep].tolist()
        self.best_mean_reward = max((float(np.mean(r)) for r in self.results), default=-np.inf)

    def _on_training_start(self) -> None:
        # a resumed run's evaluations (continue_from) go back to its start
        self._start = 0 if self._resumed else self.model.num_timesteps
        self._next_eval = (self.model.num_timesteps // self.eval_freq + 1) * self.eval_freq
        # a run resumed from the checkpoint that a stop took after abandoning (or skipping) the evaluation at
        # the last multiple of eval_freq makes it now, on the model of that checkpoint
        due = self._next_eval - self.eval_freq
        if self._resumed and due > 0 and (not self.timesteps or self.timesteps[-1] < due):
            self.evaluate()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self.evaluate()
            self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq
        return True

    def _on_training_end(self) -> None:
        # The end adds an evaluation once half a period has passed since the last one, so evaluating costs at
        # most twice its periodic rate: a short trial (-n 3000 against the default 20k) is not dominated by an
        # evaluation that can take minutes (episodes of up to 2000 planned env steps). A run resumed at its
        # end (learn(0), no calls) makes it here if a stop left it out.
        last = self.timesteps[-1] if self.timesteps else self._start
        if self.num_timesteps - last >= self.eval_freq / 2:
            self.evaluate()
        elif self.n_calls > 0 and not self.timesteps and self.verbose:
            print(
                f"No evaluation: the run's {self.num_timesteps - self._start} env steps are fewer than half "
                f"of --eval-freq {self.eval_freq}; evaluate the model with scripts/evaluate.py."
            )

    def evaluate(self) -> None:
        """One evaluation: logs, appends to evaluations.npz, and keeps the best model.

        A stop does not wait for an evaluation, which for a planner can take half an hour: with a stop
        requested before or during it, it records nothing and sets ``left_to_the_resumed_run``. The run goes
        on to its checkpoint at the next rollout boundary, or at the end of training, and stops there; the
        resumed run makes the evaluation as it starts (``_on_training_start``, or ``_on_training_end`` of a
        run resumed at its end)."""
        episode_successes: list[bool] = []

        def record_success(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
            if locals_["done"]:
                episode_successes.append(bool(locals_["info"].get("is_success", False)))

        # Once `evaluating` is True a stop raises EvaluationAbandoned (before, it only sets stop_requested);
        # the outer try also catches one handled in the finally clause, before `evaluating` is False again.
        try:
            try:
                self.evaluating = True
                if self.stop_requested:
                    raise EvaluationAbandoned
                rewards, lengths = evaluate_policy(
                    self.model,
                    self.eval_env,
                    n_eval_episodes=self.n_eval_episodes,
                    deterministic=self.deterministic,
                    return_episode_rewards=True,
                    callback=record_success,
                    warn=False,
                )
            finally:
                self.evaluating = False
        except EvaluationAbandoned:
            self.left_to_the_resumed_run = True
            return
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
            atomic_write_bytes(self.log_path / EVALUATIONS_FILE, buffer.getvalue())
        if self.verbose:
            print(
                f"{EVALUATION_LINE}{self.num_timesteps}, episode_reward={mean_reward:.2f} "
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
                save_model_atomic(self.model, self.best_model_save_path / BEST_MODEL_FILE)


STOPPING_MESSAGE = b"Stopping at the next rollout boundary, after a checkpoint (Ctrl-C again: at once).\n"
ABANDONING_MESSAGE = (
    b"Stopping: the evaluation in progress is abandoned (the resumed run makes it), then at the next rollout "
    b"boundary, after a checkpoint (Ctrl-C again: at once).\n"
)


@contextlib.contextmanager
def stop_at_checkpoint_on_signal(
    checkpoint: EnvStepCheckpointCallback, evaluation: EnvStepEvalCallback | None = None
) -> Iterator[None]:
    """While in it, the first SIGINT (Ctrl-C) or SIGTERM has the run save a checkpoint at its next rollout
    boundary and stop there (:class:`TrainingStopped`), so a stop loses no env steps. The wait is one rollout
    and its updates: up to about a minute (TD-MPC plans each of its 500 env steps), and a few minutes once,
    for SkiMo's catch-up round after its warm-up.

    An evaluation in progress is abandoned first (:class:`EvaluationAbandoned`), and one due later in the
    rollout is skipped: the resumed run makes the one at the last multiple of ``eval_freq`` before its
    checkpoint (:meth:`EnvStepEvalCallback.evaluate`; an earlier one is lost only if ``eval_freq`` is shorter
    than a rollout). So a stop in the last rollout lets the run finish, unless it left out an evaluation: then
    the run stops after its final checkpoint (TrainingStopped as the context exits). At a second SIGINT the
    run stops at once (KeyboardInterrupt) and keeps its last checkpoint. A second SIGTERM changes nothing, as
    an interrupted grid sends two (the cancel of its task and its own). Outside the main thread it does
    nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def request_stop(signum: int, _frame: object) -> None:
        repeated_ctrl_c = checkpoint.stop_requested and signum == signal.SIGINT
        if repeated_ctrl_c:
            raise KeyboardInterrupt
        if checkpoint.stop_requested:
            return
        checkpoint.stop_requested = True
        evaluating = evaluation is not None and evaluation.evaluating
        if evaluation is not None:
            evaluation.stop_requested = True
        # to the file descriptor: print() would fail if the signal came in the middle of another print
        with contextlib.suppress(OSError):
            os.write(2, ABANDONING_MESSAGE if evaluating else STOPPING_MESSAGE)
        if evaluating:
            raise EvaluationAbandoned

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if evaluation is not None and evaluation.left_to_the_resumed_run:  # a stop in the last rollout
        raise TrainingStopped(
            f"stopped after the checkpoint of {checkpoint._saved_at} env steps in {checkpoint.save_path}, "
            f"before its evaluation; `--resume {checkpoint.save_path}` makes it"
        )
