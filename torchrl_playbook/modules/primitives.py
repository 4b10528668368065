"""M Gaussian primitives pi_m(a | s), each with its own parameters.

The M networks are evaluated together as one batched MLP (weights [M, in, out]); independence lives in the
parameters, so primitives can be added (continual play learning) without touching the others.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class BatchedLinear(nn.Module):
    """M independent linear layers (weights [M, in, out])."""

    def __init__(self, num: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(num, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Per-primitive input [..., M, in] -> [..., M, out]."""
        return torch.einsum("...mi,mio->...mo", x, self.weight) + self.bias

    def forward_shared(self, x: torch.Tensor) -> torch.Tensor:
        """One input for all primitives [..., in] -> [..., M, out]."""
        return torch.einsum("...i,mio->...mo", x, self.weight) + self.bias


class Primitives(nn.Module):
    """M Gaussian heads over the action space.

    Input ``observation`` [..., D] (normalized); output ``(prim_loc, prim_scale)`` [..., M, A].
    """

    def __init__(self, obs_dim: int, action_dim: int, num_primitives: int, hidden: int = 256, depth: int = 2,
                 min_scale: float = 1e-2, max_scale: float = 1.0):
        super().__init__()
        dims = [obs_dim] + [hidden] * depth
        self.hidden = nn.ModuleList(BatchedLinear(num_primitives, i, o) for i, o in zip(dims[:-1], dims[1:]))
        self.out = BatchedLinear(num_primitives, dims[-1], 2 * action_dim)
        self.min_scale, self.max_scale = min_scale, max_scale
        self.action_dim = action_dim

    @property
    def num_primitives(self) -> int:
        return self.out.weight.shape[0]

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = F.silu(self.hidden[0].forward_shared(observation))  # [..., M, hidden]
        for layer in self.hidden[1:]:
            h = F.silu(layer(h))
        loc, raw_scale = self.out(h).chunk(2, -1)  # [..., M, A] each
        scale = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(raw_scale)
        return loc, scale
