"""Tanh-squashed diagonal Gaussians: the distribution of every skill latent z (posterior, prior, actor)."""

from __future__ import annotations

import torch as th
from torch.distributions import Independent, Normal, TanhTransform, TransformedDistribution, kl_divergence

LOG_STD_MIN = -10.0
LOG_STD_MAX = 2.0


class SquashedDiagGaussian(TransformedDistribution):
    """``z = tanh(u)`` with ``u ~ N(mean, diag(exp(log_std)^2))``; the event is the last dimension.

    ``rsample`` is reparameterised and ``log_prob`` includes the tanh Jacobian. The transform caches its
    last ``(u, z)`` pair, so the log-probability of a sample just drawn is computed from ``u`` exactly,
    without ``atanh`` of a value that may have rounded to +-1. Argument validation is off because a
    saturated float32 sample equals +-1, outside tanh's open codomain.

    :param mean: mean of the Gaussian before the squashing, shape (..., latent_dim)
    :param log_std: its log standard deviation, clamped to [LOG_STD_MIN, LOG_STD_MAX]
    """

    def __init__(self, mean: th.Tensor, log_std: th.Tensor) -> None:
        self.base_mean = mean
        self.base_log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        gaussian = Independent(Normal(mean, self.base_log_std.exp(), validate_args=False), 1)
        super().__init__(gaussian, TanhTransform(cache_size=1), validate_args=False)

    @classmethod
    def standard(cls, like: th.Tensor) -> SquashedDiagGaussian:
        """The squashed N(0, I) with the batch and event shape of ``like``."""
        zeros = th.zeros_like(like)
        return cls(zeros, zeros)

    @property
    def mean_action(self) -> th.Tensor:
        """``tanh(mean)``: the deterministic skill, the image of the Gaussian's centre."""
        return th.tanh(self.base_mean)

    def detach(self) -> SquashedDiagGaussian:
        """The same distribution with its parameters cut from the graph (the stop-gradient sg(q))."""
        return SquashedDiagGaussian(self.base_mean.detach(), self.base_log_std.detach())


def kl_squashed(p: SquashedDiagGaussian, q: SquashedDiagGaussian) -> th.Tensor:
    """KL(p || q) between two tanh-squashed Gaussians, exactly, summed over the latent dimensions.

    The KL divergence is invariant under a bijection applied to both distributions, and tanh is a bijection
    from R^d onto (-1, 1)^d, so KL(tanh_# P || tanh_# Q) = KL(P || Q): the closed-form KL of the two
    diagonal Gaussians before squashing. This is exact and has no sampling noise, unlike the Monte Carlo
    estimate E_{z~p}[log p(z) - log q(z)] of the SPiRL and SkiMo reference code, and it stays finite when
    samples saturate at +-1 in float32 (where the Monte Carlo estimate needs atanh(+-1)).
    """
    return kl_divergence(p.base_dist, q.base_dist)
