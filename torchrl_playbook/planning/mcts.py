"""MCTS over one or more planning sets {Delta_i, Psi_i} (sec. 5.2, App. E): mixed play plans for an extended
playbook.

Each tree search walks from the root: at every node it picks a planning set (the least tried first, then by UCB
on the mean value below it), then a play of that set by PUCT with Delta_i's play probabilities at the node's
state as the prior (or, with ``prior="policy"``, a goal-conditioned play policy's, as AlphaZero's policy
network); an unexpanded (set, play) is expanded by sampling the next state from Delta_i, and the
walk stops there or at ``depth``. The leaf's value is Psi_i's distance to the goal, max over plays of
Q_i(s_leaf, g, .) (or, with ``value="v"``, IQL's V_i(s_leaf, g), which no play the data never took enters),
backed up along the path. With ``critic="last"`` every leaf is valued by the last set's Psi instead, whichever set
imagined it: each Psi_i is trained on its own data only, so a set whose Psi rates a goal it never saw as high as
the set that learned it wins the search on equal terms; one judge puts every set on one scale. With
``critic="gain"`` a leaf is valued by its own set's Psi less that Psi's value at the root: the progress each set's
Psi sees, which a Psi rating every state alike (as one may rate a goal it never saw) puts near zero. With
``normalize=True`` the values enter UCB and PUCT min-max normalized over those seen in the search so far
(MuZero's), so that values packed into a narrow range (Psi's max Q lies in 0.95-0.98 on the play table) weigh
against the exploration terms by their spread, not their scale. With ``goal_support`` a set is searched only
toward goals inside the box of the states its Psi was trained on (each dimension's range, widened by that share
of the range over every set's states): a Psi's value for a goal its data never reached is extrapolation (the
base's Psi rates a pressed button as near as any goal it saw), which no later set's value can outbid when the
values differ by less than UCB's exploration term. A goal inside no set's box is searched over every set. After
``iterations`` searches the plan follows, from the root, the child of highest mean value; its first play is
executed (as a global play index: set i's plays are numbered from its ``offset``, the order
:meth:`~torchrl_playbook.modules.Playbook.extend` gives them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal, Optional, Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_playbook.checks import FieldError, positive, run_checks
from torchrl_playbook.modules.policy import PLAY_INDEX


@dataclass
class MCTSConfig:
    """MCTS settings (the official code: 16 tree searches of depth 3)."""

    iterations: int = 16
    depth: int = 3
    c_puct: float = 1.0
    """weight of the prior term of PUCT"""
    prior: Literal["delta", "policy"] = "delta"
    """PUCT's prior over a set's plays: Delta's play probabilities, or a goal-conditioned play policy's
    (Playbook+GCBC; a planning set's ``policy``), as AlphaZero's policy network"""
    value: Literal["max_q", "v"] = "max_q"
    """a leaf's value toward the goal: max over plays of Psi_i's Q, or IQL's V_i (a planning set's
    ``state_value``)"""
    critic: Literal["own", "last", "gain"] = "own"
    """whose Psi values a leaf: the set whose Delta imagined it (App. E); the last set's for every leaf ("last":
    needs the last set's Psi over every set's plays, numbered from 0, as the newest set of an extended playbook is,
    its plays including every earlier step's); or the own set's less its value at the root ("gain")"""
    normalize: bool = False
    """min-max normalize the values inside the search (UCB over sets, PUCT over plays), as MuZero does"""
    states: Literal["sample", "likeliest"] = "sample"
    """how an imagined state is drawn from Delta, token by token: sampled, or each dimension's likeliest bin given
    those before it (the trajectory transformer's default, ``k_obs`` 1; not measured here yet)"""
    goal_support: Optional[float] = None
    """search a set only toward goals inside its Psi's data box (a planning set's ``state_low`` / ``state_high``),
    widened by this share of the range over every set (e.g. 0.05); None: every set toward every goal (App. E)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "iterations", "depth")
        if self.goal_support is not None and not (0 <= self.goal_support < math.inf):
            raise FieldError(self, "goal_support", f"must be finite and >= 0 (or None), got {self.goal_support!r}")


CRITIC_SUFFIX = {"own": "", "last": "_lastpsi", "gain": "_gain"}


def search_suffix(cfg: MCTSConfig, sets: int) -> str:
    """The suffix that names an evaluation by its search: ``critic`` and ``goal_support`` (over several sets; over
    one they search alike) and ``normalize`` (which weighs a single set's values against PUCT's prior too); "" for
    the paper's."""
    support = f"_support{cfg.goal_support:g}" if cfg.goal_support is not None and sets > 1 else ""
    return (CRITIC_SUFFIX[cfg.critic] if sets > 1 else "") + support + ("_norm" if cfg.normalize else "")


@dataclass
class PlanningSet:
    """One {Delta, Psi} pair: ``q_values(states, goals) -> [B, N_i]`` over its own plays, numbered from ``offset``
    in the playbook; ``policy(states, goals) -> [B, N_i]`` logits, the prior of ``MCTSConfig.prior = "policy"``;
    ``state_value(states, goals) -> [B]``, Psi_i's V, the leaf value of ``MCTSConfig.value = "v"``;
    ``state_low`` / ``state_high`` [D], the per-dimension range of the states Psi_i was trained on (its goals'
    support), for ``MCTSConfig.goal_support``."""

    delta: object
    q_values: Callable
    offset: int = 0
    policy: Optional[Callable] = None
    state_value: Optional[Callable] = None
    state_low: Optional[torch.Tensor] = None
    state_high: Optional[torch.Tensor] = None


@dataclass
class _Node:
    state: torch.Tensor
    visits: int = 0
    value_sum: float = 0.0
    children: dict = field(default_factory=dict)  # (set, play) -> _Node
    priors: dict = field(default_factory=dict)  # set -> [N_i] play probabilities
    set_visits: dict = field(default_factory=dict)
    set_values: dict = field(default_factory=dict)

    @property
    def value(self) -> float:
        return self.value_sum / self.visits if self.visits else -math.inf


class MCTSPlanner(nn.Module):
    """A play selector (``observation``, ``goal`` -> ``play_index``) searching over ``sets``."""

    def __init__(self, sets: Sequence[PlanningSet], cfg: Optional[MCTSConfig] = None, generator=None):
        super().__init__()
        if not sets:
            raise ValueError("MCTS needs at least one planning set")
        self.sets, self.cfg, self.generator = list(sets), cfg or MCTSConfig(), generator
        if self.cfg.prior == "policy" and any(s.policy is None for s in self.sets):
            raise ValueError("mcts.prior = 'policy' needs every planning set's goal-conditioned play policy")
        if self.cfg.value == "v" and any(s.state_value is None for s in self.sets):
            raise ValueError("mcts.value = 'v' needs every planning set's state value V(s, g) (state_value=)")
        if self.cfg.critic == "last" and self.sets[-1].offset != 0:
            raise ValueError("mcts.critic = 'last' needs the last planning set over every play, numbered from 0 "
                             f"(its offset is {self.sets[-1].offset})")
        if (self.cfg.goal_support is not None and len(self.sets) > 1
                and any(s.state_low is None or s.state_high is None for s in self.sets)):
            raise ValueError("mcts.goal_support over several planning sets needs every set's state range "
                             "(state_low=, state_high=)")
        self._searched = list(range(len(self.sets)))  # the sets a search considers (goal_support)

    def supporting_sets(self, goal: torch.Tensor) -> list[int]:
        """The sets searched toward ``goal`` [D]: with ``goal_support``, those whose state box (widened by that share
        of the range over every set) holds the goal, or every set when none does; else every set."""
        every = list(range(len(self.sets)))
        if self.cfg.goal_support is None or len(self.sets) == 1:
            return every
        low = torch.stack([s.state_low for s in self.sets]).to(goal)
        high = torch.stack([s.state_high for s in self.sets]).to(goal)
        if goal.shape != low.shape[1:]:
            raise ValueError(f"a goal of shape {tuple(goal.shape)} against planning sets' state ranges of "
                             f"{tuple(low.shape[1:])}")
        margin = self.cfg.goal_support * (high.max(0).values - low.min(0).values)
        inside = ((goal >= low - margin) & (goal <= high + margin)).all(-1)
        return [i for i in every if inside[i]] or every

    def _prior(self, node: _Node, i: int, goal: torch.Tensor) -> torch.Tensor:
        if i not in node.priors:
            delta = self.sets[i].delta
            if self.cfg.prior == "policy":
                node.priors[i] = torch.softmax(self.sets[i].policy(node.state[None], goal[None]), -1)[0]
            else:
                logits, _ = delta.start(delta.state_tokens(node.state[None]))
                node.priors[i] = torch.softmax(logits, -1)[0, :delta.num_plays]
        return node.priors[i]

    def _expand(self, node: _Node, i: int, play: int) -> _Node:
        delta = self.sets[i].delta
        D = delta.obs_dim  # tokens per state
        _, cache = delta.start(delta.state_tokens(node.state[None]))
        logits, cache = delta.step(delta.play_token(torch.tensor([play])), cache, D)
        tok, _, _ = delta.sample_state(logits, cache, D + 1, self.generator, likeliest=self.cfg.states == "likeliest")
        return _Node(delta.decode_state(tok)[0])

    def _choose_set(self, node: _Node) -> int:
        untried = [i for i in self._searched if node.set_visits.get(i, 0) == 0]
        if untried:
            return untried[0]
        total = sum(node.set_visits.values())
        return max(self._searched, key=lambda i: self._scaled(node.set_values[i] / node.set_visits[i])
                   + math.sqrt(2 * math.log(total) / node.set_visits[i]))

    def _scaled(self, value):
        """``value`` (a float or a tensor) min-max normalized over the search's values when ``normalize`` is on."""
        lo, hi = self._bounds
        return (value - lo) / (hi - lo) if self.cfg.normalize and hi > lo else value

    def _choose_play(self, node: _Node, i: int, goal: torch.Tensor) -> int:
        prior = self._prior(node, i, goal)
        q = torch.full_like(prior, 0.0)
        n = torch.zeros_like(prior)
        for (s, a), child in node.children.items():
            if s == i:
                q[a], n[a] = child.value, child.visits
        # PUCT; an unvisited play's value is the parent's (first-play urgency)
        q = torch.where(n > 0, q, torch.full_like(q, node.value if node.visits else 0.0))
        score = self._scaled(q) + self.cfg.c_puct * prior * math.sqrt(max(1, node.visits)) / (1 + n)
        return int(score.argmax())

    def _value(self, i: int, state: torch.Tensor, goal: torch.Tensor) -> float:
        s = self.sets[i]
        if self.cfg.value == "v":
            return float(s.state_value(state[None], goal[None])[0])
        return float(s.q_values(state[None], goal[None]).max())

    @torch.no_grad()
    def search(self, state: torch.Tensor, goal: torch.Tensor) -> _Node:
        root, root_values = _Node(state), {}
        self._bounds = [math.inf, -math.inf]  # of the values backed up in this search
        self._searched = self.supporting_sets(goal)
        for _ in range(self.cfg.iterations):
            node, path, sets = root, [root], []
            for _ in range(self.cfg.depth):
                i = self._choose_set(node)
                a = self._choose_play(node, i, goal)
                sets.append(i)
                child = node.children.get((i, a))
                new = child is None
                if new:
                    child = node.children[(i, a)] = self._expand(node, i, a)
                path.append(child)
                node = child
                if new:
                    break
            judge = len(self.sets) - 1 if self.cfg.critic == "last" else sets[-1]
            value = self._value(judge, node.state, goal)
            if self.cfg.critic == "gain":
                if judge not in root_values:
                    root_values[judge] = self._value(judge, state, goal)
                value -= root_values[judge]
            self._bounds = [min(self._bounds[0], value), max(self._bounds[1], value)]
            for depth, n in enumerate(path):
                n.visits += 1
                n.value_sum += value
                if depth < len(sets):
                    n.set_visits[sets[depth]] = n.set_visits.get(sets[depth], 0) + 1
                    n.set_values[sets[depth]] = n.set_values.get(sets[depth], 0.0) + value
        return root

    def plan(self, state: torch.Tensor, goal: torch.Tensor) -> tuple[list[tuple[int, int]], list[torch.Tensor]]:
        """The best plan from ``state`` [D] toward ``goal`` [D]: its (set, play) steps and imagined states."""
        node = self.search(state, goal)
        steps, states = [], [state]
        while node.children:
            (i, a), node = max(node.children.items(), key=lambda kv: kv[1].value)
            steps.append((i, a))
            states.append(node.state)
        return steps, states

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        flat_obs, flat_goal = observation.reshape(-1, observation.shape[-1]), goal.reshape(-1, goal.shape[-1])
        out = []
        for o, g in zip(flat_obs, flat_goal):
            steps, _ = self.plan(o, g)
            i, a = steps[0]
            out.append(self.sets[i].offset + a)
        return torch.tensor(out, dtype=torch.long, device=observation.device).reshape(observation.shape[:-1])

    def td_module(self) -> TensorDictModule:
        """``observation``, ``goal`` -> ``play_index``."""
        return TensorDictModule(self, in_keys=["observation", "goal"], out_keys=[PLAY_INDEX])
