"""BC: a Gaussian policy (``IndependentNormal``, like the playbook's composite) fitted by likelihood (``BCLoss``)."""
from __future__ import annotations

from torchrl.objectives import BCLoss

from torchrl_playbook.baselines.common import Baseline


class BC(Baseline):
    method, tanh, uses_targets = "bc", False, False

    def build_loss(self, obs_dim, action_dim, spec, obs_loc, obs_scale):
        return BCLoss(self.actor)
