"""SkiMo's latent world model: TD-MPC's (Hansen et al., 2022) over skills.

h = E(s), h' = D(h, z), R(h, z) (the sum of the H rewards of skill z), twin Q_q(h, z) with target copies and
an actor pi(z | h). :meth:`SkillWorldModel.init_from_skills` takes E, D and the input normaliser from a SkiMo
skill checkpoint and starts pi as a copy of its prior; without one (the flat TD-MPC baseline) everything
starts from scratch and the normaliser comes from the observation bounds. The planner
(:mod:`sb3_skills.skimo.planner`) reads it only through its ``WorldModel`` protocol.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import polyak_update
from torch import nn

from sb3_skills.common.errors import UserError
from sb3_skills.skills.distributions import SquashedDiagGaussian
from sb3_skills.skills.model import SkillModel
from sb3_skills.skills.networks import Normalizer, mlp
from sb3_skills.skimo.native import active_kernel

# exp(x) - 1 rounds to -1 in float32 below x = -17.3: clamping there changes no ELU value, and keeps exp from
# subnormal results, which x86 computes with slow assists (measured: 10 % of a rollout of the shipped model)
_ELU_FLOOR = -20.0


class FastELU(nn.ELU):
    """``nn.ELU`` (alpha 1) that, when its input needs no gradient (a frozen E under autograd; without
    autograd the model's methods bypass the modules, see :func:`_forward`), computes
    max(x, exp(clamp(x, -20, 0)) - 1): the same function to float32 rounding, about twice as fast on CPU
    (``exp`` is vectorised, the ``expm1`` inside ``nn.ELU`` is not). With gradients it is ``nn.ELU``, whose
    backward is cheaper than that of the max."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        if th.is_grad_enabled() and x.requires_grad:
            return super().forward(x)
        return th.maximum(x, x.clamp(_ELU_FLOOR, 0.0).exp_().sub_(1.0))


def elu_(x: th.Tensor, scratch: th.Tensor) -> th.Tensor:
    """x <- max(x, exp(clamp(x, -20, 0)) - 1) in place (FastELU's), with ``scratch`` (x's shape) for exp."""
    th.clamp(x, _ELU_FLOOR, 0.0, out=scratch).exp_().sub_(1.0)
    return th.maximum(x, scratch, out=x)


def linear_elu_(
    weight: th.Tensor, bias: th.Tensor, x: th.Tensor, out: th.Tensor, scratch: th.Tensor
) -> th.Tensor:
    """out <- ELU(W x + b) for feature-major x (in, rows), ``scratch`` of out's shape: on a CPU the product,
    then the bias and ELU in one pass (:mod:`sb3_skills.skimo.native`), else ``addmm`` then :func:`elu_`."""
    kernel = active_kernel() if out.device.type == "cpu" else None
    if (
        kernel is not None
        and out.dtype == bias.dtype == th.float32
        and bias.device == out.device
        and out.dim() == 2
        and bias.shape == (out.shape[0], 1)
        and out.is_contiguous()
        and bias.is_contiguous()
    ):  # what the kernel reads: a packed float32 matrix and one bias per row, in host memory
        kernel(th.mm(weight, x, out=out), bias)
        return out
    return elu_(th.addmm(bias, weight, x, out=out), scratch)


def _linears(net: nn.Sequential) -> list[nn.Linear]:
    return [layer for layer in net if isinstance(layer, nn.Linear)]


def _layer(*linears: nn.Linear) -> tuple[th.Tensor, th.Tensor]:
    """W (out, in) and b (out, 1) of the layer made of ``linears`` side by side (their outputs stacked)."""
    if len(linears) == 1:
        return linears[0].weight, linears[0].bias.unsqueeze(1)
    weight = th.cat([linear.weight for linear in linears])
    return weight, th.cat([linear.bias for linear in linears]).unsqueeze(1)


def _mlp_(
    x: th.Tensor,
    layers: Sequence[tuple[th.Tensor, th.Tensor]],
    buffers: Sequence[th.Tensor],
    out: th.Tensor | None = None,
) -> th.Tensor:
    """W_L ELU(... ELU(W_1 x + b_1) ...) + b_L on feature-major x (in, rows) without allocating: the hidden
    layers alternate between the two ``buffers`` (width, rows), the ELU of each using the other (the layer's
    spent input) as scratch; the output layer writes into ``out`` if given."""
    for i, (weight, bias) in enumerate(layers[:-1]):
        x = linear_elu_(weight, bias, x, buffers[i % 2], buffers[(i + 1) % 2])
    weight, bias = layers[-1]
    return th.addmm(bias, weight, x, out=out)


def _forward(net: nn.Sequential, x: th.Tensor) -> th.Tensor:
    """net(x) for x of any leading shape; without gradients computed as :meth:`SkillWorldModel.rollout`
    computes D (feature-major, in place; measured as fast as ``nn.Sequential`` or faster at 25 to 5120
    rows)."""
    if th.is_grad_enabled():
        return net(x)
    layers = [_layer(linear) for linear in _linears(net)]
    # the leading dimensions flattened in the order they lie in memory (a view, or a copy of whole rows, where
    # x is a view such as rollout's latents), the output given back in x's order as a view
    order = sorted(range(x.dim() - 1), key=x.stride, reverse=True)
    rows = x.permute(*order, -1).movedim(-1, 0).reshape(x.shape[-1], -1)
    buffers = rows.new_empty(2, layers[0][0].shape[0], rows.shape[1]).unbind()
    out = _mlp_(rows, layers, buffers).view(layers[-1][0].shape[0], *(x.shape[i] for i in order))
    return out.permute(*(1 + order.index(i) for i in range(x.dim() - 1)), 0)


def bounds_normalizer(space: spaces.Box) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std mapping the finite bounds of ``space`` onto [-1, 1] (0 and 1 where a bound is infinite).

    The flat baseline has no dataset statistics; the bounds are known before any data, fixed (so the model is
    a pure function of its weights) and, for the maze, tight: position in [-0.5, 41.5], velocity in [-10, 10].
    """
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    finite = np.isfinite(low) & np.isfinite(high) & (high > low)
    low, high = np.where(finite, low, -1.0), np.where(finite, high, 1.0)
    return ((low + high) / 2).astype(np.float32), ((high - low) / 2).astype(np.float32)


class SkillWorldModel(nn.Module):
    """E, E_target, D, R, twin Q and Q_target and the actor pi, over latent states h.

    Sizes default to SkiMo's maze model (MLPs of 4 x 128 ELU, h of 128 dims). The reward head has
    ``reward_layers`` hidden layers (default 2, SkiMo: 4): the planner calls R and D at every step of every
    candidate, so a 4-layer R would be half of the planning cost (2 layers: 30 %), and the maze reward (100 on
    the skill that reaches the goal) is a simple function of (h, z). The output layers of R and Q start at
    zero (TD-MPC), so untrained values are 0. Every method accepts any leading batch shape.

    :param obs_dim: size of a raw observation s
    :param latent_dim: size of a skill z (of an action for the flat baseline)
    :param state_dim: size of h
    :param hidden_dim: units of every hidden layer
    :param n_layers: hidden layers of E, D, Q, pi and p
    :param reward_layers: hidden layers of R
    """

    def __init__(
        self,
        obs_dim: int,
        latent_dim: int,
        state_dim: int = 128,
        hidden_dim: int = 128,
        n_layers: int = 4,
        reward_layers: int = 2,
    ) -> None:
        super().__init__()
        self.normalizer = Normalizer(obs_dim)
        self.encoder = mlp(obs_dim, state_dim, hidden_dim, n_layers, FastELU)
        self.dynamics = mlp(state_dim + latent_dim, state_dim, hidden_dim, n_layers, FastELU)
        self.reward_head = mlp(state_dim + latent_dim, 1, hidden_dim, reward_layers, FastELU)
        self.qs = nn.ModuleList(
            mlp(state_dim + latent_dim, 1, hidden_dim, n_layers, FastELU) for _ in range(2)
        )
        for head in (self.reward_head, *self.qs):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        self.actor = mlp(state_dim, 2 * latent_dim, hidden_dim, n_layers, FastELU)
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        self.target_qs = copy.deepcopy(self.qs).requires_grad_(False)

    def init_from_skills(self, skills: SkillModel) -> None:
        """E, D and the normaliser from a SkiMo skill model, and pi <- its prior p(z | h)."""
        if not skills.is_skimo:
            raise UserError(
                f"SkiMo needs a skimo skill checkpoint (with E and D), got a {skills.config.method} one."
            )
        self.normalizer.load_state_dict(skills.normalizer.state_dict())
        self.encoder.load_state_dict(skills.encoder.state_dict())
        self.target_encoder.load_state_dict(skills.encoder.state_dict())
        self.dynamics.load_state_dict(skills.dynamics.state_dict())
        self.actor.load_state_dict(skills.prior_net.state_dict())

    @staticmethod
    def _squashed_gaussian(params: th.Tensor) -> SquashedDiagGaussian:
        mean, log_std = params.chunk(2, dim=-1)
        return SquashedDiagGaussian(mean, log_std)

    def encode(self, obs: th.Tensor) -> th.Tensor:
        """h = E(s) for raw observations."""
        return _forward(self.encoder, self.normalizer(obs))

    def encode_target(self, obs: th.Tensor) -> th.Tensor:
        """E_target(s), the Polyak copy of E that the consistency loss and the TD targets read."""
        return _forward(self.target_encoder, self.normalizer(obs))

    def next(self, h: th.Tensor, z: th.Tensor) -> th.Tensor:
        """h' = D(h, z)."""
        return _forward(self.dynamics, th.cat([h, z], -1))

    def reward(self, h: th.Tensor, z: th.Tensor) -> th.Tensor:
        """R(h, z): the predicted sum of the rewards of skill z from h, shape (...)."""
        return _forward(self.reward_head, th.cat([h, z], -1)).squeeze(-1)

    def Q(self, h: th.Tensor, z: th.Tensor, both: bool = False, target: bool = False) -> th.Tensor:
        """min_q Q_q(h, z) of shape (...), or both twins stacked (2, ...); ``target`` reads Q_target.

        Without gradients it is computed as :meth:`rollout` computes D and R: feature-major, in place, and the
        twins' first layers, which both read cat(h, z), one product over their stacked weights.
        """
        heads = self.target_qs if target else self.qs
        x = th.cat([h, z], -1)
        if th.is_grad_enabled():
            values = th.stack([q(x).squeeze(-1) for q in heads])
        else:
            twins, lead = [_linears(q) for q in heads], x.shape[:-1]
            x = x.reshape(-1, x.shape[-1]).t()
            pair = x.new_empty(2, twins[0][0].out_features, x.shape[1])
            weight, bias = _layer(twins[0][0], twins[1][0])
            scratch = pair.view(-1, x.shape[1])
            hidden = linear_elu_(weight, bias, x, th.empty_like(scratch), scratch)
            values = th.cat(
                [
                    _mlp_(y, [_layer(linear) for linear in layers[1:]], pair.unbind())
                    for y, layers in zip(hidden.chunk(2), twins, strict=True)
                ]
            ).view(2, *lead)
        return values if both else values.min(0).values

    def pi(self, h: th.Tensor) -> SquashedDiagGaussian:
        """The actor pi(z | h)."""
        return self._squashed_gaussian(_forward(self.actor, h))

    @th.no_grad()
    def rollout(self, h: th.Tensor, z: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The latents h_{0:T} (..., T + 1, hdim) and rewards R(h_t, z_t) (..., T) of h_{t+1} = D(h_t, z_t)
        along skills z (..., T, zdim) from h (..., hdim), whose leading dimensions broadcast against z's.

        The planner's inner loop, without gradients; it equals the plain loop over :meth:`next` and
        :meth:`reward` to float32 rounding, and is faster: activations are feature-major, (features,
        candidates), so that every product W x + b reads and writes whole contiguous blocks; the states
        [h_t; z_t] of all steps share one buffer that D writes h_{t+1} into (no concatenation per step); D's
        and R's first layers, which both read it, are one product over their stacked weights; where one h
        starts every rollout (the planner's candidates for one env), that product's h part at t = 0 is made
        once, as a bias of the z part; and the hidden layers are computed in place, in buffers allocated once.
        """
        lead = th.broadcast_shapes(h.shape[:-1], z.shape[:-2])
        (horizon, zdim), hdim, n = z.shape[-2:], h.shape[-1], math.prod(lead)
        dynamics, reward = _linears(self.dynamics), _linears(self.reward_head)
        first = _layer(dynamics[0], reward[0])
        dynamics_layers = [_layer(linear) for linear in dynamics[1:]]
        reward_layers = [_layer(linear) for linear in reward[1:]]
        states = z.new_empty(horizon + 1, hdim + zdim, n)  # states[t] = [h_t; z_t], feature-major
        states[0, :hdim].view(hdim, *lead).copy_(h.expand(*lead, hdim).movedim(-1, 0))
        states[:horizon, hdim:].copy_(z.expand(*lead, horizon, zdim).flatten(0, -3).permute(1, 2, 0))
        rewards = z.new_empty(horizon, 1, n)
        width = dynamics[0].out_features
        hidden, pair = z.new_empty(2 * width, n), z.new_empty(2, width, n)
        # every view the loop needs, made once: each costs microseconds of dispatch, like a small product
        d_hidden, r_hidden = hidden.chunk(2)  # D's first layer, R's first layer
        buffers, scratch = pair.unbind(), pair.view(2 * width, n)
        steps, next_latents = states.unbind(), states[1:, :hdim].unbind()
        for t, reward_t in enumerate(rewards.unbind()):
            if t == 0 and h[..., 0].numel() == 1:  # W [h_0; z_0] + b = W_z z_0 + (W_h h_0 + b)
                weight, bias = first
                start_bias = th.addmm(bias, weight[:, :hdim], h.reshape(hdim, 1))
                linear_elu_(weight[:, hdim:], start_bias, steps[0][hdim:], hidden, scratch)
            else:
                linear_elu_(*first, steps[t], hidden, scratch)
            _mlp_(d_hidden, dynamics_layers, buffers, out=next_latents[t])
            _mlp_(r_hidden, reward_layers, buffers, out=reward_t)
        latents = states[:, :hdim].permute(2, 0, 1).view(*lead, horizon + 1, hdim)
        return latents, rewards.view(horizon, *lead).movedim(0, -1)

    def model_parameters(self) -> list[nn.Parameter]:
        """What the model loss trains: E (unless frozen), D, R and the twin Q."""
        modules = (self.encoder, self.dynamics, self.reward_head, self.qs)
        return [p for module in modules for p in module.parameters() if p.requires_grad]

    @th.no_grad()
    def update_targets(self, tau: float) -> None:
        """E_target <- (1 - tau) E_target + tau E (unless E is frozen: the update would only add rounding),
        and the same for Q_target."""
        if any(p.requires_grad for p in self.encoder.parameters()):
            polyak_update(self.encoder.parameters(), self.target_encoder.parameters(), tau)
        polyak_update(self.qs.parameters(), self.target_qs.parameters(), tau)
