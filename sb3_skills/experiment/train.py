"""scripts/train.py: one training run, new, resumed or extended, in its run folder
(:mod:`sb3_skills.experiment.run_folder`).

A thin front end on SB3 pieces, with rl-baselines3-zoo's flags, config files and run-folder layout, and
with the low-level env step as the unit of ``-n``, ``--eval-freq``, ``--save-freq``, the progress bar and
every logged x-axis.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger, make_output_format
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv

from sb3_skills.common.env_steps import EnvStepProgressBar
from sb3_skills.common.errors import NonFiniteError, UserError
from sb3_skills.common.files import AtomicCSVOutputFormat, atomic_write_bytes
from sb3_skills.experiment.algos import ALGOS, AlgoSpec, get_algo, merge_hyperparams
from sb3_skills.experiment.callbacks import (
    EnvStepCheckpointCallback,
    EnvStepEvalCallback,
    FiniteCheckCallback,
    TrainingStopped,
    save_model_atomic,
    stop_at_checkpoint_on_signal,
)
from sb3_skills.experiment.cli import add_num_threads_argument, configure_torch, run_main
from sb3_skills.experiment.envs import add_env_arguments, check_env_id, load_algo_skills, make_env
from sb3_skills.experiment.hyperparams import algo_hyperparams, parse_params, prepare_hyperparameters
from sb3_skills.experiment.resume import check_run_folder, resumed_args
from sb3_skills.experiment.run_folder import (
    ARGS_FILE,
    COMMAND_FILE,
    CONFIG_FILE,
    final_model_path,
    first_missing,
    lock_run_folder,
    new_run_folder,
    read_resume_state,
    run_folder_holder,
    truncate_lines,
    weights_sha256,
    write_yaml,
)
from sb3_skills.skills.checkpoint import resolve_device
from sb3_skills.skills.model import SkillModel


def load_model(spec: AlgoSpec, path: Path, **kwargs: Any) -> BaseAlgorithm:
    """``spec.algo_class.load(path, **kwargs)``; a file that is no such model is a one-sentence error."""
    try:
        return spec.algo_class.load(path, **kwargs)
    except UserError:
        raise
    except Exception as err:  # zipfile, pickle, torch and KeyError of a foreign or damaged zip
        reason = " ".join(str(err).split()) or type(err).__name__
        raise UserError(f"{path} is not a readable {spec.name} model ({reason}).") from None


def end_interrupted_episodes(buffer: ReplayBuffer) -> None:
    """Marks the newest transition of each env that did not end its episode as truncated (time-limit like).

    A resumed run starts new episodes, so no sequence or bootstrap may join the old and the new one.
    """
    if buffer.size() == 0:
        return
    last = (buffer.pos - 1) % buffer.buffer_size
    cut = buffer.dones[last] == 0
    buffer.dones[last, cut] = 1
    buffer.timeouts[last, cut] = 1


def train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Trains an algorithm on the maze task (rl-baselines3-zoo flags; every count is in env "
        "steps).",
    )
    parser.add_argument(
        "--algo", default="skimo", help=f"algorithm: {', '.join(sorted(ALGOS))} (default: skimo)"
    )
    add_env_arguments(parser)
    parser.add_argument(
        "-n",
        "--n-timesteps",
        type=int,
        default=None,
        help="low-level env steps to train for (default: the config's n_timesteps)",
    )
    parser.add_argument(
        "--seed", type=int, default=None, help="seed of env, networks and sampling (default: random)"
    )
    parser.add_argument("-f", "--log-folder", default="logs", help="where run folders go (default: logs)")
    parser.add_argument(
        "--eval-freq",
        type=int,
        default=20_000,
        help="evaluate every this many env steps, and at the end once half a period has passed since the "
        "last "
        "evaluation; <= 0 disables (default: 20000)",
    )
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=5,
        help="episodes per evaluation (default: 5). An episode runs until the goal or the env's time limit "
        "(2000 env steps on the maze), acting deterministically: SkiMo plans once per skill (about 200 "
        "decisions an episode at most), TD-MPC at every env step, so one evaluation of a planner can take "
        "minutes",
    )
    parser.add_argument(
        "--save-freq",
        type=int,
        default=-1,
        help="save a checkpoint every this many env steps, and at a Ctrl-C or SIGTERM, at the next rollout "
        "boundary before the run stops; <= 0 disables (default: -1)",
    )
    parser.add_argument(
        "-i", "--trained-agent", default=None, help="model zip to start from, in a new run folder (zoo)"
    )
    parser.add_argument(
        "--resume",
        default=None,
        metavar="RUN_FOLDER",
        help="continue a killed run from its last --save-freq checkpoint, with its own flags and counters; "
        "with -n N, extend it (a finished one too) to N env steps",
    )
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (default: auto)")
    parser.add_argument(
        "-params",
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="KEY:VALUE",
        help="hyperparameters overriding the config, e.g. -params batch_size:256 gamma:0.98",
    )
    parser.add_argument(
        "-conf",
        "--conf-file",
        default=None,
        help="YAML hyperparameter file (default: sb3_skills/configs/ALGO.yml)",
    )
    parser.add_argument("-P", "--progress", action="store_true", help="show a progress bar in env steps")
    parser.add_argument(
        "--skills",
        default=None,
        help="skill checkpoint for skill algorithms (default: the shipped one of the algorithm)",
    )
    add_num_threads_argument(parser)
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: logs (default: 1)")
    return parser


def build_model(
    spec: AlgoSpec,
    policy: str,
    env: VecEnv,
    skills: SkillModel | None,
    seed: int,
    device: str,
    verbose: int,
    kwargs: dict[str, Any],
) -> BaseAlgorithm:
    """A new model; an error of the algorithm about a hyperparameter becomes one sentence."""
    if spec.takes_skills:
        kwargs = {**kwargs, "skills": skills}
    try:
        return spec.algo_class(policy, env, seed=seed, device=device, verbose=verbose, **kwargs)
    except UserError:
        raise
    except (TypeError, ValueError, AssertionError, KeyError) as err:
        raise UserError(
            f"{spec.name} rejects these hyperparameters ({' '.join(str(err).split())})."
        ) from None


def run_hyperparams(spec: AlgoSpec, args: argparse.Namespace) -> dict[str, Any]:
    """A run's hyperparameters: its config file (``-conf`` or the algorithm's own) with the registry's kwargs
    and then ``-params`` merged over it, dicts such as ``planner_kwargs`` key by key, and ``n_timesteps`` from
    ``-n`` or the file."""
    conf_path = Path(args.conf_file) if args.conf_file else spec.config_path()
    hyperparams = algo_hyperparams(spec, args.env, conf_path)
    hyperparams = merge_hyperparams(hyperparams, parse_params(args.hyperparams))
    n_timesteps = args.n_timesteps if args.n_timesteps is not None else hyperparams.get("n_timesteps")
    if n_timesteps is None:
        raise UserError(f"Give -n/--n-timesteps, or n_timesteps in {conf_path}.")
    if not isinstance(n_timesteps, (int, float)) or isinstance(n_timesteps, bool) or n_timesteps <= 0:
        raise UserError(f"-n/--n-timesteps must be a positive number of env steps, got {n_timesteps!r}.")
    hyperparams["n_timesteps"] = int(n_timesteps)
    n_envs = hyperparams.get("n_envs", 1)
    if not isinstance(n_envs, int) or isinstance(n_envs, bool) or n_envs < 1:
        raise UserError(f"n_envs must be a positive integer, got {n_envs!r}.")
    return hyperparams


def train(args: argparse.Namespace) -> Path:
    """Runs one training as scripts/train.py describes and returns its run folder.

    ``--resume RUN_FOLDER`` continues that run from its last checkpoint (:class:`EnvStepCheckpointCallback`):
    the model with its optimisers and counters, the replay buffer (whose interrupted episodes end there), the
    run's flags and config; the CSV logs are cut back to the checkpoint and continued, the evaluations too,
    and the env starts new episodes, seeded with the seed plus the checkpoint's env steps.

    The run folder is locked (:func:`~sb3_skills.experiment.run_folder.lock_run_folder`) for the whole run.
    """
    with contextlib.ExitStack() as run_lock:
        return _train(args, run_lock)


def _train(args: argparse.Namespace, run_lock: contextlib.ExitStack) -> Path:
    state = None
    if args.resume is not None:
        # before resumed_args, which rewrites config.yml and args.yml to extend a run
        run_lock.enter_context(lock_run_folder(check_run_folder(Path(args.resume))))
        args, state = resumed_args(args, vars(train_parser().parse_args([])))
    spec = get_algo(args.algo)
    check_env_id(args.env, args.gym_packages)
    device = str(resolve_device(args.device))
    configure_torch(args.num_threads)
    if args.eval_freq > 0 and args.eval_episodes < 1:
        raise UserError(f"--eval-episodes must be at least 1, got {args.eval_episodes}.")

    hyperparams = run_hyperparams(spec, args)
    n_timesteps = hyperparams["n_timesteps"]
    policy, kwargs = prepare_hyperparameters(spec, hyperparams)
    seed = args.seed if args.seed is not None else int(np.random.randint(2**31 - 1))
    env_seed = seed if state is None else seed + state["env_steps"]
    set_random_seed(env_seed)

    model: BaseAlgorithm | None = None
    if state is not None:
        run_dir = Path(args.resume)
        model = load_model(spec, run_dir / state["model"], device=device)
        model.set_random_seed(env_seed)
    elif args.trained_agent is not None:
        agent = Path(args.trained_agent)
        if agent.suffix != ".zip" or not agent.is_file():
            raise UserError(f"The trained agent {agent} is not an existing .zip model file.")
        holder = run_folder_holder(agent.parent)
        if holder is not None:
            raise UserError(
                f"The trained agent {agent} is in the run folder {agent.parent}, which {holder} is writing; "
                "wait for that run to end."
            )
        if spec.takes_skills and args.skills is not None:
            raise UserError(
                f"A {spec.name} model carries its own skill model, so --skills cannot replace it."
            )
        # as the zoo: the config's hyperparameters replace the saved ones, except the policy's
        load_kwargs = {k: v for k, v in kwargs.items() if k != "policy_kwargs"}
        model = load_model(spec, agent, device=device, seed=seed, **load_kwargs)
    if spec.takes_skills and model is not None:
        skills = model.skills  # type: ignore[attr-defined]
    else:
        skills = load_algo_skills(spec, args.skills)

    made = None
    if state is None:
        made = first_missing(Path(args.log_folder) / spec.name)
        try:
            run_dir = new_run_folder(args.log_folder, spec.name, args.env)
        except OSError as err:
            raise UserError(f"The log folder {args.log_folder} cannot be written ({err.strerror}).") from None
    try:
        if state is None:
            run_lock.enter_context(lock_run_folder(run_dir))
        model, callbacks = _prepare_run(
            args, spec, model, policy, kwargs, hyperparams, skills, seed, env_seed, device, run_dir, state
        )
    except BaseException:
        if state is None:
            shutil.rmtree(made or run_dir)  # a half-made run folder, and the folders made for it
        raise
    remaining = n_timesteps if state is None else n_timesteps - model.num_timesteps
    try:
        # a run resumed at its end learns for 0 env steps, to make an evaluation that a stop left out
        if remaining > 0 or state is not None:
            with _stop_on_signal(callbacks):
                model.learn(max(remaining, 0), callback=callbacks, reset_num_timesteps=state is None)
    except TrainingStopped:
        raise
    except KeyboardInterrupt:  # a second Ctrl-C
        raise KeyboardInterrupt(_what_is_kept(run_dir, "last checkpoint")) from None
    except NonFiniteError as err:
        kept = _what_is_kept(run_dir, "last good checkpoint")
        raise UserError(
            f"Training stopped: {err.what} became {err.value} at env step {err.env_step}; {kept}."
        ) from None
    final = final_model_path(run_dir, args.env)
    save_model_atomic(model, final)
    if args.verbose:
        print(f"Saved the final model to {final} after {model.num_timesteps} env steps")
    return run_dir


def _what_is_kept(run_dir: Path, checkpoint_name: str) -> str:
    """What a run stopped in the middle of its training leaves for ``--resume``, in words."""
    checkpoint = read_resume_state(run_dir)
    if checkpoint is None:
        return f"{run_dir} has no checkpoint (train with --save-freq to keep one)"
    return f"{run_dir} keeps its {checkpoint_name}, of {checkpoint['env_steps']} env steps, for --resume"


def _stop_on_signal(callbacks: list[BaseCallback]) -> contextlib.AbstractContextManager:
    """With checkpoints, SIGINT and SIGTERM stop the run at its next checkpoint; without, at once."""
    checkpoint = next((c for c in callbacks if isinstance(c, EnvStepCheckpointCallback)), None)
    if checkpoint is None:
        return contextlib.nullcontext()
    evaluation = next((c for c in callbacks if isinstance(c, EnvStepEvalCallback)), None)
    return stop_at_checkpoint_on_signal(checkpoint, evaluation)


def _prepare_run(
    args: argparse.Namespace,
    spec: AlgoSpec,
    model: BaseAlgorithm | None,
    policy: str,
    kwargs: dict[str, Any],
    hyperparams: dict[str, Any],
    skills: SkillModel | None,
    seed: int,
    env_seed: int,
    device: str,
    run_dir: Path,
    state: dict[str, Any] | None,
) -> tuple[BaseAlgorithm, list[BaseCallback]]:
    """The model on its env, its logger, the run folder's files and the callbacks of a new or resumed run."""
    n_envs = hyperparams.get("n_envs", 1)
    if state is not None:  # cut the logs back to the checkpoint, then continue them
        for name, n_lines in state.get("csv_lines", {}).items():
            if (run_dir / name).is_file():
                truncate_lines(run_dir / name, n_lines)
    env = make_env(spec, args.env, skills, n_envs, env_seed, monitor_dir=run_dir, append=state is not None)
    if model is None:
        model = build_model(spec, policy, env, skills, seed, device, args.verbose, kwargs)
    else:
        model.set_env(env)
    if state is not None and state.get("replay_buffer") is not None:
        assert isinstance(model, OffPolicyAlgorithm)
        model.load_replay_buffer(run_dir / state["replay_buffer"])
        assert model.replay_buffer is not None
        end_interrupted_episodes(model.replay_buffer)
    # as pretrain.py: a resumed run logs to its own CSV, after progress.csv cut back to the checkpoint
    csv_name = "progress.csv" if state is None else f"progress_from_{state['env_steps']}.csv"
    formats: list[KVWriter] = [AtomicCSVOutputFormat(str(run_dir / csv_name))]
    formats.append(make_output_format("tensorboard", str(run_dir)))
    if args.verbose:
        formats.append(make_output_format("stdout", str(run_dir)))
    model.set_logger(Logger(str(run_dir), formats))
    command = " ".join(getattr(sys, "orig_argv", sys.argv)) + "\n"
    if state is None:
        write_yaml(
            run_dir / CONFIG_FILE,
            {
                "algo": spec.name,
                "env": args.env,
                "seed": seed,
                "n_timesteps": hyperparams["n_timesteps"],
                "skills": None if skills is None else skills.checkpoint_path,
                # run records tell retrained skills of the same name apart by it
                "skills_sha256": None if skills is None else weights_sha256(skills),
                "trained_agent": args.trained_agent,
                "hyperparams": {k: v for k, v in sorted(hyperparams.items()) if k != "n_timesteps"},
            },
        )
        write_yaml(run_dir / ARGS_FILE, dict(sorted(vars(args).items())))
        atomic_write_bytes(run_dir / COMMAND_FILE, command.encode())
    else:
        earlier = (run_dir / COMMAND_FILE).read_bytes()
        atomic_write_bytes(run_dir / COMMAND_FILE, earlier + command.encode())
    if args.verbose:
        resumed = (
            "" if state is None else f", resumed at {model.num_timesteps} of {args.n_timesteps} env steps"
        )
        print(f"Log path: {run_dir}{resumed}")

    # SB3's own bar (progress_bar=True) advances per env.step, i.e. per skill; this one per env step
    callbacks: list[BaseCallback] = [FiniteCheckCallback()]
    if args.progress:
        callbacks.append(EnvStepProgressBar())
    if args.eval_freq > 0:
        eval_env = make_env(spec, args.env, skills, 1, seed + 1_000)
        evaluation = EnvStepEvalCallback(
            eval_env,
            args.eval_freq,
            args.eval_episodes,
            log_path=run_dir,
            best_model_save_path=run_dir,
            verbose=args.verbose,
        )
        if state is not None:
            evaluation.continue_from(state["env_steps"])
        callbacks.append(evaluation)
    if args.save_freq > 0:
        callbacks.append(EnvStepCheckpointCallback(args.save_freq, run_dir, verbose=args.verbose))
    return model, callbacks


def main() -> None:
    """``python -m sb3_skills.experiment.train`` (or ``sb3-skills-train``): scripts/train.py, installed."""
    run_main(lambda: train(train_parser().parse_args()))


if __name__ == "__main__":
    main()
