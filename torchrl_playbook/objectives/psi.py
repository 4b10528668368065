"""Psi (sec 5.1, App. D): a goal-conditioned distance over plays, IQL on relabelled state-play data
(:func:`torchrl_playbook.data.goal_buffer`). V(s, g) is the distance; :meth:`Psi.q_values` gives Q(s, g, play) for
every play, what selectors and planners score. The goal is an input of every network, also under ``next``.

Two variants (``PsiConfig.variant``):

* ``"discrete"``: TorchRL's ``DiscreteIQLLoss``; the action is the play (one-hot), Q(s, g, .) has one output per
  play, the actor is a categorical play selector;
* ``"continuous"`` (the official code's): TorchRL's ``IQLLoss``; the action is the play's weight vector in
  [0, 1]^M, Q(s, g, w) takes it as an input, the actor is a squashed Gaussian over weight vectors; a play's value
  is Q at its own weights.

Q is fitted only at the plays the data took in a state; ``PsiConfig.conservative`` adds CQL's term over plays
(Kumar et al. 2020, discrete form: logsumexp of Q over plays minus Q of the data's play) so that plays the data
never took there rank below those it did.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, OneHot
from torchrl.modules import OneHotCategorical, ProbabilisticActor, TanhNormal
from torchrl.objectives import DiscreteIQLLoss, IQLLoss, SoftUpdate

from torchrl_playbook.checks import FieldError, check_range, positive, run_checks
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
    variant: Literal["discrete", "continuous"] = "discrete"
    """discrete: DiscreteIQLLoss over play indices; continuous: IQLLoss over the plays' weight vectors (module
    docstring)"""
    conservative: float = 0.0
    """weight of CQL's term over plays added to the Q loss (discrete variant; 0: plain IQL). A data play's Q
    shifts by up to about half this weight, against about 1 - gamma between plays one window apart"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "hidden", "depth")
        check_range(self, "expectile", 0, 1, lo_open=True)
        check_range(self, "temperature", 0)
        check_range(self, "gamma", 0, 1)
        check_range(self, "tau", 0, 1, lo_open=True)
        check_range(self, "conservative", 0)
        if self.conservative > 0 and self.variant != "discrete":
            raise FieldError(self, "conservative", "CQL's term over plays needs variant 'discrete'")


class _GoalNet(nn.Module):
    """(s, g, ...) -> an MLP of the normalized state and goal (and ``extra`` more inputs), concatenated."""

    def __init__(self, obs_dim: int, out: int, cfg: PsiConfig, normalizer: Optional[nn.Module], extra: int = 0):
        super().__init__()
        self.normalizer = normalizer if normalizer is not None else nn.Identity()
        self.net = mlp(2 * obs_dim + extra, out, cfg.hidden, cfg.depth)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.normalizer(observation), self.normalizer(goal), *rest], -1))


class _GoalGaussian(nn.Module):
    """(s, g) -> (loc, scale) of a Gaussian over M play weights."""

    def __init__(self, obs_dim: int, M: int, cfg: PsiConfig, normalizer: Optional[nn.Module]):
        super().__init__()
        self.net, self.split = _GoalNet(obs_dim, 2 * M, cfg, normalizer), NormalParamExtractor()

    def forward(self, observation: torch.Tensor, goal: torch.Tensor):
        return self.split(self.net(observation, goal))


