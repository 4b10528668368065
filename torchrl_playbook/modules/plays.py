"""The play set: N learnable plays in (0, 1)^M, a subset of R^M_{>0} and vector quantization onto them (eq. 1; van den Oord 2017).

Plays are kept in (0, 1)^M as the sigmoid of free parameters (as MCP's gating does), so each one is a valid
set of MCP weights. Bounded, not merely positive: with the raw weights of eq. 6, scaling every weight by k
multiplies the composite's precision by k, and an unbounded version of this set saw the likelihood drive weights
(and the codebook loss) without limit. The product composite now normalizes the weights (w / sum(w),
docs/design.md), so a play's overall scale leaves its composite unchanged; the distances of eq. 1 still count
it, so two plays that differ in scale alone act alike. The
forward pass returns the nearest play to each raw vector w, with a straight-through gradient to w, and its
index. The codebook and commitment terms of eq. 3 are computed by :class:`~torchrl_playbook.objectives.PlaybookLoss`.

Dead plays: the set keeps an exponential moving average of how often each play is chosen in training;
:meth:`PlaySet.reseed_dead` moves plays whose usage fell below a threshold onto raw vectors of the current
batch, so a play that never wins does not stay wasted.

Continual play learning (sec 4.1; :func:`~torchrl_playbook.modules.extend.extend`): :meth:`PlaySet.grow` adds plays
as new parameter blocks next to the old ones instead of replacing the parameter, so the old plays stay the very
tensor they were (frozen or still in an optimizer) and the new ones can be optimized alone. The plays matrix is
block lower-triangular: a block added when there were M_k primitives has weight exactly 0 (a constant, not a
parameter) on the primitives added after it. An isolated block (``grow(isolated=True)``) is also 0 on the
primitives before it (the 0/1 ``support`` buffer), and is measured, re-seeded and trained on its own
primitives' dimensions only.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _logit(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(1e-4, 1 - 1e-4)
    return torch.log(x) - torch.log1p(-x)


def _support_sq_distance(w: torch.Tensor, plays: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """[..., N] squared distance of w to each play over the primitives the play weighs (``support`` 1); the plays
    are 0 elsewhere."""
    return w.pow(2) @ support.T - 2 * w @ plays.T + plays.pow(2).sum(-1)


def straight_through(x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Value of ``q``, gradient of ``x``."""
    return x + (q - x).detach()


