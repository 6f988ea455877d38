"""The training and evaluation front end behind scripts/train.py and scripts/evaluate.py.

A thin front end on SB3 pieces, with rl-baselines3-zoo's flags, config files and run-folder layout, and
with the low-level env step as the unit of ``-n``, ``--eval-freq``, ``--save-freq``, the progress bar and
every logged x-axis. A run writes into ``LOG_FOLDER/ALGO/ENV_N/``:

- ``<ENV>.zip`` (final model), ``best_model.zip`` (best evaluation), and the ``--save-freq`` checkpoints
  that ``--resume`` continues from: ``rl_model_<steps>_steps.zip``, the newest
  ``rl_model_replay_buffer_<steps>_steps.pkl`` and ``resume.yml``; all written atomically;
- ``config.yml`` (algo, env, seed, n_timesteps, skills, the merged hyperparameters), ``args.yml`` (the
  flags), ``command.txt`` (the command line);
- ``0.monitor.csv`` (Monitor of the low-level env: episode lengths in env steps, ``is_success``);
- ``evaluations.npz``, ``progress.csv`` (``progress_from_<steps>.csv`` after a resume) and TensorBoard events.
"""

from __future__ import annotations

import argparse
import ast
import collections.abc
import hashlib
import inspect
import shutil
import sys
import types
import typing
from pathlib import Path
from typing import Any, Union

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
import torch as th
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import CSVOutputFormat, Logger, make_output_format
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv

from sb3_skills.common.callbacks import (
    RESUME_FILE,
    EnvStepCheckpointCallback,
    EnvStepEvalCallback,
    FiniteCheckCallback,
    save_model_atomic,
)
from sb3_skills.common.env_steps import EnvStepProgressBar
from sb3_skills.common.errors import NonFiniteError, UserError
from sb3_skills.common.files import atomic_write_bytes
from sb3_skills.common.registry import ALGOS, AlgoSpec, get_algo
from sb3_skills.envs.picture import draw_maze
from sb3_skills.envs.skill_env import SkillEnv
from sb3_skills.skills.checkpoint import load_skills, resolve_device
from sb3_skills.skills.model import SkillModel

