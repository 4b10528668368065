"""Offline baselines of Table 18, built from TorchRL's own losses: BC (``BCLoss``), CQL (``CQLLoss``), IQL
(``IQLLoss``), with ``SoftUpdate`` target networks.

* BC: a Gaussian policy (``IndependentNormal``, like the playbook's composite) fitted by likelihood.
* CQL and IQL: ``TanhNormal`` actors as in TorchRL's offline recipes; dataset actions are pulled inside
  (-1, 1) by 1e-3 so their tanh log-likelihood is finite (scripted experts saturate at the bounds).
  Rewards: ManiSkill's normalized dense reward, ``("next", "reward")`` of the demonstration files
  (``reward="sparse"`` uses ``("next", "success")``). The files' ``("next", "terminated")`` is ManiSkill's success;
  it ends the TD targets with the sparse reward only (``success_ends``: with the dense reward, positive at every
  step, a terminal success would be worth less than not finishing).

Hyperparameters follow TorchRL's offline CQL / IQL recipes (``sota-implementations/{cql,iql}/offline_config.yaml``:
lr 3e-4, gamma 0.99, tau 0.005; CQL: min_q_weight 1, 10 random actions, temperature 1, Lagrange with threshold 5,
stochastic backup, L2 TD loss, and the actor trained by behaviour cloning for the first 40% of the steps, as the
recipe's ``policy_eval_start`` 40k of 100k; IQL expectile 0.7 and temperature 3). IQL's temperature was 0.5 (the
IQL paper's manipulation value) while a success step was terminal, under which 3 failed; with that fixed, 3 was
chosen on validation episodes (results/README.md, "IQL's temperature"). CQL's and IQL's networks clip their
normalized states at 10 (``obs_clip``: unclipped, IQL's critic diverged on PushCube-v1's outlying states). The MLP
width is chosen so that each method's trainable parameters match a given count (the playbook's) within a few
percent.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from torchrl_playbook.baselines.bc import BC
from torchrl_playbook.baselines.common import Baseline, BaselineConfig, action_spec, make_actor
from torchrl_playbook.baselines.cql import CQL
from torchrl_playbook.baselines.iql import IQL

METHODS: dict[str, type[Baseline]] = {cls.method: cls for cls in (BC, CQL, IQL)}
"""the registry: method name -> its :class:`Baseline`"""

RECORDED_BEFORE = {"success_ends": True, "cql_deterministic_backup": False, "obs_clip": None}
""":class:`BaselineConfig` fields added later, as a run recorded before them ran"""


def recorded_config(record: Optional[dict], **changes) -> BaselineConfig:
    """The :class:`BaselineConfig` a run's record (its config.json's ``"baseline"``; None: a run too old to have
    one) trained under: fields it lacks as :data:`RECORDED_BEFORE` has them, else their defaults."""
    known = {f.name for f in dataclasses.fields(BaselineConfig)}
    fields = {**RECORDED_BEFORE, **{k: v for k, v in (record or {}).items() if k in known}}
    return BaselineConfig(**{**fields, **changes})


def unread_fields(*methods: str, prefix: str = "baseline.") -> tuple[str, ...]:
    """The dotted config fields (``prefix`` + field) of :class:`BaselineConfig` that no baseline among ``methods``
    reads (others are ignored): a run compares only the rest on resume, so a default changed for CQL does not
    refuse BC's folders."""
    read = {f for m in methods if m in METHODS for f in METHODS[m].reads}
    return tuple(prefix + f.name for f in dataclasses.fields(BaselineConfig) if f.name not in read)


def make_baseline(method: str, cfg: BaselineConfig, demos, spec, match_params: Optional[int] = None) -> Baseline:
    """Build a baseline for ``demos``; with ``match_params`` the width is searched to match that count."""
    if method not in METHODS:
        raise ValueError(f"unknown baseline {method!r}; known: {', '.join(METHODS)}")
    cls = METHODS[method]
    args = (cfg, demos.obs_dim, demos.action_dim, spec, demos.obs_loc, demos.obs_scale)
    if cfg.hidden is not None or match_params is None:
        return cls(*args, hidden=cfg.hidden or 256)
    lo, hi = 8, 4096
    while hi - lo > 1:  # parameters grow monotonically with the width
        mid = (lo + hi) // 2
        if cls(*args, hidden=mid).num_params() < match_params:
            lo = mid
        else:
            hi = mid
    best = min((lo, hi), key=lambda h: abs(cls(*args, hidden=h).num_params() - match_params))
    return cls(*args, hidden=best)


__all__ = ["BC", "CQL", "IQL", "METHODS", "RECORDED_BEFORE", "Baseline", "BaselineConfig", "action_spec",
           "make_actor", "make_baseline", "recorded_config", "unread_fields"]
