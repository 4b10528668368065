"""Offline baselines of Table 18, built from TorchRL's own losses: BC (``BCLoss``), CQL (``CQLLoss``), IQL
(``IQLLoss``), with ``SoftUpdate`` target networks.

* BC: a Gaussian policy (``IndependentNormal``, like the playbook's composite) fitted by likelihood.
* CQL and IQL: ``TanhNormal`` actors as in TorchRL's offline recipes; dataset actions are pulled inside
  (-1, 1) by 1e-3 so their tanh log-likelihood is finite (scripted experts saturate at the bounds).
  Rewards: ManiSkill's normalized dense reward, ``("next", "reward")`` of the demonstration files
  (``reward="sparse"`` uses ``("next", "success")``), episodes end at ``("next", "terminated")``.

Hyperparameters follow TorchRL's offline CQL / IQL recipes (``sota-implementations/{cql,iql}/offline_config.yaml``:
lr 3e-4, gamma 0.99, tau 0.005; CQL: min_q_weight 1, 10 random actions, temperature 1, Lagrange with threshold 5,
stochastic backup, L2 TD loss, and the actor trained by behaviour cloning for the first 40% of the steps, as the
recipe's ``policy_eval_start`` 40k of 100k; IQL expectile 0.7) except IQL's temperature: 0.5, the IQL paper's value for
manipulation data, instead of the recipe's 3 (a locomotion value), with which IQL's advantage weighting left
7% success on PushCube-v1 where the same actor unweighted reaches 66% (measured, see the README). The MLP
width is chosen so that each method's trainable parameters match a given count (the playbook's) within a few
percent.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal, Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import IndependentNormal, MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import BCLoss, CQLLoss, IQLLoss, SoftUpdate

from torchrl_playbook.modules.playbook import Normalizer

METHODS = ("bc", "cql", "iql")
ACTION_EPS = 1e-3


def action_spec(action_dim: int) -> Bounded:
    """The action spec of ManiSkill's normalized controllers, [-1, 1] per dimension (what the demonstration
    files' actions and the environments' ``action_spec`` use)."""
    return Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))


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
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """target-network soft update"""
    reward: Literal["dense", "sparse"] = "dense"
    """ManiSkill's normalized dense reward, or success as a sparse reward"""
    iql_expectile: float = 0.7
    """IQL expectile"""
    iql_temperature: float = 0.5
    """IQL advantage temperature (inverse, beta): 0.5 is the IQL paper's setting for its manipulation datasets
    (Franka Kitchen, Adroit); TorchRL's locomotion recipe uses 3, which fails on our data (see the README)"""
    cql_alpha: float = 1.0
    """CQL conservative weight (min_q_weight)"""
    cql_lagrange_thresh: float = 5.0
    """CQL Lagrange threshold (tau of the CQL paper); <= 0: no Lagrange, the fixed weight cql_alpha"""
    cql_bc_fraction: float = 0.4
    """share of the steps in which CQL's actor is trained by behaviour cloning (TorchRL's policy_eval_start)"""


class _Obs(nn.Module):
    def __init__(self, normalizer: Normalizer, net: nn.Module):
        super().__init__()
        self.normalizer, self.net = normalizer, net

    def forward(self, observation, *rest):
        return self.net(torch.cat([self.normalizer(observation), *rest], -1))


def _normalizer(loc, scale) -> Normalizer:
    n = Normalizer(loc.shape[-1])
    n.set(loc, scale)
    return n


def make_actor(obs_dim, action_dim, hidden, depth, spec, obs_loc, obs_scale, tanh: bool) -> ProbabilisticActor:
    net = nn.Sequential(MLP(obs_dim, 2 * action_dim, depth=depth, num_cells=hidden, activation_class=nn.SiLU),
                        NormalParamExtractor())
    module = TensorDictModule(_Obs(_normalizer(obs_loc, obs_scale), net), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal if tanh
                              else IndependentNormal, safe=not tanh, return_log_prob=False)


def make_qvalue(obs_dim, action_dim, hidden, depth, obs_loc, obs_scale) -> ValueOperator:
    net = MLP(obs_dim + action_dim, 1, depth=depth, num_cells=hidden, activation_class=nn.SiLU)
    return ValueOperator(_Obs(_normalizer(obs_loc, obs_scale), net), in_keys=["observation", "action"])