DEFAULT_ENV = "sb3_skills/PointMaze40-v0"
# Config keys that are not constructor arguments (zoo semantics)
FRONT_END_KEYS = ("n_timesteps", "policy", "n_envs")
# Constructor arguments that flags or the front end set
RESERVED_KEYS = ("env", "skills", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")


# --- hyperparameters ---------------------------------------------------------------------------------


def eval_expression(text: str, what: str) -> Any:
    """Evaluates a zoo-style expression such as ``dict(net_arch=[64, 64], activation_fn=nn.ELU)``.

    Unlike the zoo's ``eval`` it runs no code: it accepts literals, ``dict(...)`` with keywords, and classes
    reached from ``nn``, ``th`` or ``torch`` (``nn.ReLU``, ``th.optim.AdamW``).
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError:
        raise UserError(f"{what} = {text!r} is not a Python expression.") from None

    def value(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, (ast.List, ast.Tuple)):
            items = [value(item) for item in node.elts]
            return items if isinstance(node, ast.List) else tuple(items)
        if isinstance(node, ast.Dict) and all(key is not None for key in node.keys):
            return {value(key): value(val) for key, val in zip(node.keys, node.values)}  # type: ignore[arg-type]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            return -value(node.operand)
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id == "dict"
            and not node.args
        ):
            return {kw.arg: value(kw.value) for kw in node.keywords if kw.arg is not None}
        if isinstance(node, ast.Attribute):
            parts: list[str] = []
            root: ast.AST = node
            while isinstance(root, ast.Attribute):
                parts.insert(0, root.attr)
                root = root.value
            namespaces = {"nn": th.nn, "th": th, "torch": th}
            if (
                isinstance(root, ast.Name)
                and root.id in namespaces
                and not any(p.startswith("_") for p in parts)
            ):
                obj: Any = namespaces[root.id]
                for part in parts:
                    obj = getattr(obj, part, None)
                if isinstance(obj, type):
                    return obj
        raise UserError(
            f"{what} may hold only literals, dict(...) and torch classes such as nn.ReLU, "
            f"not {ast.unparse(node)!r}."
        )

    return value(tree.body)


def parse_params(items: list[str]) -> dict[str, Any]:
    """``-params key:value ...`` as in the zoo; a value is a Python literal, else kept as a string."""
    params: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition(":")
        if not sep or not key:
            raise UserError(f"-params expects key:value pairs, got {item!r}.")
        try:
            params[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            params[key] = text
    return params


def read_config(path: Path, env_id: str) -> dict[str, Any]:
    """The hyperparameters of ``env_id`` in a zoo-style YAML file (top-level keys: env ids and ``default``)."""
    if not path.is_file():
        raise UserError(f"The config file {path} does not exist.")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise UserError(f"The config file {path} is not valid YAML ({' '.join(str(err).split())}).") from None
    if not isinstance(data, dict):
        raise UserError(f"The config file {path} must map env ids (or 'default') to hyperparameters.")
    entry = data[env_id] if env_id in data else data.get("default")
    if entry is None:
        raise UserError(f"The config file {path} has no entry for {env_id} and no 'default' entry.")
    if not isinstance(entry, dict):
        raise UserError(f"The entry for {env_id} in {path} must be a mapping of hyperparameters.")
    return dict(entry)


def _matches(value: Any, hint: Any) -> bool:
    """Whether ``value`` fits the type annotation ``hint`` (shallow: containers are not looked into)."""
    origin = typing.get_origin(hint)
    if hint is Any or isinstance(hint, typing.TypeVar):
        return True
    if origin in (Union, types.UnionType):
        return any(_matches(value, arg) for arg in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is type:
        return isinstance(value, type)
    if origin is collections.abc.Callable:
        return callable(value)
    if origin is not None and isinstance(origin, type):
        return isinstance(value, origin)
    return not isinstance(hint, type) or isinstance(value, hint)


def check_hyperparameters(spec: AlgoSpec, hyperparams: dict[str, Any]) -> None:
    """Raises a one-sentence :class:`UserError` for an unknown name or a value of the wrong type."""
    init = spec.algo_class.__init__
    signature = inspect.signature(init)
    known = sorted(name for name in signature.parameters if name not in ("self", "policy", *RESERVED_KEYS))
    hints = {}
    for name, parameter in signature.parameters.items():
        if parameter.annotation is inspect.Parameter.empty:
            continue
        # one by one: an unresolvable annotation (a string under postponed evaluation) skips only its check
        try:
            hints[name] = (
                eval(parameter.annotation, init.__globals__)  # the algorithm's own source
                if isinstance(parameter.annotation, str)
                else parameter.annotation
            )
        except (NameError, AttributeError, TypeError, SyntaxError):
            continue
    for name, value in hyperparams.items():
        if name in FRONT_END_KEYS:
            continue
        if name in RESERVED_KEYS:
            raise UserError(f"{name!r} is set by the front end (see --help), not as a hyperparameter.")
        if name not in signature.parameters or name in ("self", "policy"):
            choices = ", ".join([*known, *FRONT_END_KEYS])
            raise UserError(f"Unknown hyperparameter {name!r} for {spec.name}; it takes {choices}.")
        if name in hints and not _matches(value, hints[name]):
            hint = hints[name]
            expected = hint.__name__ if isinstance(hint, type) else str(hint).replace("collections.abc.", "")
            raise UserError(
                f"Hyperparameter {name} = {value!r} of {spec.name} has the wrong type; expected {expected}."
            )


def prepare_hyperparameters(spec: AlgoSpec, hyperparams: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Splits checked hyperparameters into the policy and the constructor keywords, evaluating
    ``policy_kwargs`` strings and turning ``train_freq`` lists (YAML has no tuples) into tuples."""
    kwargs = {key: value for key, value in hyperparams.items() if key not in FRONT_END_KEYS}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval_expression(kwargs["policy_kwargs"], "policy_kwargs")
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    check_hyperparameters(spec, kwargs)
    policy = hyperparams.get("policy", "MlpPolicy")
    if not isinstance(policy, str):
        raise UserError(f"The policy must be a name such as MlpPolicy, got {policy!r}.")
    return policy, kwargs


# --- envs, skills, run folders ------------------------------------------------------------------------


def check_env_id(env_id: str) -> None:
    if env_id not in gym.registry:
        raise UserError(f"Unknown env id {env_id!r}; the maze task is {DEFAULT_ENV}.")


def make_env(
    spec: AlgoSpec,
    env_id: str,
    skills: SkillModel | None,
    n_envs: int,
    seed: int,
    monitor_dir: Path | None = None,
    append: bool = False,
) -> VecEnv:
    """A DummyVecEnv of ``env_id``, each wrapped in a Monitor, and in a SkillEnv for skill algorithms.

    The Monitor wraps the low-level env, so its episode lengths (CSV, ``rollout/ep_len_mean``, evaluation)
    are in env steps; it also records ``is_success``. ``append`` continues existing Monitor CSVs.
    """
    return make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=seed,
        monitor_dir=None if monitor_dir is None else str(monitor_dir),
        monitor_kwargs={"info_keywords": ("is_success",), "override_existing": not append},
        wrapper_class=SkillEnv if spec.uses_skill_env else None,  # type: ignore[arg-type]
        wrapper_kwargs={"skills": skills} if spec.uses_skill_env else None,
    )


