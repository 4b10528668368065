"""What the offline baselines share: their config, the networks (TorchRL ``MLP`` s on normalized states), the
action spec, and the :class:`Baseline` interface the trainer drives."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal, Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_playbook.checks import check_range, positive, run_checks
from torchrl_playbook.modules.encoders import mlp
from torchrl_playbook.modules.playbook import Normalizer

ACTION_EPS = 1e-3


def action_spec(action_dim: int) -> Bounded:
    """The action spec of ManiSkill's normalized controllers, [-1, 1] per dimension (what the demonstration
    files' actions and the environments' ``action_spec`` use)."""
    return Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))


TD_FIELDS = ("gamma", "tau", "reward", "success_ends", "obs_clip")
"""the fields every method with TD targets reads"""


@dataclass
class BaselineConfig:
    """A baseline and its training."""

    steps: int = 20_000
    """optimization steps"""
    batch_size: int = 256
    """transitions per batch"""
    lr: float = 3e-4
    """Adam learning rate (actor, critics, alpha)"""
    depth: int = 3
    """hidden layers of every MLP"""
    hidden: Optional[int] = None
    """MLP width; None: matched to ``match_params``"""
    obs_clip: Optional[float] = 10.0
    """CQL and IQL: clip their networks' normalized observations to [-obs_clip, obs_clip] (None: no clip; BC, which
    bootstraps nothing, reads none). PushCube-v1's shipped states reach 197 scales in some dimensions; unclipped,
    IQL's TD loss rose from 0.02 to 1,788 and its Q to 7,500 against returns of 95 (results/README.md, "Outlying
    states and the critics"). 10 is the clip of common observation normalizers (e.g. Stable-Baselines3's
    VecNormalize); Table 18's CQL and IQL cells measured before this field ran unclipped"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """target-network soft update"""
    reward: Literal["dense", "sparse"] = "dense"
    """ManiSkill's normalized dense reward, or success as a sparse reward"""
    success_ends: Optional[bool] = None
    """whether a success step is terminal in the TD targets (no bootstrapping past it); None: with the sparse reward
    only. ManiSkill's episodes terminate at success, but its dense reward is positive at every step, so with a
    terminal success the return falls at every step toward success: finishing is worth less than not finishing.
    The evaluation runs on past success (``ignore_terminations``), and ManiSkill's own RL baselines bootstrap at
    done with the dense reward. Table 18's CQL and IQL cells measured before this field existed ran with True"""
    iql_expectile: float = 0.7
    """IQL expectile"""
    iql_temperature: float = 3.0
    """IQL advantage temperature (inverse, beta): TorchRL's offline recipe's 3, chosen over the IQL paper's
    manipulation value 0.5 on validation episodes by a rule fixed beforehand (results/README.md, "IQL's
    temperature"); Table 18's IQL cells measured before that choice ran at 0.5"""
    cql_alpha: float = 1.0
    """CQL conservative weight (min_q_weight)"""
    cql_lagrange_thresh: float = 5.0
    """CQL Lagrange threshold (tau of the CQL paper); <= 0: no Lagrange, the fixed weight cql_alpha"""
    cql_bc_fraction: float = 0.4
    """share of the steps in which CQL's actor is trained by behaviour cloning (TorchRL's policy_eval_start)"""
    cql_deterministic_backup: bool = False
    """CQL's TD targets without the entropy term -alpha log pi(a'|s') (``CQLLoss``'s own default); False: with it,
    as TorchRL's offline recipe"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "steps", "batch_size", "depth")
        positive(self, "hidden", optional=True)
        check_range(self, "obs_clip", 0, lo_open=True, optional=True)
        check_range(self, "lr", 0, lo_open=True)
        check_range(self, "gamma", 0, 1)
        check_range(self, "tau", 0, 1, lo_open=True)
        check_range(self, "iql_expectile", 0, 1, lo_open=True)
        check_range(self, "iql_temperature", 0)
        check_range(self, "cql_alpha", 0)
        check_range(self, "cql_bc_fraction", 0, 1)

    @property
    def success_terminal(self) -> bool:
        """:attr:`success_ends`, its default resolved."""
        return self.reward == "sparse" if self.success_ends is None else self.success_ends


class _Obs(nn.Module):
    def __init__(self, normalizer: Normalizer, net: nn.Module):
        super().__init__()
        self.normalizer, self.net = normalizer, net

    def forward(self, observation, *rest):
        return self.net(torch.cat([self.normalizer(observation), *rest], -1))


def make_actor(obs_dim, action_dim, hidden, depth, spec, obs_loc, obs_scale, tanh: bool,
               obs_clip: Optional[float] = None) -> ProbabilisticActor:
    net = nn.Sequential(mlp(obs_dim, 2 * action_dim, hidden, depth),
                        NormalParamExtractor())
    module = TensorDictModule(_Obs(Normalizer.from_stats(obs_loc, obs_scale, obs_clip), net), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal if tanh
                              else IndependentNormal, safe=not tanh, return_log_prob=False)


def make_qvalue(obs_dim, action_dim, hidden, depth, obs_loc, obs_scale, obs_clip: Optional[float] = None
                ) -> ValueOperator:
    net = mlp(obs_dim + action_dim, 1, hidden, depth)
    return ValueOperator(_Obs(Normalizer.from_stats(obs_loc, obs_scale, obs_clip), net),
                         in_keys=["observation", "action"])


def make_value(obs_dim, hidden, depth, obs_loc, obs_scale, obs_clip: Optional[float] = None) -> ValueOperator:
    net = mlp(obs_dim, 1, hidden, depth)
    return ValueOperator(_Obs(Normalizer.from_stats(obs_loc, obs_scale, obs_clip), net), in_keys=["observation"])


class Baseline:
    """A baseline's policy, TorchRL loss, target updater and data preparation; one subclass per method.

    Subclasses set ``tanh`` (the actor's squashing) and build ``self.loss`` in :meth:`build_loss`.
    """

    method: str = ""
    tanh: bool = True
    reads: tuple[str, ...] = ("steps", "batch_size", "lr", "depth", "hidden")
    """the :class:`BaselineConfig` fields this method's training reads (its run records only these, so a
    default changed for another method leaves its folders resumable)"""

    def __init__(self, cfg: BaselineConfig, obs_dim: int, action_dim: int, spec, obs_loc, obs_scale, hidden: int):
        self.cfg, self.hidden = cfg, hidden
        self.actor = make_actor(obs_dim, action_dim, hidden, cfg.depth, spec, obs_loc, obs_scale, tanh=self.tanh,
                                obs_clip=self.obs_clip)
        self.loss: LossModule = self.build_loss(obs_dim, action_dim, spec, obs_loc, obs_scale)
        self.updater = None
        if self.uses_targets:
            self.loss.make_value_estimator(gamma=cfg.gamma)
            self.updater = SoftUpdate(self.loss, tau=cfg.tau)

    uses_targets = True

    @property
    def obs_clip(self) -> Optional[float]:
        """The clip of this method's normalized observations (``cfg.obs_clip`` for the methods with TD targets)."""
        return self.cfg.obs_clip if self.uses_targets else None

    def build_loss(self, obs_dim, action_dim, spec, obs_loc, obs_scale) -> LossModule:
        raise NotImplementedError

    def num_params(self) -> int:
        """Trainable parameters (targets are buffers in TorchRL, so not counted)."""
        return sum(p.numel() for p in self.loss.parameters() if p.requires_grad and p.dim() > 0)

    def prepare(self, batch: TensorDictBase, task_reward: bool = True) -> TensorDictBase:
        """A sampled batch as the loss reads it. ``task_reward``: the batch's reward and termination are the task's
        (ManiSkill's, from the files), set by ``cfg.reward`` and ``cfg.success_ends``; False for goal-relabelled
        batches, whose reward and termination are the goal's."""
        if self.tanh:
            batch.set("action", batch.get("action").clamp(-1 + ACTION_EPS, 1 - ACTION_EPS))
        if task_reward:
            if self.cfg.reward == "sparse":
                batch.set(("next", "reward"), batch.get(("next", "success")).float())
            if not self.cfg.success_terminal:  # the files' terminated is ManiSkill's success
                batch.set(("next", "terminated"), torch.zeros_like(batch.get(("next", "terminated"))))
        return batch

    def loss_fn(self, task_reward: bool = True) -> Callable[[TensorDictBase], TensorDictBase]:
        """The training loss of a sampled batch (:meth:`prepare`'s ``task_reward``)."""
        return lambda batch: self.loss(self.prepare(batch, task_reward))

    def after_step(self) -> None:
        if self.updater is not None:
            self.updater.step()

    def hook(self):
        """The trainer hook run after every optimization step."""
        return lambda step, batch, loss_td: self.after_step()
