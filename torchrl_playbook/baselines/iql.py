"""IQL (TorchRL's ``IQLLoss``): expectile value regression and advantage-weighted actor."""
from __future__ import annotations

from torchrl.objectives import IQLLoss

from torchrl_playbook.baselines.common import TD_FIELDS, Baseline, make_qvalue, make_value


class IQL(Baseline):
    method = "iql"
    reads = (*Baseline.reads, *TD_FIELDS, "iql_expectile", "iql_temperature")

    def build_loss(self, obs_dim, action_dim, spec, obs_loc, obs_scale):
        cfg = self.cfg
        q = make_qvalue(obs_dim, action_dim, self.hidden, cfg.depth, obs_loc, obs_scale, self.obs_clip)
        v = make_value(obs_dim, self.hidden, cfg.depth, obs_loc, obs_scale, self.obs_clip)
        return IQLLoss(self.actor, q, v, expectile=cfg.iql_expectile, temperature=cfg.iql_temperature)