def load_algo_skills(spec: AlgoSpec, path: str | Path | None) -> SkillModel | None:
    """The skill model of a skill algorithm: ``path``, or the algorithm's shipped checkpoint; None otherwise."""
    if not spec.uses_skill_env:
        if path is not None:
            raise UserError(f"{spec.name} trains on the raw env and uses no skills; drop --skills.")
        return None
    if path is None:
        if spec.checkpoint is None:
            return load_skills(None, method=spec.skill_method)  # type: ignore[arg-type]
        path = spec.default_skills_path()
    return load_skills(path)


def env_name(env_id: str) -> str:
    """The zoo's file-name form of an env id: ``sb3_skills/PointMaze40-v0`` -> ``sb3_skills-PointMaze40-v0``."""
    return env_id.replace("/", "-")


def new_run_folder(log_folder: str | Path, algo: str, env_id: str) -> Path:
    """Creates ``log_folder/algo/ENV_N`` with N one more than the largest existing run number (as the zoo)."""
    base = Path(log_folder) / algo
    base.mkdir(parents=True, exist_ok=True)
    prefix = f"{env_name(env_id)}_"
    numbers = [int(p.name[len(prefix) :]) for p in base.glob(f"{prefix}*") if p.name[len(prefix) :].isdigit()]
    run_id = max(numbers, default=0) + 1
    while True:
        try:
            (base / f"{prefix}{run_id}").mkdir()
            return base / f"{prefix}{run_id}"
        except FileExistsError:
            run_id += 1


def _first_missing(path: Path) -> Path | None:
    """The outermost folder of ``path`` that does not exist yet (None: it all exists)."""
    missing = None
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing = folder
    return missing


def load_model(spec: AlgoSpec, path: Path, **kwargs: Any) -> BaseAlgorithm:
    """``spec.algo_class.load(path, **kwargs)``; a file that is no such model is a one-sentence error."""
    try:
        return spec.algo_class.load(path, **kwargs)
    except UserError:
        raise
    except Exception as err:  # zipfile, pickle, torch and KeyError of a foreign or damaged zip
        reason = " ".join(str(err).split()) or type(err).__name__
        raise UserError(f"{path} is not a readable {spec.name} model ({reason}).") from None


def truncate_lines(path: Path, n_lines: int) -> None:
    """Keeps the first ``n_lines`` lines of a text file (atomically)."""
    with open(path, "rb") as f:
        lines = f.readlines()[:n_lines]
    atomic_write_bytes(path, b"".join(lines))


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


