"""Beam search over plays (sec. 5.1, App. D.1): imagine state-play futures with Delta, score them with Psi,
execute the first play of the best one.

The search starts from ``roots`` copies of the current state (``width`` by default, as the trajectory
transformer's ``beam_plan`` repeats its input ``beam_width`` times). Every beam samples ``expansion`` plays from
Delta, then Delta samples the next state of each candidate; candidates are scored by Psi at their newest state and
the best ``width`` are kept; after ``horizon`` plays the best sequence's first play is returned. With one root
(``roots=1``) every sequence descends from the ``expansion`` plays sampled at the current state, so the executed
play is one of those few, and the beams reach ``width`` only after log2(width) plays. All beams run as one batch
through the transformer, with its key-value cache reordered as beams are pruned. Scores (``score``):

* ``"last"``: max over plays of Q(s_last, g, .) at the last imagined state (the paper's text: the distance between
  a plan's last state and the goal);
* ``"max"``: the best such value along the imagined sequence;
* ``"first"``: Q(s_t, g, play_0) of the current state and the first play (the official code). A sequence's score
  is then fixed by its first play, so the executed play is the best by Q of the ``roots`` x ``expansion`` plays
  sampled from Delta at the current state, whatever the horizon: Q-greedy among Delta's proposals, the imagined
  futures unused for the choice.

A state's value (``value``, for ``"last"`` and ``"max"``): ``"max_q"``, max over plays of Q(s, g, .), or ``"v"``,
IQL's V(s, g), the expectile of Q over the plays the data took (no play the data never took in such a state
enters it; ``state_value`` passed to the planner).

Proposals (``proposal``): the plays each beam expands are sampled from Delta's play probabilities (the paper's), or
from a goal-conditioned play policy's at the beam's newest state (``"policy"``: Playbook+GCBC, passed as
``policy(states, goals) -> logits``), so the search refines what that policy would do.

Context (the official code's: the last 2 transitions; the paper does not say): the earlier (state, play) choices of the episode, which the play
scheduler keeps in the tensordict (``PlayScheduler(context=...)``; :func:`~torchrl_playbook.pipeline.selector_policy`
sets it), go before the current state, as many as Delta's block leaves room for beside the horizon.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_playbook.checks import FieldError, positive, run_checks
from torchrl_playbook.modules.policy import CONTEXT_KEYS, PLAY_INDEX
from torchrl_playbook.planning.delta import Delta, expand_cache, reorder_cache, root_copies


@dataclass
class BeamConfig:
    """Beam search settings (App. D.1: 64 beams, 8 plays ahead in the paper; the issue's 5 here)."""

    width: int = 64
    expansion: int = 2
    horizon: int = 5
    """plays imagined ahead"""
    roots: Optional[int] = None
    """copies of the current state the search starts from (None: ``width``; 1: a single root, whose ``expansion``
    samples are then the only candidates for the executed play, as in the tables measured before this option)"""
    score: Literal["last", "max", "first"] = "last"
    """how a sequence is scored by Psi (module docstring)"""
    value: Literal["max_q", "v"] = "max_q"
    """a state's value toward the goal: max over plays of Psi's Q, or IQL's V (module docstring)"""
    context: int = 2
    """earlier transitions given to Delta before the current state (fewer where Delta's block is shorter than
    context + horizon + 1 transitions)"""
    proposal: Literal["delta", "policy"] = "delta"
    """where expanded plays are sampled from: Delta's play probabilities, or the goal-conditioned play policy's
    (Playbook+GCBC)"""
    states: Literal["sample", "likeliest"] = "sample"
    """how an imagined state is drawn from Delta, token by token: sampled, or each dimension's likeliest bin given
    those before it (the trajectory transformer's default, ``k_obs`` 1; not measured here yet)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "width", "expansion", "horizon")
        if self.roots is not None:
            positive(self, "roots")
        if self.context < 0:
            raise FieldError(self, "context", f"must be >= 0, got {self.context}")


class BeamSearchPlanner(nn.Module):
    """A play selector (``observation``, ``goal`` -> ``play_index``) planning with ``delta`` and ``q_values``.

    ``q_values(states [B, D], goals [B, D]) -> [B, N]`` is Psi's Q (:meth:`PsiGreedy.q_values`); ``policy(states,
    goals) -> [B, N]`` logits, the proposal of ``cfg.proposal = "policy"``; ``state_value(states, goals) -> [B]``
    is Psi's V (:meth:`~torchrl_playbook.objectives.Psi.distance_value`), the state value of ``cfg.value = "v"``.
    """

    def __init__(self, delta: Delta, q_values, cfg: Optional[BeamConfig] = None, generator=None, policy=None,
                 state_value=None):
        super().__init__()
        self.delta, self.q_values, self.cfg, self.generator = delta, q_values, cfg or BeamConfig(), generator
        if self.cfg.proposal == "policy" and policy is None:
            raise ValueError("beam.proposal = 'policy' needs the goal-conditioned play policy (Playbook+GCBC)")
        if self.cfg.value == "v" and state_value is None:
            raise ValueError("beam.value = 'v' needs Psi's state value V(s, g) (state_value=psi.distance_value)")
        self.policy, self.state_value = policy, state_value
        if self.cfg.horizon + 1 > delta.max_transitions():
            raise ValueError(f"a horizon of {self.cfg.horizon} plays needs {self.cfg.horizon + 1} transitions; Delta "
                             f"attends to {delta.max_transitions()}")
        self.context = min(self.cfg.context, delta.max_transitions() - self.cfg.horizon - 1)
        """earlier transitions used (the config's, as far as Delta's block allows)"""

    def _value(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        if self.cfg.value == "v":
            return self.state_value(states, goals)
        return self.q_values(states, goals).max(-1).values

    @torch.no_grad()
    def plan(self, state: torch.Tensor, goal: torch.Tensor, context: Optional[tuple[torch.Tensor, torch.Tensor]] = None
             ) -> tuple[int, torch.Tensor, torch.Tensor]:
        """Plan from one state [D] toward one goal [D], after the earlier transitions ``context`` (states [C, D],
        plays [C], oldest first; at most :attr:`context` of them are used); returns the first play, the best
        sequence's plays [P] and its imagined states [P + 1, D]."""
        cfg, delta, D, S = self.cfg, self.delta, self.delta.obs_dim, self.delta.state_dim  # tokens, state size
        tokens = delta.state_tokens(state[None])
        if context is not None and self.context and len(context[1]):
            past_states, past_plays = context[0][-self.context:], context[1][-self.context:]
            tokens = torch.cat([delta.sequence_tokens(past_states[None], past_plays[None]), tokens], 1)
        logits, cache = delta.start(tokens)
        roots = cfg.roots or cfg.width
        logits, cache = root_copies(logits, cache, roots)
        pos = tokens.shape[1]  # position of the next token (a play)
        states = state[None, None].expand(roots, 1, S)  # [beams, t, S]
        plays = torch.zeros(roots, 0, dtype=torch.long)
        best_along = torch.full((roots,), -float("inf"))
        first_score = None
        for p in range(cfg.horizon):
            beams = logits.shape[0]
            if cfg.proposal == "policy":
                probs = torch.softmax(self.policy(states[:, -1], goal[None].expand(beams, S)), -1)
            else:
                probs = torch.softmax(logits, -1)[:, :delta.num_plays]
            k = min(cfg.expansion, delta.num_plays)
            chosen = torch.multinomial(probs, k, replacement=False, generator=self.generator)  # [beams, k]
            # a row with fewer than k plays of nonzero probability gets zero-probability picks from multinomial
            # (a sharp softmax underflows): those beams expand the row's likeliest play again instead
            chosen = torch.where(probs.gather(1, chosen) > 0, chosen, probs.argmax(-1, keepdim=True))
            parent = torch.arange(beams).repeat_interleave(k)
            play = chosen.reshape(-1)
            cache = expand_cache(cache, k)
            plays = torch.cat([plays[parent], play[:, None]], 1)
            states, best_along = states[parent], best_along[parent]
            if p == 0:
                q0 = self.q_values(state[None].expand(len(play), S), goal[None].expand(len(play), S))
                first_score = q0.gather(1, play[:, None])[:, 0]
            elif first_score is not None:
                first_score = first_score[parent]
            logits, cache = delta.step(delta.play_token(play), cache, pos)
            tok, logits, cache = delta.sample_state(logits, cache, pos + 1, self.generator,
                                                    likeliest=cfg.states == "likeliest")
            pos += 1 + D
            new_state = delta.decode_state(tok)
            states = torch.cat([states, new_state[:, None]], 1)
            value = self._value(new_state, goal[None].expand(len(new_state), S))
            best_along = torch.maximum(best_along, value)
            score = {"last": value, "max": best_along, "first": first_score}[cfg.score]
            keep = torch.topk(score, min(cfg.width, len(score))).indices
            cache, logits = reorder_cache(cache, keep), logits[keep]
            plays, states, best_along, first_score = plays[keep], states[keep], best_along[keep], first_score[keep]
            final = score[keep]
        best = int(final.argmax())
        return int(plays[best, 0]), plays[best], states[best]

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, context_observation: Optional[torch.Tensor] = None,
                context_play: Optional[torch.Tensor] = None, context_length: Optional[torch.Tensor] = None
                ) -> torch.Tensor:
        D, batch = self.delta.state_dim, observation.shape[:-1]
        flat_obs, flat_goal = observation.reshape(-1, observation.shape[-1]), goal.reshape(-1, goal.shape[-1])
        out = []
        for i, (o, g) in enumerate(zip(flat_obs, flat_goal)):
            context = None
            if context_observation is not None:
                n = int(context_length.reshape(-1)[i])
                c_obs = context_observation.reshape(-1, *context_observation.shape[-2:])[i]
                c_play = context_play.reshape(-1, context_play.shape[-1])[i]
                context = (c_obs[len(c_obs) - n:, :D], c_play[len(c_play) - n:])
            out.append(self.plan(o[:D], g[:D], context)[0])
        return torch.tensor(out, dtype=torch.long, device=observation.device).reshape(batch)

    def td_module(self) -> TensorDictModule:
        """``observation``, ``goal`` (and the scheduler's context keys when :attr:`context` > 0) -> ``play_index``."""
        keys = ["observation", "goal"] + (list(CONTEXT_KEYS) if self.context else [])
        return TensorDictModule(self, in_keys=keys, out_keys=[PLAY_INDEX])