class Psi(nn.Module):
    """The three networks of Psi and their TorchRL loss.

    ``play_weights`` [N, M] (``playbook.plays.weights_from_index(torch.arange(N))``) is needed by the continuous
    variant, whose actions are those vectors.
    """

    def __init__(self, obs_dim: int, num_plays: int, cfg: Optional[PsiConfig] = None,
                 normalizer: Optional[nn.Module] = None, play_weights: Optional[torch.Tensor] = None):
        super().__init__()
        cfg = cfg or PsiConfig()
        self._init_args = (obs_dim, num_plays, cfg, normalizer, play_weights)
        self.num_plays, self.variant, self.conservative = num_plays, cfg.variant, cfg.conservative
        keys = ["observation", "goal"]
        self.value = TensorDictModule(_GoalNet(obs_dim, 1, cfg, normalizer), keys, ["state_value"])
        if cfg.variant == "discrete":
            self.actor = ProbabilisticActor(
                TensorDictModule(_GoalNet(obs_dim, num_plays, cfg, normalizer), keys, ["logits"]),
                in_keys=["logits"], out_keys=["action"], spec=OneHot(num_plays), distribution_class=OneHotCategorical)
            self.qvalue = TensorDictModule(_GoalNet(obs_dim, num_plays, cfg, normalizer), keys,
                                           ["state_action_value"])
            self.loss = DiscreteIQLLoss(self.actor, self.qvalue, self.value, action_space="one-hot",
                                        expectile=cfg.expectile, temperature=cfg.temperature)
        else:
            if play_weights is None or play_weights.shape[0] != num_plays:
                raise ValueError(f"the continuous Psi needs play_weights [{num_plays}, M], got "
                                 f"{None if play_weights is None else tuple(play_weights.shape)}")
            M = play_weights.shape[1]
            self.register_buffer("play_weights", play_weights.detach().clone().float())
            self.actor = ProbabilisticActor(
                TensorDictModule(_GoalGaussian(obs_dim, M, cfg, normalizer), keys, ["loc", "scale"]),
                in_keys=["loc", "scale"], out_keys=["action"], spec=Bounded(0.0, 1.0, (M,)),
                distribution_class=TanhNormal, distribution_kwargs=dict(low=0.0, high=1.0))
            self.qvalue = TensorDictModule(_GoalNet(obs_dim, 1, cfg, normalizer, extra=M), keys + ["action"],
                                           ["state_action_value"])
            self.loss = IQLLoss(self.actor, self.qvalue, self.value, expectile=cfg.expectile,
                                temperature=cfg.temperature)
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.updater = SoftUpdate(self.loss, tau=cfg.tau)

    def __reduce__(self):
        """Pickled as its constructor's arguments and its state (TorchRL's loss holds vmapped functions, which do
        not pickle), so a trained Psi reaches the scenario evaluation's worker processes; rebuilt on its device,
        in its training mode (a copy, ``copy.deepcopy`` too, rebuilds it the same way)."""
        device = next(self.parameters()).device
        return _rebuild_psi, (self._init_args, self.state_dict(), self.training, str(device))

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """The played play as the ``action`` IQL reads: one-hot, or the play's weight vector."""
        index = batch.get("play_index").long()
        if self.variant == "discrete":
            batch.set("action", nn.functional.one_hot(index, self.num_plays).to(torch.long))
        else:
            batch.set("action", self.play_weights[index])
        return batch

    def loss_fn(self, batch: TensorDictBase) -> TensorDictBase:
        """IQL's losses on ``batch`` and, with ``conservative`` > 0, ``loss_conservative``."""
        out = self.loss(self.prepare(batch))
        if self.conservative > 0:
            out.set("loss_conservative", self.conservative * self.conservative_term(batch))
        return out

    def conservative_term(self, batch: TensorDictBase) -> torch.Tensor:
        """CQL's term over plays, on the Q networks the loss trains: logsumexp_p Q(s, g, p) - Q(s, g, data's play),
        summed over the Q copies (as IQL sums their TD losses) and averaged over the batch."""
        q = self._q_copies(self.loss.qvalue_network_params, batch.get("observation"), batch.get("goal"))
        index = batch.get("play_index").long()[..., None].expand(*q.shape[:-1], 1)
        return (torch.logsumexp(q, -1) - q.gather(-1, index).squeeze(-1)).sum(0).mean()

    def _q_copies(self, params: TensorDictBase, *inputs: torch.Tensor) -> torch.Tensor:
        """The Q network under each of the stacked parameter copies ``params``, stacked: [copies, ...]."""
        values = []
        for i in range(params.shape[0]):
            with params[i].to_module(self.qvalue):
                values.append(self.qvalue.module(*inputs))
        return torch.stack(values)

    def q_values(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Q(s, g, play) for every play, [..., N]: the minimum over IQL's target Q networks, the value its actor
        and value losses read.

        The loss trains its own stacked copies of the Q network's parameters (two of them), not ``self.qvalue``'s,
        which stay at their initial values: they are loaded into the network for each evaluation.
        """
        if self.variant == "discrete":
            inputs = (observation, goal)
        else:
            N, batch = self.num_plays, observation.shape[:-1]
            inputs = (observation.unsqueeze(-2).expand(*batch, N, observation.shape[-1]),
                      goal.unsqueeze(-2).expand(*batch, N, goal.shape[-1]),
                      self.play_weights.expand(*batch, *self.play_weights.shape))
        q = self._q_copies(self.loss.target_qvalue_network_params, *inputs).min(0).values
        return q if self.variant == "discrete" else q.squeeze(-1)

    def play_logits(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The logits over plays of IQL's own policy, [..., N] (discrete variant): advantage-weighted regression
        fitted on the data's plays only, where argmax Q also ranks plays by values nothing trained."""
        if self.variant != "discrete":
            raise ValueError("play_logits needs the discrete Psi (psi.variant = 'discrete')")
        inputs = TensorDict(observation=observation, goal=goal, batch_size=observation.shape[:-1])
        return self.actor.get_dist_params(inputs).get("logits")

    @torch.no_grad()
    def distance_value(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """V(s, g): higher is nearer the goal."""
        return self.value.module(observation, goal).squeeze(-1)


def _rebuild_psi(args: tuple, state: dict, training: bool, device: str = "cpu") -> Psi:
    with torch.random.fork_rng(devices=[]):  # the initial weights, overwritten below, draw nothing of the caller's
        psi = Psi(*args).to(device)
    psi.load_state_dict(state)
    return psi.train(training)