def _plain(value: Any) -> Any:
    """A YAML-safe copy: tuples become lists, classes their dotted names."""
    if isinstance(value, dict):
        return {str(key): _plain(val) for key, val in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return value


def write_yaml(path: Path, data: dict[str, Any]) -> None:
    atomic_write_bytes(path, yaml.safe_dump(_plain(data), sort_keys=False).encode())


# --- training -----------------------------------------------------------------------------------------


def train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Trains an algorithm on the maze task (rl-baselines3-zoo flags; every count is in env steps).",
    )
    parser.add_argument(
        "--algo", default="skimo", help=f"algorithm: {', '.join(sorted(ALGOS))} (default: skimo)"
    )
    parser.add_argument("--env", default=DEFAULT_ENV, help=f"Gymnasium env id (default: {DEFAULT_ENV})")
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
        help="evaluate every this many env steps, and at the end; <= 0 disables (default: 20000)",
    )
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation (default: 5)")
    parser.add_argument(
        "--save-freq",
        type=int,
        default=-1,
        help="save a checkpoint every this many env steps; <= 0 disables (default: -1)",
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
        "-conf", "--conf-file", default=None, help="YAML hyperparameter file (default: zoo_configs/ALGO.yml)"
    )
    parser.add_argument("-P", "--progress", action="store_true", help="show a progress bar in env steps")
    parser.add_argument(
        "--skills",
        default=None,
        help="skill checkpoint for skill algorithms (default: the shipped one of the algorithm)",
    )
    parser.add_argument(
        "--num-threads",
        type=int,
        default=1,
        help="PyTorch CPU threads; <= 0 keeps torch's default (default: 1, the fastest for these small "
        "networks on a busy 2-core machine)",
    )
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


# Flags that a resumed run takes from its command line; every other one comes from the run's args.yml
RUNTIME_FLAGS = ("device", "num_threads", "progress", "verbose")


