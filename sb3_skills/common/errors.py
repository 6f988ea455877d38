"""Errors that the command-line scripts report as one sentence instead of a traceback."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th


class UserError(ValueError):
    """A problem with the user's input (a flag, a file, a dataset), reported as one sentence.

    The scripts catch it and print ``error: <message>`` to stderr with exit code 2. It subclasses
    ``ValueError`` so library callers that already handle bad values keep working.
    """


class NonFiniteError(UserError):
    """Training met a NaN or infinite value (a loss term, an observation, a reward) and stopped.

    :param what: the name of the value, e.g. ``"critic_loss"``
    :param value: the non-finite value
    :param env_step: the env step at which it appeared
    """

    def __init__(self, what: str, value: float, env_step: int) -> None:
        self.what, self.value, self.env_step = what, value, env_step
        super().__init__(f"Training stopped: {what} became {value} at env step {env_step}.")


def check_finite(env_step: int, **values: Any) -> None:
    """Raises :class:`NonFiniteError` for the first of ``values`` (numbers, arrays, tensors) not finite.

    Tensors are first checked together on their device, so that finite ones (the usual case) cost a GPU one
    wait, not one per value."""
    tensors = [value.detach() for value in values.values() if isinstance(value, th.Tensor)]
    if tensors and len(tensors) == len(values) and len({t.device for t in tensors}) == 1:
        if bool(th.stack([th.isfinite(t).all() for t in tensors]).all()):
            return
    for what, value in values.items():
        array = np.asarray(value.detach().cpu() if isinstance(value, th.Tensor) else value, dtype=np.float64)
        if not np.all(np.isfinite(array)):
            raise NonFiniteError(what, float(array[~np.isfinite(array)].flat[0]), env_step)
