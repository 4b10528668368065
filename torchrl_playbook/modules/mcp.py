"""Multiplicative compositional policies (Peng et al., 2019), as the playbook uses them (eq. 2, eq. 6).

The composite of M Gaussian primitives with non-negative weights w is the normalized product
prod_m N(a; mu_m, sigma_m^2)^{w_m}, itself Gaussian per action dimension j with

    var_j = 1 / sum_m (w_m / var_mj)          mu_j = var_j * sum_m (w_m / var_mj) * mu_mj

(eq. 6 writes sigma for the variance). The Gaussian-mixture alternative (ablation delta) mixes the same
primitives with probabilities w / sum(w).
"""
from __future__ import annotations

import torch
from torch import distributions as D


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


class MixtureOfPrimitives(D.MixtureSameFamily):
    """Gaussian mixture of the primitives, mixing probabilities from the play weights (ablation delta).

    Its deterministic action is the mean of the most probable component (a mixture's mean can fall between
    modes, which is the failure the playbook avoids).
    """

    def __init__(self, weights: torch.Tensor, prim_loc: torch.Tensor, prim_scale: torch.Tensor):
        probs = weights / weights.sum(-1, keepdim=True).clamp_min(1e-8)
        super().__init__(D.Categorical(probs=probs), D.Independent(D.Normal(prim_loc, prim_scale), 1))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        k = self.mixture_distribution.probs.argmax(-1)  # [...]
        loc = self.component_distribution.base_dist.loc  # [..., M, A]
        return loc.gather(-2, k[..., None, None].expand(*k.shape, 1, loc.shape[-1])).squeeze(-2)

    @property
    def mode(self) -> torch.Tensor:
        return self.deterministic_sample