def resumed_args(args: argparse.Namespace) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The saved flags of the run ``args.resume``, with this command's runtime flags, and its resume state.

    ``-n N`` beyond the run's budget extends it (a finished run too, from its final checkpoint): the run's
    config.yml and args.yml then say N, and a finished run's final model is removed, to be written at N.
    """
    run_dir = Path(args.resume)
    if not (run_dir / "config.yml").is_file() or not (run_dir / "args.yml").is_file():
        raise UserError(f"{run_dir} is not a run folder (it has no config.yml and args.yml).")
    defaults = vars(train_parser().parse_args([]))
    own = [k for k in vars(args) if k not in (*RUNTIME_FLAGS, "resume", "n_timesteps")]
    given = sorted(k for k in own if getattr(args, k) != defaults[k])
    if given:
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise UserError(f"--resume continues a run with its own flags, so drop {flags}.")
    resume_file = run_dir / RESUME_FILE
    try:
        config = yaml.safe_load((run_dir / "config.yml").read_text())
        saved = yaml.safe_load((run_dir / "args.yml").read_text())
        state = yaml.safe_load(resume_file.read_text()) if resume_file.is_file() else None
        final = run_dir / f"{env_name(config['env'])}.zip"
        budget = int(config.get("n_timesteps") or saved["n_timesteps"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as err:
        reason = " ".join(str(err).split())
        raise UserError(
            f"The run folder {run_dir} has an unreadable config.yml, args.yml or {RESUME_FILE} ({reason})."
        ) from None
    extend_to = args.n_timesteps
    if extend_to is not None and extend_to < budget:
        raise UserError(
            f"-n {extend_to} is below the budget of the run {run_dir} ({budget} env steps); with --resume, "
            f"-n can only extend a run."
        )
    extending = extend_to is not None and extend_to > budget
    if final.is_file() and not extending:
        raise UserError(
            f"The run {run_dir} has finished (it has {final.name}); extend it with --resume {run_dir} -n N "
            f"(N > {budget}), or start a new one with -i {final}."
        )
    if state is None and final.is_file():
        raise UserError(
            f"The run {run_dir} cannot be extended: it ran without --save-freq, so it has no final "
            f"checkpoint; start a new run with -i {final}."
        )
    if state is None:
        raise UserError(
            f"The run {run_dir} has no checkpoint to resume from (it ran without --save-freq, or was killed "
            f"before its first one)."
        )
    for key in ("model", "replay_buffer"):
        if state.get(key) is not None and not (run_dir / state[key]).is_file():
            raise UserError(f"The checkpoint file {run_dir / state[key]} named by {resume_file} is missing.")
    if final.is_file() and state["env_steps"] < budget:
        raise UserError(
            f"The run {run_dir} cannot be extended: its last checkpoint, of {state['env_steps']} env steps, "
            f"is before its end at {budget}, so the steps between would be lost; start a new run with "
            f"-i {final}."
        )
    if extending:
        # in this order, so that a kill in between leaves a run that resumes to the old or the new budget;
        # config.yml's budget is the run's, and args.yml follows it on the next resume if a kill came between
        final.unlink(missing_ok=True)
        write_yaml(run_dir / "config.yml", {**config, "n_timesteps": extend_to})
        budget = extend_to
    if saved.get("n_timesteps") != budget:
        write_yaml(run_dir / "args.yml", {**saved, "n_timesteps": budget})
    flags = {**defaults, **saved, **{k: getattr(args, k) for k in RUNTIME_FLAGS}}
    flags.update(resume=str(run_dir), seed=config["seed"], n_timesteps=budget)
    return argparse.Namespace(**flags), state


def train(args: argparse.Namespace) -> Path:
    """Runs one training as scripts/train.py describes and returns its run folder.

    ``--resume RUN_FOLDER`` continues that run from its last checkpoint (:class:`EnvStepCheckpointCallback`):
    the model with its optimisers and counters, the replay buffer (whose interrupted episodes end there), the
    run's flags and config; the CSV logs are cut back to the checkpoint and continued, the evaluations too,
    and the env starts new episodes, seeded with the seed plus the checkpoint's env steps.
    """
    state = None
    if args.resume is not None:
        args, state = resumed_args(args)
    spec = get_algo(args.algo)
    check_env_id(args.env)
    device = str(resolve_device(args.device))
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    if args.eval_freq > 0 and args.eval_episodes < 1:
        raise UserError(f"--eval-episodes must be at least 1, got {args.eval_episodes}.")

    conf_path = Path(args.conf_file) if args.conf_file else spec.config_path()
    hyperparams = {**read_config(conf_path, args.env), **spec.kwargs, **parse_params(args.hyperparams)}
    n_timesteps = args.n_timesteps if args.n_timesteps is not None else hyperparams.get("n_timesteps")
    if n_timesteps is None:
        raise UserError(f"Give -n/--n-timesteps, or n_timesteps in {conf_path}.")
    if not isinstance(n_timesteps, (int, float)) or isinstance(n_timesteps, bool) or n_timesteps <= 0:
        raise UserError(f"-n/--n-timesteps must be a positive number of env steps, got {n_timesteps!r}.")
    hyperparams["n_timesteps"] = n_timesteps = int(n_timesteps)
    n_envs = hyperparams.get("n_envs", 1)
    if not isinstance(n_envs, int) or isinstance(n_envs, bool) or n_envs < 1:
        raise UserError(f"n_envs must be a positive integer, got {n_envs!r}.")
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
        made = _first_missing(Path(args.log_folder) / spec.name)
        try:
            run_dir = new_run_folder(args.log_folder, spec.name, args.env)
        except OSError as err:
            raise UserError(f"The log folder {args.log_folder} cannot be written ({err.strerror}).") from None
    try:
        model, callbacks = _prepare_run(
            args, spec, model, policy, kwargs, hyperparams, skills, seed, env_seed, device, run_dir, state
        )
    except BaseException:
        if state is None:
            shutil.rmtree(made or run_dir)  # a half-made run folder, and the folders made for it
        raise
    remaining = n_timesteps if state is None else n_timesteps - model.num_timesteps
    try:
        if remaining > 0:
            model.learn(remaining, callback=callbacks, reset_num_timesteps=state is None)
    except NonFiniteError as err:
        if (run_dir / RESUME_FILE).is_file():
            steps = yaml.safe_load((run_dir / RESUME_FILE).read_text())["env_steps"]
            kept = f"{run_dir} keeps its last good checkpoint, of {steps} env steps, for --resume"
        else:
            kept = f"{run_dir} has no checkpoint (train with --save-freq to keep one)"
        raise UserError(
            f"Training stopped: {err.what} became {err.value} at env step {err.env_step}; {kept}."
        ) from None
    final = run_dir / f"{env_name(args.env)}.zip"
    save_model_atomic(model, final)
    if args.verbose:
        print(f"Saved the final model to {final} after {model.num_timesteps} env steps")
    return run_dir


def weights_sha256(module: th.nn.Module) -> str:
    """The SHA-256 of a module's parameters and buffers (names and bytes): the same weights, wherever they
    were loaded from (a skill file, or the model zip that carries them), give the same digest."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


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
    formats = [CSVOutputFormat(str(run_dir / csv_name)), make_output_format("tensorboard", str(run_dir))]
    if args.verbose:
        formats.append(make_output_format("stdout", str(run_dir)))
    model.set_logger(Logger(str(run_dir), formats))
    command = " ".join(getattr(sys, "orig_argv", sys.argv)) + "\n"
    if state is None:
        write_yaml(
            run_dir / "config.yml",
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
        write_yaml(run_dir / "args.yml", dict(sorted(vars(args).items())))
        atomic_write_bytes(run_dir / "command.txt", command.encode())
    else:
        earlier = (run_dir / "command.txt").read_bytes()
        atomic_write_bytes(run_dir / "command.txt", earlier + command.encode())
    if args.verbose:
        resumed = "" if state is None else f", resumed at {model.num_timesteps} of {args.n_timesteps} env steps"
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


# --- evaluation ---------------------------------------------------------------------------------------


def evaluate_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Runs a trained model on its env, prints success rate and mean return, draws the episodes.",
    )
    parser.add_argument("path", help="a run folder (LOG_FOLDER/ALGO/ENV_N) or a model zip")
    parser.add_argument(
        "--algo",
        default=None,
        help=f"algorithm of a zip outside a run folder: {', '.join(sorted(ALGOS))} (default: the run's)",
    )
    parser.add_argument("--env", default=None, help="env id (default: the run's, else the maze task)")
    parser.add_argument(
        "--skills", default=None, help="skill checkpoint for skill_sac-like algorithms (default: the run's)"
    )
    parser.add_argument("--best", action="store_true", help="load best_model.zip instead of the final model")
    parser.add_argument("--n-episodes", type=int, default=10, help="episodes to run (default: 10)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy mean")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes' start states (default: 0)")
    parser.add_argument(
        "--picture", default=None, help="PNG of the episodes (default: evaluation.png next to the model)"
    )
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default: cpu)")
    return parser


