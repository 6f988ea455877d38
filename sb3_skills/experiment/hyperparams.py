"""Hyperparameters as rl-baselines3-zoo reads them: config files, ``-params``, and their check against the
algorithm's constructor."""

from __future__ import annotations

import ast
import collections.abc
import inspect
import types
import typing
from pathlib import Path
from typing import Any, Union

import torch as th
import yaml

from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import AlgoSpec, merge_hyperparams

# Config keys that are not constructor arguments (zoo semantics)
FRONT_END_KEYS = ("n_timesteps", "policy", "n_envs")


# Constructor arguments that flags or the front end set
RESERVED_KEYS = ("env", "skills", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")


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
    """The hyperparameters of ``env_id`` in a zoo-style YAML file (top-level keys: env ids and
    ``default``)."""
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


def algo_hyperparams(spec: AlgoSpec, env_id: str, conf_path: Path | None = None) -> dict[str, Any]:
    """What ``--algo NAME`` runs on ``env_id`` before ``-params``: the entry of its config file (or of
    ``conf_path``), with the registry's kwargs of the algorithm merged over it."""
    return merge_hyperparams(read_config(conf_path or spec.config_path(), env_id), spec.kwargs)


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
