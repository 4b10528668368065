"""Psi (sec 5.1, App. D): a goal-conditioned distance over plays, TorchRL's ``DiscreteIQLLoss`` on relabelled
state-play data (:func:`torchrl_playbook.data.goal_buffer`): the action is the play (one-hot), Q(s, g, .) has one
value per play, V(s, g) is the distance planners score, and the actor is a play selector. The goal is an input
of every network, also under ``next``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import OneHotCategorical, ProbabilisticActor
from torchrl.objectives import DiscreteIQLLoss, SoftUpdate

from torchrl_playbook.checks import check_range, positive, run_checks
from torchrl_playbook.modules.encoders import mlp


@dataclass
class PsiConfig:
    """Psi's networks and IQL settings (Table 11 of the paper)."""

    hidden: int = 256
    """width of Q, V and the actor"""
    depth: int = 2
    """hidden layers"""
    expectile: float = 0.9
    """IQL expectile"""
    temperature: float = 10.0
    """IQL advantage temperature"""
    gamma: float = 0.99
    """discount per window"""
    tau: float = 1e-3
    """target-network soft update"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "hidden", "depth")
        check_range(self, "expectile", 0, 1, lo_open=True)
        check_range(self, "temperature", 0)
        check_range(self, "gamma", 0, 1)
        check_range(self, "tau", 0, 1, lo_open=True)


class _GoalNet(nn.Module):
    """(s, g) -> an MLP of the normalized state and goal, concatenated."""

    def __init__(self, obs_dim: int, out: int, cfg: PsiConfig, normalizer: Optional[nn.Module]):
        super().__init__()
        self.normalizer = normalizer if normalizer is not None else nn.Identity()
        self.net = mlp(2 * obs_dim, out, cfg.hidden, cfg.depth)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.normalizer(observation), self.normalizer(goal)], -1))


class Psi(nn.Module):
    """The three networks of Psi and their TorchRL loss."""

    def __init__(self, obs_dim: int, num_plays: int, cfg: Optional[PsiConfig] = None,
                 normalizer: Optional[nn.Module] = None):
        super().__init__()
        cfg = cfg or PsiConfig()
        self.num_plays = num_plays
        keys = ["observation", "goal"]
        self.actor = ProbabilisticActor(
            TensorDictModule(_GoalNet(obs_dim, num_plays, cfg, normalizer), keys, ["logits"]),
            in_keys=["logits"], out_keys=["action"], spec=OneHot(num_plays), distribution_class=OneHotCategorical)
        self.qvalue = TensorDictModule(_GoalNet(obs_dim, num_plays, cfg, normalizer), keys, ["state_action_value"])
        self.value = TensorDictModule(_GoalNet(obs_dim, 1, cfg, normalizer), keys, ["state_value"])
        self.loss = DiscreteIQLLoss(self.actor, self.qvalue, self.value, action_space="one-hot",
                                    expectile=cfg.expectile, temperature=cfg.temperature)
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.updater = SoftUpdate(self.loss, tau=cfg.tau)

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """The played play as the one-hot ``action`` IQL reads."""
        batch.set("action", nn.functional.one_hot(batch.get("play_index").long(), self.num_plays).to(torch.long))
        return batch

    def loss_fn(self, batch: TensorDictBase) -> TensorDictBase:
        return self.loss(self.prepare(batch))

    @torch.no_grad()
    def distance_value(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """V(s, g): higher is nearer the goal."""
        return self.value.module(observation, goal).squeeze(-1)