def make_value(obs_dim, hidden, depth, obs_loc, obs_scale) -> ValueOperator:
    net = MLP(obs_dim, 1, depth=depth, num_cells=hidden, activation_class=nn.SiLU)
    return ValueOperator(_Obs(_normalizer(obs_loc, obs_scale), net), in_keys=["observation"])


class Baseline:
    """A baseline's policy, loss, target updater and data preparation."""

    def __init__(self, method: str, cfg: BaselineConfig, obs_dim: int, action_dim: int, spec, obs_loc, obs_scale,
                 hidden: int):
        if method not in METHODS:
            raise ValueError(f"unknown baseline {method!r}; known: {', '.join(METHODS)}")
        self.method, self.cfg, self.hidden = method, cfg, hidden
        d = cfg.depth
        self.actor = make_actor(obs_dim, action_dim, hidden, d, spec, obs_loc, obs_scale, tanh=method != "bc")
        self.updater = None
        if method == "bc":
            self.loss = BCLoss(self.actor)
        elif method == "cql":
            q = make_qvalue(obs_dim, action_dim, hidden, d, obs_loc, obs_scale)
            lagrange = cfg.cql_lagrange_thresh > 0
            self.loss = CQLLoss(self.actor, q, action_spec=spec, loss_function="l2", min_q_weight=cfg.cql_alpha,
                                num_random=10, temperature=1.0, alpha_init=1.0, deterministic_backup=False,
                                with_lagrange=lagrange, lagrange_thresh=cfg.cql_lagrange_thresh if lagrange else 0.0)
            # steps done, checkpointed with the loss, so a resumed run switches from BC at the same step
            self.loss.register_buffer("steps_done", torch.zeros((), dtype=torch.long))
            self.bc_steps = round(cfg.cql_bc_fraction * cfg.steps)
        else:
            q = make_qvalue(obs_dim, action_dim, hidden, d, obs_loc, obs_scale)
            v = make_value(obs_dim, hidden, d, obs_loc, obs_scale)
            self.loss = IQLLoss(self.actor, q, v, expectile=cfg.iql_expectile, temperature=cfg.iql_temperature)
        if method != "bc":
            self.loss.make_value_estimator(gamma=cfg.gamma)
            self.updater = SoftUpdate(self.loss, tau=cfg.tau)

    def num_params(self) -> int:
        """Trainable parameters (targets are buffers in TorchRL, so not counted)."""
        return sum(p.numel() for p in self.loss.parameters() if p.requires_grad and p.dim() > 0)

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        if self.method != "bc":
            batch.set("action", batch.get("action").clamp(-1 + ACTION_EPS, 1 - ACTION_EPS))
        if self.cfg.reward == "sparse":
            batch.set(("next", "reward"), batch.get(("next", "success")).float())
        return batch

    def loss_fn(self) -> Callable[[TensorDictBase], TensorDictBase]:
        def fn(batch):
            out = self.loss(self.prepare(batch))
            if self.method != "cql":
                return out
            # CQLLoss reports both actor losses; one is optimized: behaviour cloning first, then CQL's
            if int(self.loss.steps_done) < self.bc_steps:
                out.set("loss_actor", out.get("loss_actor_bc"))
            return out.exclude("loss_actor_bc")

        return fn

    def hook(self):
        def update_targets(step, batch, loss_td):
            if self.updater is not None:
                self.updater.step()
            if self.method == "cql":
                self.loss.steps_done += 1

        return update_targets


def make_baseline(method: str, cfg: BaselineConfig, demos, spec, match_params: Optional[int] = None) -> Baseline:
    """Build a baseline for ``demos``; with ``match_params`` the width is searched to match that count."""
    args = (method, cfg, demos.obs_dim, demos.action_dim, spec, demos.obs_loc, demos.obs_scale)
    if cfg.hidden is not None or match_params is None:
        return Baseline(*args, hidden=cfg.hidden or 256)
    lo, hi = 8, 4096
    while hi - lo > 1:  # parameters grow monotonically with the width
        mid = (lo + hi) // 2
        if Baseline(*args, hidden=mid).num_params() < match_params:
            lo = mid
        else:
            hi = mid
    best = min((lo, hi), key=lambda h: abs(Baseline(*args, hidden=h).num_params() - match_params))
    return Baseline(*args, hidden=best)
