"""Acting with a playbook: a play selector (play BC), a scheduler that holds a play for H steps, the composite.

:class:`PlayBC` is a classifier over play indices (App. I, K), optionally conditioned on a task id or a goal
observation. :class:`PlayScheduler` keeps the acting state in the tensordict, the way TorchRL's recurrent
modules do, so collectors carry it across steps and reset it at episode starts:

* reads ``play_index`` and ``play_steps_left`` (absent or 0 at an episode start: a new play is chosen);
* writes ``play_index`` / ``play_weights`` (the play used now) and ``("next", "play_index")``,
  ``("next", "play_steps_left")`` (the state of the next step).

:func:`make_playbook_policy` wires selector, scheduler and composite into one ``ProbabilisticActor``;
``policy.make_tensordict_primer()`` gives the ``TensorDictPrimer`` a TorchRL env needs to carry the state.
"""
from __future__ import annotations

from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_playbook.modules.encoders import mlp


class PlayBC(nn.Module):
    """logits over N plays from a (normalized) state, optionally with a task id or goal state."""

    def __init__(self, obs_dim: int, num_plays: int, *, num_tasks: int = 0, goal_dim: int = 0, hidden: int = 256,
                 depth: int = 2, normalizer: Optional[nn.Module] = None):
        super().__init__()
        self.num_tasks, self.goal_dim = num_tasks, goal_dim
        self.normalizer = normalizer
        self.net = mlp(obs_dim + num_tasks + goal_dim, num_plays, hidden, depth)

    def forward(self, observation: torch.Tensor, *conditions: torch.Tensor) -> torch.Tensor:
        """``observation`` [..., D], then ``task`` [...] if task-conditioned, then ``goal`` [..., D] if goal-conditioned."""
        task = conditions[0] if self.num_tasks else None
        goal = conditions[-1] if self.goal_dim else None
        x = [self.normalizer(observation) if self.normalizer is not None else observation]
        if self.num_tasks:
            x.append(nn.functional.one_hot(task.reshape(observation.shape[:-1]).long(), self.num_tasks).float())
        if self.goal_dim:
            x.append(self.normalizer(goal) if self.normalizer is not None else goal)
        return self.net(torch.cat(x, -1))

    def td_module(self) -> TensorDictModule:
        in_keys = ["observation"] + (["task"] if self.num_tasks else []) + (["goal"] if self.goal_dim else [])
        return TensorDictModule(self, in_keys=in_keys, out_keys=["play_logits"])


class PlayScheduler(TensorDictModuleBase):
    """Choose a play with ``selector`` every ``horizon`` steps and hold it in between.

    In ``ExplorationType.RANDOM`` the play is sampled from the selector's logits, otherwise it is the argmax.
    """

    def __init__(self, selector: TensorDictModule, plays, horizon: int):
        super().__init__()
        self.selector = selector
        self.plays = plays
        self.horizon = horizon
        self.in_keys = list(selector.in_keys) + ["play_index", "play_steps_left"]
        self.out_keys = ["play_index", "play_weights", ("next", "play_index"), ("next", "play_steps_left")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.get("observation").shape[:-1]
        device = tensordict.get("observation").device
        index = tensordict.get("play_index", None)
        left = tensordict.get("play_steps_left", None)
        index = torch.zeros(shape, dtype=torch.long, device=device) if index is None else index.reshape(shape).long()
        left = torch.zeros(shape, dtype=torch.long, device=device) if left is None else left.reshape(shape).long()
        new = left <= 0
        if new.any():
            logits = self.selector(tensordict.clone(False)).get("play_logits")
            if exploration_type() == ExplorationType.RANDOM:
                chosen = torch.distributions.Categorical(logits=logits).sample()
            else:
                chosen = logits.argmax(-1)
            index = torch.where(new, chosen, index)
            left = torch.where(new, torch.full_like(left, self.horizon), left)
        tensordict.set("play_index", index)
        tensordict.set("play_weights", self.plays.weights_from_index(index))
        tensordict.set(("next", "play_index"), index)
        tensordict.set(("next", "play_steps_left"), (left - 1).unsqueeze(-1))
        return tensordict

    def primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` that puts zeroed ``play_index`` / ``play_steps_left`` in every reset."""
        return TensorDictPrimer(
            Composite(
                play_index=Unbounded(shape=(), dtype=torch.long),
                play_steps_left=Unbounded(shape=(1,), dtype=torch.long),
            ),
            default_value=0,
            expand_specs=True,
        )


def make_playbook_policy(playbook, selector: TensorDictModule, spec=None, replan_every: int | None = None):
    """The Playbook+BC policy: a ``ProbabilisticActor`` for TorchRL envs and collectors.

    Args:
        playbook: a trained :class:`~torchrl_playbook.modules.Playbook`.
        selector: a module writing ``play_logits`` (e.g. ``PlayBC.td_module()``).
        spec: the env's action spec (actions are projected into its bounds).
        replan_every: steps a chosen play is held; default the playbook's window ``H``. Other values are for
            diagnostics (a selector trained on state-play data has seen states every ``H`` steps only).

    Use ``env = TransformedEnv(env, policy.make_tensordict_primer())`` so the env carries the play state.
    """
    if replan_every is None:
        replan_every = playbook.horizon
    if not isinstance(replan_every, int) or replan_every < 1:
        raise ValueError(f"replan_every must be a positive int, got {replan_every!r}")
    scheduler = PlayScheduler(selector, playbook.plays, replan_every)
    actor = playbook.composite_actor(spec=spec, module=scheduler)
    actor.make_tensordict_primer = scheduler.primer
    return actor