class PlaySet(nn.Module):
    """N plays of dimension M (the number of primitives).

    Args:
        num_plays: N.
        num_primitives: M.
        fixed_one_hot: ablation gamma: N = M fixed one-hot plays (each play is one primitive, no mixing).
        usage_decay: EMA decay of the per-play usage statistics.
    """

    def __init__(self, num_plays: int, num_primitives: int, *, fixed_one_hot: bool = False, usage_decay: float = 0.99):
        super().__init__()
        self.fixed_one_hot = fixed_one_hot
        if fixed_one_hot:
            if num_plays != num_primitives:
                raise ValueError(f"fixed one-hot plays need num_plays == num_primitives, got {num_plays} != {num_primitives}")
            self.register_buffer("_fixed", torch.eye(num_primitives))
            self.free = None
        else:
            init = torch.empty(num_plays, num_primitives).uniform_(0.1, 0.9)
            self.free = nn.Parameter(_logit(init))
        self.usage_decay = usage_decay
        self.register_buffer("usage", torch.full((num_plays,), 1.0 / num_plays))
        self.register_buffer("initialized", torch.tensor(fixed_one_hot))
        # 1 where a play may weigh a primitive; 0 for an isolated block's plays on the primitives before it
        self.register_buffer("support", torch.ones(num_plays, num_primitives))
        # nearest() over isolated plays: the squared distance per weighed primitive instead of its sum
        self.register_buffer("mean_distance", torch.tensor(False))
        self._isolated: bool | None = False  # cached: any zero in support (None: look again)
        self.extra = nn.ParameterList()  # play blocks added by grow(): [n_k, M_k] logits each

    @property
    def num_plays(self) -> int:
        return self.usage.shape[0]

    @property
    def num_primitives(self) -> int:
        return self.plays.shape[1]

    @property
    def plays(self) -> torch.Tensor:
        """[N, M] play vectors in (0, 1) (exactly 0 where a grown block predates a primitive)."""
        if self.fixed_one_hot:
            return self._fixed
        if len(self.extra) == 0:
            return torch.sigmoid(self.free)
        M = self.extra[-1].shape[1]
        plays = torch.cat([F.pad(torch.sigmoid(p), (0, M - p.shape[1])) for p in self._blocks()], 0)
        return plays * self.support if self.isolated else plays

    @property
    def isolated(self) -> bool:
        """Whether some plays weigh only part of the primitives (an isolated :meth:`grow`)."""
        if self._isolated is None:
            self._isolated = bool((self.support == 0).any())
        return self._isolated

    def _blocks(self) -> list[nn.Parameter]:
        """The play parameter blocks, old first: ``free`` then those added by :meth:`grow`."""
        return [self.free, *self.extra]

    def _trainable_rows(self) -> torch.Tensor:
        """[N] bool: plays whose block requires grad (frozen blocks are neither re-initialized nor re-seeded)."""
        return torch.cat([torch.full((len(p),), p.requires_grad, dtype=torch.bool, device=self.usage.device)
                          for p in self._blocks()])

    def _set_logits(self, rows: torch.Tensor, logits: torch.Tensor) -> None:
        """Write play logits [len(rows), M] into the rows' blocks (a block keeps only its own columns)."""
        if len(self.extra) == 0:
            self.free[rows] = logits
            return
        start = 0
        for p in self._blocks():
            mine = (rows >= start) & (rows < start + len(p))
            if mine.any():
                p[rows[mine] - start] = logits[mine, : p.shape[1]]
            start += len(p)

    def nearest(self, w: torch.Tensor, limit: torch.Tensor | None = None) -> torch.Tensor:
        """Index of the nearest play, [...] long (eq. 1); with ``limit`` ([...] long), each vector's nearest among
        the first ``limit`` plays only."""
        plays = self.plays
        if self.isolated:
            d = _support_sq_distance(w, plays, self.support)
            if bool(self.mean_distance):  # comparable between plays that weigh different numbers of primitives
                d = d / self.support.sum(-1)
        else:
            d = w.pow(2).sum(-1, keepdim=True) - 2 * w @ plays.T + plays.pow(2).sum(-1)  # [..., N]
        if limit is not None:
            d = d.masked_fill(torch.arange(self.num_plays, device=d.device) >= limit.unsqueeze(-1), torch.inf)
        return d.argmin(-1)

    def weights_from_index(self, index: torch.Tensor) -> torch.Tensor:
        """[..., M] play weights for play indices [...]."""
        return self.plays[index]

    def forward(self, w: torch.Tensor, limit: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Quantize raw weights w [..., M]; ``limit`` as in :meth:`nearest` (a vector limited to fewer plays than
        the set holds does not place the plays at their first initialization).

        Returns:
            (quantized w with straight-through gradient, play index, play vector with gradient to the plays).
        """
        if self.training and not bool(self.initialized):
            free = w.detach() if limit is None else w.detach()[limit >= self.num_plays]
            if len(free):  # else at the next batch that has an unlimited vector
                self.init_from(free)
        index = self.nearest(w.detach(), limit)
        play = self.weights_from_index(index)
        if self.training:
            self._update_usage(index)
        if self.isolated:  # no gradient to w where the chosen play's weights are a constant 0
            return straight_through(w * self.support[index], play), index, play
        return straight_through(w, play), index, play

    @torch.no_grad()
    def _update_usage(self, index: torch.Tensor) -> None:
        counts = torch.bincount(index.flatten(), minlength=self.num_plays).float()
        self.usage.mul_(self.usage_decay).add_(counts / counts.sum(), alpha=1 - self.usage_decay)

    @torch.no_grad()
    def init_from(self, w: torch.Tensor) -> None:
        """Place the plays on raw vectors of a batch, drawn uniformly with replacement (a cheap random start, not
        k-means++: a play drawn twice loses every tie to its lower-numbered twin and stays unused until the first
        re-seeding of dead plays; drawing without replacement would change every seed's published runs)."""
        if self.fixed_one_hot:
            return
        w = w.reshape(-1, w.shape[-1])
        pick = torch.randint(len(w), (self.num_plays,), device=w.device)
        if len(self.extra) == 0:
            self.free.copy_(_logit(w[pick]))
        else:  # a grown set: only the newest block (an isolated growth), never the plays learned before
            rows = torch.arange(self.num_plays - len(self.extra[-1]), self.num_plays, device=w.device)
            self._set_logits(rows, _logit(w[pick[rows]]))
        self.initialized.fill_(True)

    @torch.no_grad()
    def reseed_dead(self, w: torch.Tensor, threshold: float | None = None, min_error: float = 0.05) -> int:
        """Move dead plays onto the raw vectors of ``w`` that the play set serves worst.

        A play is dead when its EMA usage is below ``threshold`` (default 1 / (10 N)). Each dead play moves onto
        one of the batch vectors farthest from their nearest play, among those farther than ``min_error``
        (RMS per dimension); when every vector is that close to a play, nothing moves, so spare plays do not
        keep splitting clusters that are already well served. Plays in frozen blocks (``extend(freeze=True)``)
        are never moved. Returns the number of plays re-seeded.
        """
        if self.fixed_one_hot:
            return 0
        threshold = 1.0 / (10 * self.num_plays) if threshold is None else threshold
        dead = torch.nonzero(self.usage < threshold).flatten()
        if len(self.extra):
            dead = dead[self._trainable_rows()[dead]]
        if len(dead) == 0:
            return 0
        w = w.reshape(-1, w.shape[-1])
        alive = torch.ones(self.num_plays, dtype=torch.bool, device=w.device)
        alive[dead] = False
        keep = alive if alive.any() else torch.ones_like(alive)
        if self.isolated:  # each play's RMS error on the primitives it weighs, as nearest() measures it
            support = self.support[keep]
            sq = _support_sq_distance(w, self.plays[keep], support).clamp_min(0)
            error = (sq / support.sum(-1)).min(-1).values.sqrt()
        else:
            error = torch.cdist(w, self.plays[keep]).min(-1).values / self.num_primitives**0.5  # [B]
        order = torch.argsort(error, descending=True)
        order = order[error[order] > min_error][: len(dead)]
        if len(order) == 0:
            return 0
        dead = dead[: len(order)]
        self._set_logits(dead, _logit(w[order]))
        self.usage[dead] = 1.0 / self.num_plays
        return len(dead)

    def perplexity(self, index: torch.Tensor) -> torch.Tensor:
        """exp(entropy) of the play histogram of ``index``: N when all plays are used evenly, 1 when one is."""
        p = torch.bincount(index.flatten(), minlength=self.num_plays).float()
        p = p / p.sum()
        return torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum())

    @torch.no_grad()
    def grow(self, new_plays: int, new_primitives: int = 0, isolated: bool = False) -> list[nn.Parameter]:
        """Add ``new_plays`` plays over M + ``new_primitives`` dimensions (continual play learning, sec 4.1).

        The old plays keep their parameter (the same ``nn.Parameter`` objects, values untouched) and get weight
        exactly 0 on the new dimensions: a constant zero block, not a parameter, so no optimizer can move it. The
        new plays are one new parameter block, initialized like the set's own plays (uniform in (0.1, 0.9));
        dead-play re-seeding then moves the unused ones onto the new data. Usage statistics extend: the old
        shares are scaled by N / (N + n) and each new play starts at 1 / (N + n), so they still sum to one.

        Fixed one-hot sets (ablation gamma) grow to the identity on M + ``new_primitives`` and need
        ``new_plays == new_primitives``.

        ``isolated=True``: the new plays weigh the M earlier primitives exactly 0 too (the mirror of the old plays'
        zero block), so their composites use the new primitives only; :meth:`nearest` measures an isolated play's
        distance to w on those dimensions alone (w's others say nothing about its composite).

        Returns:
            the new parameters (empty for a fixed one-hot set).
        """
        N, M = self.num_plays, self.num_primitives
        if isolated and not new_primitives:
            raise ValueError("isolated plays need primitives of their own: new_primitives must be >= 1")
        if self.fixed_one_hot:
            if new_plays != new_primitives:
                raise ValueError(f"fixed one-hot plays grow by as many plays as primitives, got {new_plays} != "
                                 f"{new_primitives}")
            self._fixed = torch.eye(M + new_primitives, dtype=self._fixed.dtype, device=self._fixed.device)
            new = []
        else:
            ref = self.free
            init = torch.empty(new_plays, M + new_primitives).uniform_(0.1, 0.9)
            block = nn.Parameter(_logit(init).to(device=ref.device, dtype=ref.dtype))
            self.extra.append(block)
            new = [block]
        self.usage = torch.cat([self.usage * (N / (N + new_plays)),
                                self.usage.new_full((new_plays,), 1.0 / (N + new_plays))])
        rows = self.support.new_ones(new_plays, M + new_primitives)
        if isolated:
            rows[:, :M] = 0.0
        self.support = torch.cat([F.pad(self.support, (0, new_primitives), value=1.0), rows])
        self._isolated = None
        return new

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """Take the block layout of a checkpoint from a grown set (``free``, ``extra.0``, ...).

        So a checkpoint saved after :meth:`grow` loads into ``PlaySet(N + n, M + m)`` (what
        ``Playbook(PlaybookConfig(**cfg))`` builds from the updated config). Only when the totals agree; otherwise
        the usual size-mismatch error is left to report. Re-created blocks require grad.
        """
        if prefix + "support" not in state_dict:  # a checkpoint from before isolated growth: no play isolated
            state_dict[prefix + "support"] = torch.ones_like(self.support)
        if prefix + "mean_distance" not in state_dict:  # from before the option: summed distances
            state_dict[prefix + "mean_distance"] = torch.tensor(False)
        self._isolated = None
        if not self.fixed_one_hot and prefix + "free" in state_dict:
            saved = [state_dict[prefix + "free"].shape]
            while f"{prefix}extra.{len(saved) - 1}" in state_dict:
                saved.append(state_dict[f"{prefix}extra.{len(saved) - 1}"].shape)
            saved = [tuple(s) for s in saved]
            current = [tuple(p.shape) for p in self._blocks()]
            fits = (sum(s[0] for s in saved) == self.num_plays and saved[-1][1] == self.num_primitives
                    and all(len(s) == 2 for s in saved)
                    and all(a[1] <= b[1] for a, b in zip(saved[:-1], saved[1:])))
            if saved != current and fits:
                like = dict(device=self.free.device, dtype=self.free.dtype)
                self.free = nn.Parameter(torch.empty(saved[0], **like))
                self.extra = nn.ParameterList([nn.Parameter(torch.empty(s, **like)) for s in saved[1:]])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
