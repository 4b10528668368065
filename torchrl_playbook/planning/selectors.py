"""Goal-conditioned play selectors (sec. 5, App. I) under the selector contract of
:class:`~torchrl_playbook.modules.policy.PlayScheduler`: each reads ``observation`` and ``goal`` and writes
``play_index`` or ``play_logits``.

* :class:`PsiGreedy`: the play with the highest Q(s, g, play) of Psi;
* :class:`PsiPolicy`: IQL's own policy over plays (Psi's actor, advantage-weighted regression on the data's
  plays); argmax Q also ranks plays the data never took in a state, whose Q nothing trained;
* :class:`PsiBCQ`: argmax Q among the plays Psi's actor supports (discrete BCQ's filter, Fujimoto et al. 2019);
* Playbook+GCBC: :class:`~torchrl_playbook.modules.policy.PlayBC` with ``goal_dim`` set, trained by
  :func:`torchrl_playbook.pipeline.plan.train_gcbc`;
* :class:`SampledPlay`: a logits selector's play sampled from its probabilities even when the actions are
  deterministic (Playbook+GCBC that draws its plays: a stochastic play choice without Psi or Delta).
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_playbook.modules.policy import PLAY_INDEX, PLAY_LOGITS
from torchrl_playbook.objectives.psi import Psi


class _PsiSelector(nn.Module):
    """A selector reading Psi: ``observation``, ``goal`` -> ``out_key``."""

    out_key: str

    def __init__(self, psi: Psi):
        super().__init__()
        self.psi = psi

    def td_module(self) -> TensorDictModule:
        """``observation``, ``goal`` -> :attr:`out_key`."""
        return TensorDictModule(self, in_keys=["observation", "goal"], out_keys=[self.out_key])


class PsiGreedy(_PsiSelector):
    """argmax over plays of Psi's Q(s, g, .): ``play_index``."""

    out_key = PLAY_INDEX

    def q_values(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.psi.q_values(observation, goal)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.q_values(observation, goal).argmax(-1)


class PsiPolicy(_PsiSelector):
    """Psi's IQL actor over plays: ``play_logits`` (argmax when acting deterministically, as for Playbook+GCBC)."""

    out_key = PLAY_LOGITS

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.psi.play_logits(observation, goal)


class SampledPlay(nn.Module):
    """``play_index`` drawn from ``selector(observation, goal=goal)``'s logits at every choice, whatever the
    exploration type (the :class:`~torchrl_playbook.modules.policy.PlayScheduler` samples logits only under
    ``ExplorationType.RANDOM``, which samples the actions too). Draws from torch's global generator, whose state
    a resumed evaluation restores."""

    def __init__(self, selector: nn.Module):
        super().__init__()
        self.selector = selector

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        logits = self.selector(observation, goal=goal)
        return torch.distributions.Categorical(logits=logits).sample()

    def td_module(self) -> TensorDictModule:
        """``observation``, ``goal`` -> ``play_index``."""
        return TensorDictModule(self, in_keys=["observation", "goal"], out_keys=[PLAY_INDEX])


class PsiBCQ(PsiGreedy):
    """argmax of Q(s, g, .) among the plays whose probability under Psi's actor is at least ``threshold`` times the
    most probable play's (discrete BCQ's filter; its paper's threshold is 0.3): Q chooses, but only among plays
    the data takes in such a state, so plays whose Q nothing trained are never picked. ``threshold`` 0 is
    :class:`PsiGreedy`, 1 the actor's argmax."""

    def __init__(self, psi: Psi, threshold: float = 0.3):
        super().__init__(psi)
        if not 0 <= threshold <= 1:
            raise ValueError(f"PsiBCQ's threshold must lie in [0, 1], got {threshold}")
        self.threshold = threshold

    def q_values(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Q with the plays the actor does not support at -inf."""
        logits = self.psi.play_logits(observation, goal)
        supported = logits - logits.max(-1, keepdim=True).values >= torch.log(torch.tensor(self.threshold))
        return self.psi.q_values(observation, goal).masked_fill(~supported, float("-inf"))
