"""Multiplicative compositional policies (Peng et al., 2019), as the playbook uses them (eq. 2, eq. 6).

The composite of M Gaussian primitives with non-negative weights w is the normalized product
prod_m N(a; mu_m, sigma_m^2)^{w_m}, itself Gaussian per action dimension j with

    var_j = 1 / sum_m (w_m / var_mj)          mu_j = var_j * sum_m (w_m / var_mj) * mu_mj

(eq. 6 writes sigma for the variance). The Gaussian-mixture alternative (ablation delta) mixes the same
primitives with probabilities w / sum(w).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import distributions as D
from torchrl.modules import IndependentNormal


def mcp_composite(weights: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, eps: float = 1e-8):
    """Precision-weighted product of Gaussians.

    Args:
        weights: [..., M] non-negative play weights.
        loc, scale: [..., M, A] primitive means and standard deviations.

    Returns:
        (loc, scale) of the composite, [..., A].
    """
    precision = weights.unsqueeze(-1) / scale.pow(2)  # [..., M, A]
    total = precision.sum(-2).clamp_min(eps)  # [..., A]
    comp_loc = (precision * loc).sum(-2) / total
    return comp_loc, total.rsqrt()


class _ClampedActions:
    """Samples, mean, mode and deterministic action clamped into [low, high] (none if ``low`` is None): what
    TorchRL's ``safe=True`` projection does to the action for a ``Bounded`` spec, without that hook's spec
    checks at every call. ``log_prob`` and ``entropy`` are the unclamped density's; an actor with
    ``return_log_prob=True`` therefore reports the density at the clamped action (``safe=True`` reported it at
    the sample before projecting it)."""

    low: torch.Tensor | None = None
    high: torch.Tensor | None = None

    def _clamp(self, x: torch.Tensor) -> torch.Tensor:
        if self.low is None:
            return x
        # the bounds follow the action's device, as the spec's projection does (a policy moved after it was built)
        return torch.clamp(x, self.low.to(x.device), self.high.to(x.device))

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        return self._clamp(super().sample(sample_shape))

    def rsample(self, sample_shape=torch.Size()) -> torch.Tensor:
        return self._clamp(super().rsample(sample_shape))

    @property
    def mean(self) -> torch.Tensor:
        return self._clamp(super().mean)

    @property
    def mode(self) -> torch.Tensor:
        return self._clamp(super().mode)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self._clamp(super().deterministic_sample)


class BoundedNormal(_ClampedActions, IndependentNormal):
    """TorchRL's ``IndependentNormal`` (the MCP composite's distribution), actions clamped into [low, high]."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, low: torch.Tensor | None = None,
                 high: torch.Tensor | None = None):
        super().__init__(loc, scale)
        self.low, self.high = low, high


class MixtureOfPrimitives(_ClampedActions, D.MixtureSameFamily):
    """Gaussian mixture of the primitives, mixing probabilities from the play weights (ablation delta).

    Its deterministic action is the mean of the most probable component (a mixture's mean can fall between
    modes, which is the failure the playbook avoids). ``low``/``high`` clamp actions as :class:`BoundedNormal`.
    """

    def __init__(self, weights: torch.Tensor, prim_loc: torch.Tensor, prim_scale: torch.Tensor,
                 low: torch.Tensor | None = None, high: torch.Tensor | None = None):
        probs = weights / weights.sum(-1, keepdim=True).clamp_min(1e-8)
        # as logits, a weight of 0 stays exactly 0 (Categorical(probs=) clamps it to float32's eps): an old play
        # keeps no share of the primitives an extension added
        logits = torch.where(probs > 0, probs.clamp_min(1e-30).log(), torch.full_like(probs, -math.inf))
        super().__init__(D.Categorical(logits=logits), D.Independent(D.Normal(prim_loc, prim_scale), 1))
        self.low, self.high = low, high

    @property
    def deterministic_sample(self) -> torch.Tensor:
        k = self.mixture_distribution.probs.argmax(-1)  # [...]
        loc = self.component_distribution.base_dist.loc  # [..., M, A]
        return self._clamp(loc.gather(-2, k[..., None, None].expand(*k.shape, 1, loc.shape[-1])).squeeze(-2))

    @property
    def mode(self) -> torch.Tensor:
        return self.deterministic_sample

    @property
    def variance(self) -> torch.Tensor:
        # MixtureSameFamily's own reads self.mean, clamped here: the law of total variance on the unclamped mean
        probs = self.mixture_distribution.probs[..., None]  # [..., M, 1]
        loc, var = self.component_distribution.mean, self.component_distribution.variance  # [..., M, A]
        mean = (probs * loc).sum(-2, keepdim=True)
        return (probs * (var + (loc - mean).pow(2))).sum(-2)


def product_composite(play_weights: torch.Tensor, prim_loc: torch.Tensor, prim_scale: torch.Tensor,
                      groups: Sequence[int], eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """The MCP product of ``_Product`` (weights normalized to sum to one), summed group by group of primitives.

    With one group this is exactly ``_Product``'s computation. With several (``Primitives.group_sizes`` after
    :func:`extend`), every sum over M is taken per group and the group sums are added in order; a group whose
    weights are all 0 then contributes exact zeros, so an old play (weight 0 on the added primitives) gets its
    pre-extension composite bit for bit, whatever M. (``torch.sum`` over the whole [..., M + m] does not
    guarantee that: how it groups partial sums depends on the length, e.g. M = 6, 7, 15, 31 on an AVX-512 CPU.)

    Args:
        play_weights: [..., M] non-negative play weights.
        prim_loc, prim_scale: [..., M, A].
        groups: heads per group, summing to M.

    Returns:
        (loc, scale) of the composite, [..., A].
    """
    if len(groups) == 1:
        weights = play_weights / play_weights.sum(-1, keepdim=True).clamp_min(1e-8)
        return mcp_composite(weights, prim_loc, prim_scale, eps)
    w = play_weights.split(list(groups), -1)
    locs, scales = prim_loc.split(list(groups), -2), prim_scale.split(list(groups), -2)
    norm = w[0].contiguous().sum(-1, keepdim=True)
    for g in w[1:]:
        norm = norm + g.contiguous().sum(-1, keepdim=True)
    norm = norm.clamp_min(1e-8)
    total = weighted = None
    for g, loc, scale in zip(w, locs, scales):
        precision = (g / norm).unsqueeze(-1) / scale.pow(2)  # [..., M_g, A]
        t, s = precision.sum(-2), (precision * loc).sum(-2)
        total, weighted = (t, s) if total is None else (total + t, weighted + s)
    total = total.clamp_min(eps)
    return weighted / total, total.rsqrt()
