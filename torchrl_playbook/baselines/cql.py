"""CQL (TorchRL's ``CQLLoss``): Lagrange-weighted conservative Q-learning, the actor cloned first, as TorchRL's
offline recipe does with ``policy_eval_start``."""
from __future__ import annotations

import torch
from torchrl.objectives import CQLLoss

from torchrl_playbook.baselines.common import TD_FIELDS, Baseline, make_qvalue


class CQL(Baseline):
    method = "cql"
    reads = (*Baseline.reads, *TD_FIELDS, "cql_alpha", "cql_lagrange_thresh", "cql_bc_fraction",
             "cql_deterministic_backup")

    def build_loss(self, obs_dim, action_dim, spec, obs_loc, obs_scale):
        cfg = self.cfg
        q = make_qvalue(obs_dim, action_dim, self.hidden, cfg.depth, obs_loc, obs_scale, self.obs_clip)
        lagrange = cfg.cql_lagrange_thresh > 0
        loss = CQLLoss(self.actor, q, action_spec=spec, loss_function="l2", min_q_weight=cfg.cql_alpha,
                       num_random=10, temperature=1.0, alpha_init=1.0,
                       deterministic_backup=cfg.cql_deterministic_backup,
                       with_lagrange=lagrange, lagrange_thresh=cfg.cql_lagrange_thresh if lagrange else 0.0)
        # steps done, checkpointed with the loss, so a resumed run switches from BC at the same step
        loss.register_buffer("steps_done", torch.zeros((), dtype=torch.long))
        self.bc_steps = round(cfg.cql_bc_fraction * cfg.steps)
        return loss

    def loss_fn(self, task_reward: bool = True):
        def fn(batch):
            out = self.loss(self.prepare(batch, task_reward))
            # CQLLoss reports both actor losses; one is optimized: behaviour cloning first, then CQL's
            if int(self.loss.steps_done) < self.bc_steps:
                out.set("loss_actor", out.get("loss_actor_bc"))
            return out.exclude("loss_actor_bc")

        return fn

    def after_step(self) -> None:
        super().after_step()
        self.loss.steps_done += 1
