"""Continual play learning (sec 4.1, appendix H): extend a trained playbook with new plays and primitives.

FOSTER-style (Wang et al., 2022), as the paper does it: freeze the trained playbook, add a new embedding model whose
output is added to the old one's, and a fixed number of new plays and primitives; then train the additions on
loss (3) for the new data (with a small remainder of the old data)::

    params = extend(playbook, new_plays=4, new_primitives=2)        # Table 13: 4 plays, 2 primitives per step
    optimizer = torch.optim.Adam(params, lr=3e-4)
    loss = PlaybookLoss(playbook)                                     # build the loss after extending

What grows:

* the play set: N -> N + n plays over M -> M + m dimensions. The old plays keep their values on the old M
  dimensions and weight **exactly 0** on the new ones: not a small logit but a constant zero block outside any
  parameter (the plays are ``sigmoid(logits)``, which cannot reach 0), so their composites use the old primitives
  only. Usage statistics extend (old shares scaled by N / (N + n), new plays start at 1 / (N + n)).
* the primitives: a new group of m heads with their own parameters, run as its own batched MLP, so the old heads'
  outputs are computed bit for bit as before.
* the embedding model: a new :class:`~torchrl_playbook.modules.encoders.EmbeddingBranch` (its own state encoder,
  action encoder and projection, to M + m logits) whose logits are added to the old model's (zero-padded); its
  last layer starts at zero, so right after :func:`extend` w is unchanged on the old dimensions (bit for bit) and
  0.5 on the new ones. (FOSTER's last step, distilling the grown embedding back to the original size, is not
  done here.)
* input statistics (``obs_stats``): the new branch and primitives re-standardize the playbook's normalized states
  to the statistics of the data they train on, so a task whose states the first task's statistics put far out
  reaches them in range; the old networks keep the old statistics.

Freezing (``freeze=True``): old and new values never share a tensor. The old plays, heads and embedding keep their
own ``nn.Parameter`` objects (an optimizer built before :func:`extend` still points at the live tensors) and get
``requires_grad=False`` and ``grad=None``; every addition is a separate parameter. A parameter that does not
require grad never gets a ``.grad``, and ``torch.optim`` optimizers skip parameters whose grad is None entirely,
so no step -- Adam's moments, L2 ``weight_decay`` (which adds ``wd * p`` to the gradient) or AdamW's decoupled
decay (``p *= 1 - lr * wd``) -- can move a frozen value, even through an optimizer over ``playbook.parameters()``.
A gradient mask on a shared [N + n, M + m] tensor cannot promise that: its masked rows still have a (zero) grad,
so weight decay and accumulated momentum move them. Every existing parameter is frozen, the IB model and state
VAE included, so the IB and VAE terms of the loss carry no gradient (``PlaybookLoss(c3=0, c4=0)`` skips them).

Checkpoints: :func:`extend` updates ``playbook.config`` (``num_plays``, ``num_primitives``), and the grown modules
save their parameter blocks under their own keys (``plays.extra.k``, ``primitives.extra.k.*``,
``embedding.branches.k.*``). The modules take that layout from the checkpoint when loading, so
``Playbook(PlaybookConfig(**pb.config_dict())).load_state_dict(state)`` restores the extended playbook as it was
(``requires_grad`` is not part of a checkpoint: call :func:`last_extension_parameters` to freeze again and get
what to optimize).

Composite exactness: with the old plays' new weights exactly 0 and the old heads' outputs unchanged, an old play's
MCP composite is the same number mathematically; bit for bit it also needs the sums over M in the composite to
ignore trailing zeros, which ``torch.sum`` does only for some M (it regroups its partial sums with the length).
:func:`~torchrl_playbook.modules.mcp.product_composite` computes the normalized product group by group and is
exact; the playbook's composite uses it.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch
from torch import nn


if TYPE_CHECKING:
    from torchrl_playbook.modules.playbook import Playbook

__all__ = ["extend", "last_extension_parameters"]


def extend(playbook: "Playbook", new_plays: int, new_primitives: int = 0, *, freeze: bool = True,
           obs_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
           base_input_clip: float | None = None, isolate: bool = False) -> list[nn.Parameter]:
    """Grow ``playbook`` in place by ``new_plays`` plays and ``new_primitives`` primitives (continual play learning).

    Args:
        playbook: a (trained) :class:`~torchrl_playbook.modules.Playbook`.
        new_plays: n >= 1 plays to add (over all M + m dimensions).
        new_primitives: m >= 0 primitives to add; the embedding's output grows from M to M + m.
        freeze: freeze every existing parameter (see the module docstring). With ``freeze=False`` the old
            parameters stay trainable (and stay the same objects, so an existing optimizer keeps training them:
            add the returned parameters with ``optimizer.add_param_group({"params": params})``).
        obs_stats: ``(loc, scale)`` of the states the additions will train on. The new embedding branch and
            primitives then see states standardized with them rather than with the playbook's normalizer (the
            first task's statistics), which can put a new task's states far outside any range seen in training.
            The old networks keep the playbook's normalizer, so their outputs are unchanged.
        base_input_clip: bound the standardized inputs of every network that exists before this growth (the
            original embedding and primitives and every earlier growth's) to +-this, each in its own statistics,
            so a new task's states far outside the statistics they were trained under reach them bounded (a buffer:
            checkpoints carry it); old tasks' outputs change only on states beyond the bound.
        isolate: the new plays weigh every earlier primitive exactly 0 (a constant block, as the old plays weigh
            the new primitives), so their composites are products of the new primitives alone and frozen heads
            fed states unlike their training data cannot dominate them; needs ``new_primitives >= 1``. The
            growth then starts as a base playbook does: the branch's new dimensions from a fresh layer (w varies
            there; its old dimensions still start at 0) and the new plays on the first training batch's w.

    Returns:
        the new parameters, in the order plays, primitives, embedding branch; build the optimizer over them.
        Fixed one-hot play sets (ablation gamma) need ``new_plays == new_primitives`` and add no play parameters.
    """
    if new_plays < 1 or new_primitives < 0:
        raise ValueError(f"extend needs new_plays >= 1 and new_primitives >= 0, got {new_plays}, {new_primitives} "
                         "(new primitives are reachable only through new plays: old plays weigh them 0)")
    if isolate and not new_primitives:  # before anything is changed
        raise ValueError("isolate needs new_primitives >= 1: isolated plays compose only the new primitives")
    old = list(playbook.parameters())
    if base_input_clip is not None:  # every network that exists now, before the growth is added
        emb, prims = playbook.embedding, playbook.primitives
        for net in [emb, *emb.branches, prims, *prims.extra]:
            net.input_clip = float(base_input_clip)
    new = playbook.plays.grow(new_plays, new_primitives, isolated=isolate)
    if new_primitives:
        new += playbook.primitives.grow(new_primitives)
    new += playbook.embedding.grow(new_primitives, spread_new=isolate)
    if isolate:  # the new plays are placed on the first training batch's w, as a base playbook's plays are
        playbook.plays.initialized.fill_(False)
    if obs_stats is not None:
        norm = playbook.normalizer
        added = [playbook.embedding.branches[-1].restandardize]
        if new_primitives:
            added.append(playbook.primitives.extra[-1].restandardize)
        for r in added:
            r.set(norm.loc, norm.scale, *obs_stats)
    if freeze:
        for p in old:
            p.requires_grad_(False)
            p.grad = None
    playbook.config = dataclasses.replace(playbook.config, num_plays=playbook.plays.num_plays,
                                          num_primitives=playbook.primitives.num_primitives)
    _check(playbook)
    return new


def last_extension_parameters(playbook: "Playbook", *, freeze: bool = True) -> list[nn.Parameter]:
    """The parameters the last :func:`extend` added, read off the layout (e.g. after loading a checkpoint).

    With ``freeze=True`` every other parameter gets ``requires_grad=False`` (as ``extend(freeze=True)`` left them),
    so training can resume on the same parameters.
    """
    emb = playbook.embedding
    if len(emb.branches) == 0:
        raise ValueError("this playbook was never extended")
    widths = [emb.projection[-1].out_features] + [b.num_outputs for b in emb.branches]
    params = [] if playbook.plays.fixed_one_hot else [playbook.plays.extra[-1]]
    if widths[-1] > widths[-2]:
        params += list(playbook.primitives.extra[-1].parameters())
    params += list(emb.branches[-1].parameters())
    if freeze:
        keep = {id(p) for p in params}
        for p in playbook.parameters():
            if id(p) not in keep:
                p.requires_grad_(False)
                p.grad = None
    return params


def _check(playbook: "Playbook") -> None:
    M = playbook.primitives.num_primitives
    if not (playbook.plays.num_primitives == playbook.embedding.num_outputs == M):
        raise RuntimeError(f"extended sizes disagree: plays {playbook.plays.num_primitives}, embedding "
                           f"{playbook.embedding.num_outputs}, primitives {M}")
