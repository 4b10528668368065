"""M Gaussian primitives pi_m(a | s), each with its own parameters.

The M networks are evaluated together as one batched MLP (weights [M, in, out]); independence lives in the
parameters, so primitives can be added (continual play learning) without touching the others:
:meth:`Primitives.grow` appends a group of new heads, itself a :class:`Primitives` with its own parameters. Each
group runs as its own batched MLP and the outputs are concatenated along M, so the old heads' outputs are computed
by exactly the same operations on exactly the same tensors as before the growth (bit for bit).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_playbook.modules.encoders import InputBound, Restandardize


class BatchedLinear(nn.Module):
    """M independent linear layers (weights [M, in, out]), computed head-major: [M, n, in] -> [M, n, out].

    ``baddbmm`` / ``addmm`` rather than ``einsum``: the same products without einsum's per-call planning, which at
    batch 1 (acting, one env) cost more than the products themselves (31 against 9 us per layer).
    """

    def __init__(self, num: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(num, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Per-primitive input [M, n, in] -> [M, n, out]."""
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)

    def forward_shared(self, x: torch.Tensor) -> torch.Tensor:
        """One input for all primitives [n, in] -> [M, n, out] (one matrix product over every head at once)."""
        M, i, o = self.weight.shape
        out = torch.addmm(self.bias.reshape(M * o), x, self.weight.transpose(0, 1).reshape(i, M * o))
        return out.view(x.shape[0], M, o).transpose(0, 1)


class Primitives(InputBound):
    """M Gaussian heads over the action space.

    Input ``observation`` [..., D] (normalized); output ``(prim_loc, prim_scale)`` [..., M, A]. After
    :meth:`grow`, M counts every group: the module's own heads first, then each added group in order.
    """

    def __init__(self, obs_dim: int, action_dim: int, num_primitives: int, hidden: int = 256, depth: int = 2,
                 min_scale: float = 1e-2, max_scale: float = 1.0):
        super().__init__()
        dims = [obs_dim] + [hidden] * depth
        self.hidden = nn.ModuleList(BatchedLinear(num_primitives, i, o) for i, o in zip(dims[:-1], dims[1:]))
        self.out = BatchedLinear(num_primitives, dims[-1], 2 * action_dim)
        self.min_scale, self.max_scale = min_scale, max_scale
        self.action_dim = action_dim
        self.extra = nn.ModuleList()  # groups of heads added by grow()
        self.restandardize: Restandardize | None = None  # an added group's own input statistics
        self._init_input_bound()  # on this group's standardized inputs (see extend's base_input_clip)

    @property
    def num_primitives(self) -> int:
        return sum(self.group_sizes)

    @property
    def group_sizes(self) -> tuple[int, ...]:
        """Heads per group: (M of the module's own heads, then m_k of each group added by :meth:`grow`)."""
        return (self.out.weight.shape[0],) + tuple(g.num_primitives for g in self.extra)

    def _own(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.restandardize is not None:
            observation = self.restandardize(observation)
        observation = self.bounded(observation)
        lead = observation.shape[:-1]
        h = F.silu(self.hidden[0].forward_shared(observation.reshape(-1, observation.shape[-1])))  # [M, n, hidden]
        for layer in self.hidden[1:]:
            h = F.silu(layer(h))
        out = self.out(h).transpose(0, 1)  # [n, M, 2A]
        loc, raw_scale = out.reshape(*lead, *out.shape[1:]).chunk(2, -1)  # [..., M, A] each
        scale = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(raw_scale)
        return loc, scale

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self._own(observation)
        if len(self.extra) == 0:
            return loc, scale
        groups = [(loc, scale)] + [g(observation) for g in self.extra]
        return torch.cat([g[0] for g in groups], -2), torch.cat([g[1] for g in groups], -2)

    def _group(self, num_primitives: int) -> "Primitives":
        """A new group of heads shaped like this module's own (random initialization as in ``__init__``)."""
        ref = self.out.weight
        group = Primitives(self.hidden[0].weight.shape[1], self.action_dim, num_primitives,
                           self.hidden[0].weight.shape[2], len(self.hidden), self.min_scale, self.max_scale)
        group.restandardize = Restandardize(self.hidden[0].weight.shape[1])
        return group.to(device=ref.device, dtype=ref.dtype)

    def grow(self, new_primitives: int) -> list[nn.Parameter]:
        """Add ``new_primitives`` heads as a new group with its own parameters; returns those parameters.

        The old heads' parameters (same objects) and outputs are untouched. The group re-standardizes its input
        with its own :class:`~torchrl_playbook.modules.encoders.Restandardize` (identity until set).
        """
        group = self._group(new_primitives)
        self.extra.append(group)
        return list(group.parameters())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """Take the group layout of a checkpoint saved after :meth:`grow` (``out.weight``, ``extra.0.out.weight``...).

        So such a checkpoint loads into ``Primitives(..., M + m)`` (what ``Playbook(PlaybookConfig(**cfg))`` builds
        from the updated config); only when the total M agrees, otherwise the usual size-mismatch error reports.
        The re-created groups are allocated under a forked RNG, so loading draws no random numbers.
        """
        key = prefix + "out.weight"
        if key in state_dict:
            saved = [state_dict[key].shape[0]]
            while f"{prefix}extra.{len(saved) - 1}.out.weight" in state_dict:
                saved.append(state_dict[f"{prefix}extra.{len(saved) - 1}.out.weight"].shape[0])
            saved, current = tuple(saved), self.group_sizes
            if saved != current and sum(saved) == sum(current):
                with torch.random.fork_rng(devices=[]):
                    own = self._group(saved[0])
                    self.hidden, self.out = own.hidden, own.out
                    self.extra = nn.ModuleList(self._group(m) for m in saved[1:])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