def resolve_model(path: Path, algo: str | None, best: bool) -> tuple[Path, dict[str, Any]]:
    """The model zip of a run folder or zip path, and the run's config.yml (empty outside a run folder)."""
    if not path.exists():
        raise UserError(f"{path} does not exist.")
    run_dir = path if path.is_dir() else path.parent
    config_file = run_dir / "config.yml"
    config = yaml.safe_load(config_file.read_text()) if config_file.is_file() else {}
    if path.is_dir():
        if not config:
            raise UserError(f"{path} is not a run folder (it has no config.yml).")
        path = run_dir / ("best_model.zip" if best else f"{env_name(config['env'])}.zip")
        if not path.is_file():
            raise UserError(f"The run folder {run_dir} has no {path.name}.")
    elif path.suffix != ".zip":
        raise UserError(f"{path} is neither a run folder nor a .zip model.")
    if algo is None and "algo" not in config:
        raise UserError(f"{path} is outside a run folder; say which algorithm made it with --algo.")
    return path, config


def rollout_episodes(
    model: BaseAlgorithm,
    env: gym.Env,
    n_episodes: int,
    deterministic: bool,
    seed: int,
    on_decision: collections.abc.Callable[[np.ndarray, Any], None] | None = None,
) -> list[dict[str, Any]]:
    """Runs ``n_episodes`` with ``model.predict``; each: success, return, env steps, low-level observations.

    ``predict``'s recurrent state goes back in with ``episode_start``, as in SB3's ``evaluate_policy``, so a
    planner warm-starts from its previous plan as it does in the evaluations during training.
    ``on_decision(obs, state)`` sees every observation acted on and the state ``predict`` returned for it.
    """
    episodes = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations = [obs]
        total, steps, done, info = 0.0, 0, False, {}
        state, episode_start = None, np.ones(1, dtype=bool)
        while not done:
            action, state = model.predict(
                obs, state=state, episode_start=episode_start, deterministic=deterministic
            )
            episode_start = np.zeros(1, dtype=bool)
            if on_decision is not None:
                on_decision(obs, state)
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs)
            total += float(reward)
            steps += info.get("low_level_steps", 1)
            done = terminated or truncated
        trajectory = env.episode_observations if isinstance(env, SkillEnv) else np.asarray(observations)
        episodes.append(
            {
                "success": bool(info.get("is_success", False)),
                "return": total,
                "length": steps,
                "trajectory": trajectory,
            }
        )
    return episodes


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    """Runs scripts/evaluate.py: loads the model, runs the episodes, prints and draws them."""
    if args.n_episodes < 1:
        raise UserError(f"--n-episodes must be at least 1, got {args.n_episodes}.")
    model_path, config = resolve_model(Path(args.path), args.algo, args.best)
    spec = get_algo(args.algo or config["algo"])
    env_id = args.env or config.get("env", DEFAULT_ENV)
    check_env_id(env_id)
    model = load_model(spec, model_path, device=str(resolve_device(args.device)))
    env = gym.make(env_id)
    if spec.takes_skills:
        env = SkillEnv(env, model.skills)  # type: ignore[attr-defined]
    elif spec.uses_skill_env:
        skills = load_algo_skills(spec, args.skills or config.get("skills"))
        env = SkillEnv(env, skills)  # type: ignore[arg-type]
    episodes = rollout_episodes(model, env, args.n_episodes, not args.stochastic, args.seed)
    successes = [e["success"] for e in episodes]
    returns = [e["return"] for e in episodes]
    result = {
        "model": str(model_path),
        "episodes": len(episodes),
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_length": float(np.mean([e["length"] for e in episodes])),
    }
    print(
        f"{spec.name} {model_path}: success rate {result['success_rate']:.2f} "
        f"({sum(successes)}/{len(episodes)}), "
        f"mean return {result['mean_return']:.2f} +/- {result['std_return']:.2f}, "
        f"mean length {result['mean_length']:.0f} env steps"
    )
    maze = env.unwrapped
    picture = Path(args.picture) if args.picture else model_path.parent / "evaluation.png"
    if hasattr(maze, "walls"):
        ax = draw_maze(
            maze.walls,
            start=maze.start,
            start_range=maze.start_range,
            goal=maze.goal,
            goal_radius=maze.goal_radius,
            trajectories=[e["trajectory"] for e in episodes],
            colors=["tab:blue" if s else "tab:orange" for s in successes],
            linewidth=0.8,
            title=f"{spec.name}: {sum(successes)}/{len(episodes)} episodes reach the goal (blue)",
        )
        picture.parent.mkdir(parents=True, exist_ok=True)
        ax.figure.savefig(picture, dpi=120, bbox_inches="tight")
        plt.close(ax.figure)
        result["picture"] = str(picture)
        print(f"Saved the picture of the episodes to {picture}")
    return result
