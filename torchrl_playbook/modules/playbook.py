"""The playbook (sec 3): embedding model, play set, primitives, MCP composite, IB models, one config.

:class:`Playbook` holds the networks (plain ``nn.Module`` s) and hands out the ``TensorDictModule`` s that
use them, so training, conversion and acting share one set of parameters:

* :meth:`Playbook.embedding_module`: ``observation``, ``action`` [B, H, A] -> ``play_raw``, ``play_index``,
  ``play_weights`` (straight-through), ``action_latent``;
* :meth:`Playbook.composite_actor`: a TorchRL ``ProbabilisticActor`` over ``observation`` and ``play_weights``
  that writes ``prim_loc`` / ``prim_scale`` [..., M, A], ``loc`` / ``scale`` and ``action``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional

import torch
import tyro
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor

from torchrl_playbook.checks import FieldError, check_range, positive, run_checks
from torchrl_playbook.modules.encoders import LatentMapping, StateActionEmbedding, StateVAE
from torchrl_playbook.modules.extend import extend as _extend
from torchrl_playbook.modules.mcp import BoundedNormal, MixtureOfPrimitives, product_composite
from torchrl_playbook.modules.plays import PlaySet
from torchrl_playbook.modules.primitives import Primitives


@dataclass
class PlaybookConfig:
    """Sizes and switches of a playbook (the one config of the model: recipes expose every field but the two
    sizes, which come from the data)."""

    obs_dim: Annotated[Optional[int], tyro.conf.Suppress] = None
    """state size (after zero-padding)"""
    action_dim: Annotated[Optional[int], tyro.conf.Suppress] = None
    """action size (7 for pd_ee_delta_pose)"""
    horizon: int = 10
    """window size H: steps per play"""
    num_plays: int = 32
    """N"""
    num_primitives: int = 16
    """M"""
    hidden: int = 256
    """width of the embedding, IB and VAE networks"""
    ib_hidden: int = 128
    """width of the latent mapping xi (scored on B x K pairs per step, so kept narrow)"""
    primitive_hidden: int = 64
    """width of each primitive's own MLP (M of them run side by side)"""
    action_latent_dim: int = 16
    """size of z^a"""
    state_latent_dim: int = 32
    """size of z^s"""
    composite: Literal["product", "mixture"] = "product"
    """MCP product of primitives (eq. 2), or a Gaussian mixture (ablation delta)"""
    fixed_one_hot: bool = False
    """ablation gamma: N = M fixed one-hot plays"""
    min_scale: float = 1e-2
    """smallest primitive standard deviation"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "obs_dim", "action_dim", optional=True)
        positive(self, "horizon", "num_plays", "num_primitives", "hidden", "ib_hidden", "primitive_hidden",
                 "action_latent_dim", "state_latent_dim")
        check_range(self, "min_scale", 0, 1, lo_open=True)
        if self.fixed_one_hot and self.num_plays != self.num_primitives:
            raise FieldError(self, "num_plays", f"must equal num_primitives={self.num_primitives} with "
                             f"fixed_one_hot (ablation gamma), got {self.num_plays}")


class Normalizer(nn.Module):
    """(x - loc) / scale with fixed statistics (from the demonstrations), clipped to [-clip, clip] if ``clip``."""

    def __init__(self, dim: int, clip: Optional[float] = None):
        super().__init__()
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.clip = clip

    @classmethod
    def from_stats(cls, loc: torch.Tensor, scale: torch.Tensor, clip: Optional[float] = None) -> "Normalizer":
        n = cls(loc.shape[-1], clip)
        n.set(loc, scale)
        return n

    def set(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        self.loc.copy_(loc)
        self.scale.copy_(scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.loc) / self.scale
        return x if self.clip is None else x.clamp(-self.clip, self.clip)


class _Embed(nn.Module):
    def __init__(self, pb: "Playbook"):
        super().__init__()
        self.pb = pb

    def forward(self, observation, action):
        w, z, _, _ = self.pb.embedding(self.pb.normalizer(observation), action)
        w_st, index, _ = self.pb.plays(w)
        return w, index, w_st, z


class _Primitives(nn.Module):
    def __init__(self, pb: "Playbook"):
        super().__init__()
        self.pb = pb

    def forward(self, observation):
        return self.pb.primitives(self.pb.normalizer(observation))


class _Product(nn.Module):
    """MCP product with the play's weights normalized to sum to one.

    The product's precision is linear in the weights, so their overall scale acts as a temperature: with raw
    weights the likelihood can widen the composite by shrinking every weight instead of separating action
    modes into different plays (a bimodal toy collapsed onto one play with weights -> 0 that way). Normalizing
    removes that direction; the primitives' own variances set the spread.
    """

    def __init__(self, pb: Optional["Playbook"] = None):
        super().__init__()
        self.pb = pb

    def forward(self, play_weights, prim_loc, prim_scale):
        # summed group by group of primitives, so primitives added by `extend` leave old plays' composites exact
        groups = (play_weights.shape[-1],) if self.pb is None else self.pb.primitives.group_sizes
        return product_composite(play_weights, prim_loc, prim_scale, groups)


class _Composite(nn.Module):
    """The primitives and their MCP product in one call."""

    def __init__(self, pb: "Playbook"):
        super().__init__()
        self.primitives, self.product = _Primitives(pb), _Product(pb)

    def forward(self, observation, play_weights):
        prim_loc, prim_scale = self.primitives(observation)
        return (prim_loc, prim_scale) + self.product(play_weights, prim_loc, prim_scale)


class Playbook(nn.Module):
    """All networks of a playbook, built from a :class:`PlaybookConfig`."""

    def __init__(self, config: PlaybookConfig):
        super().__init__()
        c = config
        if c.obs_dim is None or c.action_dim is None:
            raise ValueError("PlaybookConfig.obs_dim and action_dim must be set (from the data: "
                             "dataclasses.replace(config, obs_dim=demos.obs_dim, action_dim=demos.action_dim))")
        self.config = c
        self.normalizer = Normalizer(c.obs_dim)
        self.embedding = StateActionEmbedding(c.obs_dim, c.action_dim, c.horizon, c.num_primitives,
                                              c.action_latent_dim, c.hidden)
        self.plays = PlaySet(c.num_plays, c.num_primitives, fixed_one_hot=c.fixed_one_hot)
        self.primitives = Primitives(c.obs_dim, c.action_dim, c.num_primitives, c.primitive_hidden,
                                     min_scale=c.min_scale)
        self.latent_mapping = LatentMapping(c.obs_dim, c.action_latent_dim, c.state_latent_dim, c.ib_hidden)
        self.state_vae = StateVAE(c.obs_dim, c.state_latent_dim, c.hidden)

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def config_dict(self) -> dict:
        return asdict(self.config)

    def embedding_module(self) -> TensorDictModule:
        return TensorDictModule(
            _Embed(self),
            in_keys=["observation", "action"],
            out_keys=["play_raw", "play_index", "play_weights", "action_latent"],
        )

    def composite_module(self) -> TensorDictModule:
        """``observation``, ``play_weights`` -> ``prim_loc``, ``prim_scale`` (and ``loc``, ``scale`` for MCP).

        One module, not a sequence of two: acting runs it at every env step, where each TensorDict hop costs
        about as much as the primitives' products at batch 1.
        """
        if self.config.composite == "mixture":
            return TensorDictModule(_Primitives(self), in_keys=["observation"], out_keys=["prim_loc", "prim_scale"])
        return TensorDictModule(_Composite(self), in_keys=["observation", "play_weights"],
                                out_keys=["prim_loc", "prim_scale", "loc", "scale"])

    def composite_actor(self, spec=None, module: Optional[TensorDictModule] = None) -> ProbabilisticActor:
        """The composite policy pi(a | s, w) as a ``ProbabilisticActor``.

        Args:
            spec: the env's action spec. A ``Bounded`` spec's bounds clamp the sampled and the deterministic
                action inside the distribution (what ``safe=True`` would project them to, without that hook's
                spec checks at every step); other specs are projected by ``safe=True``.
            module: what runs before the primitives (e.g. a play scheduler that writes ``play_weights``).
        """
        composite = self.composite_module()
        if module is not None:
            composite = TensorDictSequential(module, composite)
        if self.config.composite == "mixture":
            in_keys = {"weights": "play_weights", "prim_loc": "prim_loc", "prim_scale": "prim_scale"}
            dist = MixtureOfPrimitives
        else:
            in_keys, dist = ["loc", "scale"], BoundedNormal
        bounded = isinstance(spec, Bounded)
        kwargs = dict(low=_per_action(spec.space.low), high=_per_action(spec.space.high)) if bounded else {}
        return ProbabilisticActor(
            composite, in_keys=in_keys, distribution_class=dist, distribution_kwargs=kwargs, spec=spec,
            safe=spec is not None and not bounded, out_keys=["action"],
        )

    def extend(self, new_plays: int, new_primitives: int = 0, *, freeze: bool = True,
               obs_stats: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
               base_input_clip: Optional[float] = None, isolate: bool = False) -> list[nn.Parameter]:
        """Grow plays, primitives and the embedding's output together for continual play learning; returns the new
        parameters to optimize (see :func:`~torchrl_playbook.modules.extend.extend`)."""
        return _extend(self, new_plays, new_primitives, freeze=freeze, obs_stats=obs_stats,
                       base_input_clip=base_input_clip, isolate=isolate)

    @torch.no_grad()
    def set_normalization(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        self.normalizer.set(loc, scale)


def _per_action(bound: torch.Tensor) -> torch.Tensor:
    """A batched env's bounds [*B, A] as [A] when every env has the same ones, so the policy acts at any batch size
    (a [B, T] batch, a single env's step); bounds that differ between envs stay per env."""
    rows = bound.reshape(-1, bound.shape[-1])
    return rows[0] if bool((rows == rows[0]).all()) else bound
