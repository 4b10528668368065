"""TT+IQL, the paper's raw-action planning baseline (Table 2): a trajectory transformer over discretized (state,
action) steps, planned with beam search toward a goal and scored by goal-conditioned IQL's value.

The model is Delta's (:mod:`torchrl_playbook.planning.delta`: the same GPT, key-value cache and equal-count
discretizer) with a step of ``D`` state tokens followed by ``A`` action tokens, every dimension in ``bins`` bins,
instead of a state followed by one play token. The planner (:class:`TTBeamPlanner`) imagines ``horizon`` steps
from ``roots`` copies of the current state (``width`` by default, as the trajectory transformer's ``beam_plan``),
every beam sampling ``expansion`` actions and then the next state, keeps the ``width`` best by the value
``V(s, g)`` of their newest state (or the best along the sequence), and returns the best sequence's actions.
:class:`TTPolicy` is the TorchRL policy: it executes the first ``replan_every`` of them before planning again (1 is
the trajectory transformer's own receding horizon).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal, Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_playbook.checks import FieldError, positive, run_checks
from torchrl_playbook.planning.delta import (Delta, DeltaConfig, QuantileDiscretizer, expand_cache, reorder_cache,
                                             root_copies)


@dataclass
class TTPlanConfig:
    """TT+IQL's beam search over raw actions."""

    width: int = 64
    expansion: int = 2
    horizon: int = 5
    """steps imagined ahead"""
    roots: Optional[int] = None
    """copies of the current state the search starts from (None: ``width``; 1: a single root, whose ``expansion``
    sampled actions are then the only first actions, as in the tables measured before this option)"""
    replan_every: int = 5
    """steps executed from a plan before the next (at most ``horizon``; 1: plan at every step)"""
    score: Literal["last", "max"] = "last"
    """V(s, g) of a sequence's newest state, or the best V along it"""
    states: Literal["sample", "likeliest"] = "sample"
    """how an imagined state is drawn from Delta, token by token: sampled, or each dimension's likeliest bin given
    those before it (the trajectory transformer's default, ``k_obs`` 1; not measured here yet)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "width", "expansion", "horizon", "replan_every")
        if self.roots is not None:
            positive(self, "roots")
        if self.replan_every > self.horizon:
            raise FieldError(self, "replan_every", f"must be <= horizon ({self.horizon}), got {self.replan_every}")


class TrajectoryModel(Delta):
    """The trajectory transformer: a step is the state's ``D`` tokens, then the action's ``A``; position ``d`` of a
    step takes bin ids ``d * bins ..`` of its own dimension (Delta's per-position heads, all ``bins`` wide)."""

    def __init__(self, discretizer: QuantileDiscretizer, action_discretizer: QuantileDiscretizer,
                 cfg: Optional[DeltaConfig] = None):
        cfg = cfg or DeltaConfig()
        if action_discretizer.bins != cfg.bins or discretizer.bins != cfg.bins:
            raise ValueError(f"both discretizers need the config's {cfg.bins} bins")
        D, A = discretizer.inner.shape[0], action_discretizer.inner.shape[0]
        super().__init__(discretizer, 0, cfg, allowed=torch.ones(D + A, cfg.bins, dtype=torch.bool))
        self.action_discretizer, self.action_dim = action_discretizer, A

    @classmethod
    def fit(cls, states: torch.Tensor, actions: torch.Tensor, cfg: Optional[DeltaConfig] = None
            ) -> "TrajectoryModel":
        """Discretizers fitted on states [N, D] and actions [N, A]."""
        cfg = cfg or DeltaConfig()
        return cls(QuantileDiscretizer(states, cfg.bins), QuantileDiscretizer(actions, cfg.bins), cfg)

    def action_tokens(self, actions: torch.Tensor) -> torch.Tensor:
        """[..., A] -> [..., A] token ids."""
        offsets = (self.obs_dim + torch.arange(self.action_dim, device=actions.device)) * self.cfg.bins
        return self.action_discretizer.encode(actions) + offsets

    def decode_action(self, tokens: torch.Tensor) -> torch.Tensor:
        offsets = (self.obs_dim + torch.arange(self.action_dim, device=tokens.device)) * self.cfg.bins
        return self.action_discretizer.decode(tokens - offsets)

    def sequence_tokens(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[B, L, D] states, [B, L, A] actions -> [B, L * (D + A)] ids (what :meth:`Delta.loss` trains on)."""
        tok = torch.cat([self.state_tokens(states), self.action_tokens(actions)], -1)
        return tok.reshape(tok.shape[0], -1)


class TTBeamPlanner(nn.Module):
    """Beam search over raw actions with a :class:`TrajectoryModel`; ``value(states [B, D], goals [B, D]) -> [B]``
    scores the imagined states (GC-IQL's V: :class:`torchrl_playbook.pipeline.plan.GoalValue`)."""

    def __init__(self, model: TrajectoryModel, value: Callable, cfg: Optional[TTPlanConfig] = None, generator=None):
        super().__init__()
        self.model, self.value, self.cfg, self.generator = model, value, cfg or TTPlanConfig(), generator
        if self.cfg.horizon + 1 > model.max_transitions():
            raise ValueError(f"a horizon of {self.cfg.horizon} steps needs {self.cfg.horizon + 1} steps of context; "
                             f"the model attends to {model.max_transitions()}")

    @torch.no_grad()
    def plan(self, state: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """From one state [D] toward one goal [D]: the best sequence's actions [horizon, A] and its imagined states
        [horizon + 1, D]."""
        cfg, model, D, A = self.cfg, self.model, self.model.obs_dim, self.model.action_dim
        logits, cache = model.start(model.state_tokens(state[None]))
        roots = cfg.roots or cfg.width
        logits, cache = root_copies(logits, cache, roots)
        pos = D
        actions, states = state.new_zeros(roots, 0, A), state[None, None].expand(roots, 1, D)
        best_along = torch.full((roots,), -float("inf"))
        for _ in range(cfg.horizon):
            parent = torch.arange(logits.shape[0]).repeat_interleave(cfg.expansion)
            cache, logits = expand_cache(cache, cfg.expansion), logits[parent]
            a_tok, logits, cache = model.sample_tokens(logits, cache, pos, A, self.generator)
            s_tok, logits, cache = model.sample_tokens(logits, cache, pos + A, D, self.generator,
                                                       likeliest=cfg.states == "likeliest")
            pos += A + D
            new_state = model.decode_state(s_tok)
            actions = torch.cat([actions[parent], model.decode_action(a_tok)[:, None]], 1)
            states = torch.cat([states[parent], new_state[:, None]], 1)
            value = self.value(new_state, goal[None].expand(len(new_state), D))
            best_along = torch.maximum(best_along[parent], value)
            score = value if cfg.score == "last" else best_along
            keep = torch.topk(score, min(cfg.width, len(score))).indices
            cache, logits = reorder_cache(cache, keep), logits[keep]
            actions, states, best_along, final = actions[keep], states[keep], best_along[keep], score[keep]
        best = int(final.argmax())
        return actions[best], states[best]


class TTPolicy(TensorDictModuleBase):
    """A TorchRL policy (``observation``, ``goal`` -> ``action``) that plans with :class:`TTBeamPlanner` and
    executes the first ``replan_every`` actions of each plan. The plan in use is carried by the env
    (``tt_plan``, ``tt_steps_left``; ``make_tensordict_primer()`` zeroes them at every reset)."""

    def __init__(self, planner: TTBeamPlanner):
        super().__init__()
        self.planner = planner
        self.steps, self.action_dim = planner.cfg.replan_every, planner.model.action_dim
        self.in_keys = ["observation", "goal", "tt_plan", "tt_steps_left"]
        self.out_keys = ["action", ("next", "tt_plan"), ("next", "tt_steps_left")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, goal = tensordict.get("observation"), tensordict.get("goal")
        shape, D, R, A = obs.shape[:-1], self.planner.model.obs_dim, self.steps, self.action_dim
        plan = tensordict.get("tt_plan", None)
        left = tensordict.get("tt_steps_left", None)
        plan = obs.new_zeros(*shape, R, A) if plan is None else plan.reshape(*shape, R, A).clone()
        left = torch.zeros(*shape, dtype=torch.long) if left is None else left.reshape(shape).long().clone()
        flat_plan, flat_left = plan.reshape(-1, R, A), left.reshape(-1)
        flat_obs, flat_goal = obs.reshape(-1, obs.shape[-1]), goal.reshape(-1, goal.shape[-1])
        for i in torch.nonzero(flat_left <= 0).flatten().tolist():
            flat_plan[i] = self.planner.plan(flat_obs[i, :D], flat_goal[i, :D])[0][:R]
            flat_left[i] = R
        action = flat_plan[torch.arange(len(flat_left)), R - flat_left].reshape(*shape, A)
        tensordict.set("action", action)
        tensordict.set(("next", "tt_plan"), plan)
        tensordict.set(("next", "tt_steps_left"), (left - 1).unsqueeze(-1))
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        specs = Composite(tt_plan=Unbounded(shape=(self.steps, self.action_dim)),
                          tt_steps_left=Unbounded(shape=(1,), dtype=torch.long))
        return TensorDictPrimer(specs, default_value=0, expand_specs=True)
