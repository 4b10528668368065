"""Acting with a playbook: a play selector (play BC), a scheduler that holds a play for H steps, the composite.

:class:`PlayBC` is a classifier over play indices (App. I, K), optionally conditioned on a task id or a goal
observation. :class:`PlayScheduler` keeps the acting state in the tensordict, the way TorchRL's recurrent
modules do, so collectors carry it across steps and reset it at episode starts:

* asks its selector for a play (any module writing ``play_logits`` or ``play_index``: play BC today, goal-conditioned
  selectors and planners next) when ``play_steps_left`` is absent or 0 (every episode start, then every H steps);
* writes ``play_index`` / ``play_weights`` (the play used now) and ``("next", "play_index")``,
  ``("next", "play_steps_left")`` (the state of the next step);
* with ``context=C`` (for planners whose model reads earlier transitions), also keeps the last C choices:
  ``context_observation`` [..., C, D] (the state each was made in), ``context_play`` [..., C] and
  ``context_length`` [..., 1] (how many of the C, right-aligned, are real), passed to the selector.

:func:`make_playbook_policy` wires selector, scheduler and composite into one ``ProbabilisticActor``;
``policy.make_tensordict_primer()`` gives the ``TensorDictPrimer`` a TorchRL env needs to carry the state.
"""
from __future__ import annotations

import warnings
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_playbook.modules.encoders import mlp

PLAY_LOGITS = "play_logits"
"""key of a selector's logits over the plays"""
PLAY_INDEX = "play_index"
"""key of the play in use (and of a selector's direct choice)"""
CONTEXT_KEYS = ("context_observation", "context_play", "context_length")
"""keys of the earlier choices a :class:`PlayScheduler` with ``context`` keeps for its selector"""


class PlayBC(nn.Module):
    """logits over N plays from a (normalized) state, optionally with a task id or goal state."""

    def __init__(self, obs_dim: int, num_plays: int, *, num_tasks: int = 0, goal_dim: int = 0, hidden: int = 256,
                 depth: int = 2, normalizer: Optional[nn.Module] = None):
        super().__init__()
        self.num_tasks, self.goal_dim = num_tasks, goal_dim
        self.normalizer = normalizer
        self.net = mlp(obs_dim + num_tasks + goal_dim, num_plays, hidden, depth)

    def forward(self, observation: torch.Tensor, task: Optional[torch.Tensor] = None,
                goal: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``observation`` [..., D]; ``task`` [...] ids if task-conditioned; ``goal`` [..., D] if goal-conditioned."""
        if self.num_tasks and task is None:
            raise ValueError("this selector is task-conditioned: pass task (ids in 0..num_tasks-1)")
        if self.goal_dim and goal is None:
            raise ValueError("this selector is goal-conditioned: pass goal")
        x = [self.normalizer(observation) if self.normalizer is not None else observation]
        if self.num_tasks:
            x.append(nn.functional.one_hot(task.reshape(observation.shape[:-1]).long(), self.num_tasks).float())
        if self.goal_dim:
            x.append(self.normalizer(goal) if self.normalizer is not None else goal)
        return self.net(torch.cat(x, -1))

    def goal_logits(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``self(observation, goal=goal)``: the ``policy(states, goals)`` the planners take as a proposal."""
        return self(observation, goal=goal)

    def td_module(self, task: Optional[int] = None) -> TensorDictModule:
        """``observation`` (``task``, ``goal`` when conditioned on them) -> ``play_logits``.

        ``task``: for a task-conditioned selector, act always for this task id (no ``task`` key needed).
        """
        if task is not None:
            if not self.num_tasks:
                raise ValueError("task= is for task-conditioned selectors (num_tasks > 0)")
            return TensorDictModule(_FixedTask(self, task), in_keys=["observation"], out_keys=[PLAY_LOGITS])
        in_keys = {"observation": "observation"}
        if self.num_tasks:
            in_keys["task"] = "task"
        if self.goal_dim:
            in_keys["goal"] = "goal"
        return TensorDictModule(self, in_keys=in_keys, out_keys=[PLAY_LOGITS])


class _FixedTask(nn.Module):
    def __init__(self, bc: PlayBC, task: int):
        super().__init__()
        self.bc, self.task = bc, task

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.bc(observation, task=torch.full(observation.shape[:-1], self.task, device=observation.device))


class PlayScheduler(TensorDictModuleBase):
    """Choose a play with ``selector`` every ``horizon`` steps and hold it in between.

    The selector contract: a ``TensorDictModule`` whose ``out_keys`` hold ``play_logits`` ([..., N]: in
    ``ExplorationType.RANDOM`` the play is sampled from them, otherwise it is their argmax) or ``play_index``
    ([...] long: the play itself, e.g. a planner's choice). It is called on a copy of the tensordict, only when
    some env needs a new play, and only its output for those envs is used.

    The held play lives in the tensordict: without the primer (``policy.make_tensordict_primer()``) every call
    chooses a new play, which is warned about once. A collected batch keeps ``play_steps_left`` 0 at the steps a
    play was chosen, so running the policy on it again (a log-probability recomputed for on-policy learning)
    chooses again there: read the acted plays from its ``play_index`` instead.
    """

    def __init__(self, selector: TensorDictModuleBase, plays, horizon: int, context: int = 0,
                 obs_dim: Optional[int] = None):
        super().__init__()
        if PLAY_LOGITS in selector.out_keys:
            self.choice_key = PLAY_LOGITS
        elif PLAY_INDEX in selector.out_keys:
            self.choice_key = PLAY_INDEX
        else:
            raise ValueError(f"a play selector must write {PLAY_LOGITS!r} or {PLAY_INDEX!r}; its out_keys are "
                             f"{selector.out_keys}")
        if context < 0 or (context and not obs_dim):
            raise ValueError(f"context must be >= 0 and needs obs_dim, got context={context}, obs_dim={obs_dim}")
        if not context and any(k in selector.in_keys for k in CONTEXT_KEYS):
            raise ValueError(f"the selector reads {CONTEXT_KEYS}: give the scheduler context >= 1")
        self.selector = selector
        self.plays = plays
        self.horizon = horizon
        self.context, self.obs_dim = context, obs_dim
        self._warned = False
        extra = list(CONTEXT_KEYS) if context else []
        self.in_keys = list(dict.fromkeys(list(selector.in_keys) + [PLAY_INDEX, "play_steps_left"] + extra))
        self.out_keys = [PLAY_INDEX, "play_weights", ("next", PLAY_INDEX), ("next", "play_steps_left")] + [
            ("next", k) for k in extra]

    def _choose(self, tensordict: TensorDictBase) -> torch.Tensor:
        out = self.selector(tensordict.clone(False))
        if self.choice_key == PLAY_INDEX:
            return out.get(PLAY_INDEX).long()
        logits = out.get(PLAY_LOGITS)
        if exploration_type() == ExplorationType.RANDOM:
            return torch.distributions.Categorical(logits=logits).sample()
        return logits.argmax(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.get("observation").shape[:-1]
        device = tensordict.get("observation").device
        index = tensordict.get(PLAY_INDEX, None)
        left = tensordict.get("play_steps_left", None)
        index = torch.zeros(shape, dtype=torch.long, device=device) if index is None else index.reshape(shape).long()
        if left is None and not self._warned:
            self._warned = True
            warnings.warn("PlayScheduler: no play_steps_left in the tensordict, so this call chooses a new play for "
                          "every env; in a rollout, add policy.make_tensordict_primer() to the env to hold plays",
                          stacklevel=2)
        left = torch.zeros(shape, dtype=torch.long, device=device) if left is None else left.reshape(shape).long()
        new = left <= 0
        if self.context:
            context = self._context(tensordict, shape, device)
        if new.any():
            chosen = self._choose(tensordict).reshape(shape)
            index = torch.where(new, chosen, index)
            left = torch.where(new, torch.full_like(left, self.horizon), left)
            if self.context:
                context = self._remember(tensordict.get("observation"), chosen, new, *context)
        if self.context:
            for key, value in zip(CONTEXT_KEYS, context):
                tensordict.set(("next", key), value)
        tensordict.set(PLAY_INDEX, index)
        tensordict.set("play_weights", self.plays.weights_from_index(index))
        tensordict.set(("next", PLAY_INDEX), index)
        tensordict.set(("next", "play_steps_left"), (left - 1).unsqueeze(-1))
        return tensordict

    def _context(self, tensordict: TensorDictBase, shape, device) -> tuple[torch.Tensor, ...]:
        """The kept choices (zeros where absent), also set in ``tensordict`` for the selector to read."""
        C, D = self.context, self.obs_dim
        blank = dict(context_observation=lambda: torch.zeros(*shape, C, D, device=device),
                     context_play=lambda: torch.zeros(*shape, C, dtype=torch.long, device=device),
                     context_length=lambda: torch.zeros(*shape, 1, dtype=torch.long, device=device))
        out = []
        for key in CONTEXT_KEYS:
            value = tensordict.get(key, None)
            value = blank[key]() if value is None else value
            tensordict.set(key, value)
            out.append(value)
        return tuple(out)

    def _remember(self, observation, chosen, new, obs, play, length) -> tuple[torch.Tensor, ...]:
        """Shift the new choices (the state they were made in, the play) in where ``new``."""
        shifted_obs = torch.cat([obs[..., 1:, :], observation[..., None, : self.obs_dim]], -2)
        shifted_play = torch.cat([play[..., 1:], chosen[..., None]], -1)
        obs = torch.where(new[..., None, None], shifted_obs, obs)
        play = torch.where(new[..., None], shifted_play, play)
        length = torch.where(new[..., None], (length + 1).clamp_max(self.context), length)
        return obs, play, length

    def primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` that puts zeroed ``play_index`` / ``play_steps_left`` (and the context) in every
        reset."""
        specs = dict(play_index=Unbounded(shape=(), dtype=torch.long),
                     play_steps_left=Unbounded(shape=(1,), dtype=torch.long))
        if self.context:
            specs.update(context_observation=Unbounded(shape=(self.context, self.obs_dim)),
                         context_play=Unbounded(shape=(self.context,), dtype=torch.long),
                         context_length=Unbounded(shape=(1,), dtype=torch.long))
        return TensorDictPrimer(
            Composite(**specs),
            default_value=0,
            expand_specs=True,
        )


def make_playbook_policy(playbook, selector: TensorDictModule, spec=None, replan_every: int | None = None,
                         context: int = 0):
    """The Playbook+BC policy: a ``ProbabilisticActor`` for TorchRL envs and collectors.

    Args:
        playbook: a trained :class:`~torchrl_playbook.modules.Playbook`.
        selector: a module writing ``play_logits`` or ``play_index`` (e.g. ``PlayBC.td_module()``; see
            :class:`PlayScheduler`).
        spec: the env's action spec (actions are projected into its bounds).
        replan_every: steps a chosen play is held; default the playbook's window ``H``. Other values are for
            diagnostics (a selector trained on state-play data has seen states every ``H`` steps only).
        context: earlier choices kept for the selector (:class:`PlayScheduler`), for planners that read them.

    Use ``env = TransformedEnv(env, policy.make_tensordict_primer())`` so the env carries the play state.
    """
    if replan_every is None:
        replan_every = playbook.horizon
    if not isinstance(replan_every, int) or replan_every < 1:
        raise ValueError(f"replan_every must be a positive int, got {replan_every!r}")
    scheduler = PlayScheduler(selector, playbook.plays, replan_every, context=context,
                              obs_dim=playbook.config.obs_dim)
    actor = playbook.composite_actor(spec=spec, module=scheduler)
    actor.make_tensordict_primer = scheduler.primer
    return actor
