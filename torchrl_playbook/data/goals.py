"""Goal relabelling of state-play data (App. C and I of the paper), in a replay buffer.

For a sampled window j of an episode (s_t, play, s_{t+H}), the goal is the state ``eta`` windows ahead,
s_{t + eta H} with eta ~ Geometric(p) on {1, 2, ...} (p = 0.1 is the paper's k = 10 setting), clipped to the
episode's last state; the reward is 1 and the window is done when the goal is the end of this window (it is
reached within one play). A share of the goals (``other_episode``, 10% in the official code) comes instead from a
window of another episode (a uniform draw, moved to the next episode when it falls in the window's own), with
reward 0. Written per batch from the sampled rows' storage
indices, never by a loop over episodes.

Keys written: ``goal`` [B, D], ``("next", "goal")`` (the same goal), ``("next", "reward")`` [B, 1],
``("next", "done")`` and ``("next", "terminated")`` [B, 1], ``goal_steps`` (eta, 0 for another episode's goal).
"""
from __future__ import annotations

from typing import Optional

import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer

from torchrl_playbook.data.state_play import StatePlayData


class GoalRelabel:
    """Adds a goal, reward and done to sampled state-play windows, given their storage rows (module docstring).

    Args:
        data: converted state-play data with non-overlapping windows (its storage is read for the goals).
        p: success probability of the geometric distance, in windows.
        other_episode: share of goals drawn from another episode.
        generator: a ``torch.Generator`` for the draws (default: torch's global RNG).
    """

    def __init__(self, data: StatePlayData, p: float = 0.1, other_episode: float = 0.1,
                 generator: Optional[torch.Generator] = None):
        if data.stride not in (None, data.horizon):
            raise ValueError(f"goal relabelling needs non-overlapping windows; this data was converted with "
                             f"stride={data.stride} < horizon={data.horizon}")
        self._setup(data.storage, data.num_windows, p, other_episode, generator)

    @classmethod
    def over_steps(cls, storage, num_steps: int, p: float = 0.01, other_episode: float = 0.1,
                   generator: Optional[torch.Generator] = None) -> "GoalRelabel":
        """The same relabelling over single transitions (a demonstrations storage, rows in episode order): the
        goal is the state ``eta ~ Geometric(p)`` steps ahead, reached (reward 1, done) at the next state. The
        default p = 0.01 per step matches p = 0.1 per 10-step window in expected distance."""
        self = cls.__new__(cls)
        self._setup(storage, num_steps, p, other_episode, generator)
        return self

    def _setup(self, storage, n: int, p: float, other_episode: float, generator) -> None:
        if not 0 < p <= 1 or not 0 <= other_episode <= 1:
            raise ValueError(f"need 0 < p <= 1 and 0 <= other_episode <= 1, got p={p}, other_episode={other_episode}")
        self.p, self.other_episode, self.generator = p, other_episode, generator
        self.storage, self.n = storage, n
        episode = self.storage[: self.n]["episode"]
        _, counts = torch.unique_consecutive(episode, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        self.episode_of = torch.repeat_interleave(torch.arange(len(counts)), counts)  # row -> episode number
        self.last_row = (starts + counts - 1)[self.episode_of]  # row -> its episode's last window
        self.num_episodes = len(counts)

    def _rand(self, shape) -> torch.Tensor:
        return torch.rand(shape, generator=self.generator)

    def __call__(self, tensordict: TensorDictBase, rows: torch.Tensor) -> TensorDictBase:
        rows = torch.as_tensor(rows).reshape(-1).long()
        B = len(rows)
        # eta ~ Geometric(p) on {1, 2, ...}, by inversion
        u = self._rand(B).clamp_min(torch.finfo(torch.float32).tiny)
        eta = (torch.floor(torch.log(u) / torch.log1p(torch.tensor(-self.p))) + 1).long() if self.p < 1 \
            else torch.ones(B, dtype=torch.long)
        goal_row = torch.minimum(rows + eta - 1, self.last_row[rows])  # the window whose end is the goal
        reached = goal_row == rows
        other = self._rand(B) < self.other_episode
        if other.any() and self.num_episodes > 1:  # with one episode, every goal is from its own
            pick = (self._rand(int(other.sum())) * self.n).long().clamp_max(self.n - 1)
            same = self.episode_of[pick] == self.episode_of[rows[other]]
            pick = torch.where(same, (self.last_row[pick] + 1) % self.n, pick)  # step past the own episode
            goal_row[other] = pick
        else:
            other = torch.zeros(B, dtype=torch.bool)
        goal = self.storage[goal_row]["next", "observation"]
        success = (reached & ~other).unsqueeze(-1)
        shape = tensordict.batch_size
        tensordict.set("goal", goal.reshape(*shape, -1))
        tensordict.set(("next", "goal"), goal.reshape(*shape, -1))
        tensordict.set(("next", "reward"), success.float().reshape(*shape, 1))
        tensordict.set(("next", "done"), success.reshape(*shape, 1))
        tensordict.set(("next", "terminated"), success.reshape(*shape, 1))
        tensordict.set("goal_steps", torch.where(other, 0, (goal_row - rows + 1)).reshape(shape))
        return tensordict



class GoalReplayBuffer(TensorDictReplayBuffer):
    """A ``TensorDictReplayBuffer`` of state-play windows whose ``sample()`` relabels goals (:class:`GoalRelabel`)."""

    def __init__(self, *, relabel: GoalRelabel, **kwargs):
        super().__init__(**kwargs)
        self.relabel = relabel

    def sample(self, batch_size: Optional[int] = None, return_info: bool = False):
        out, info = super().sample(batch_size, return_info=True)
        out = self.relabel(out, info["index"])
        return (out, info) if return_info else out


def goal_buffer(data: StatePlayData, batch_size: int, p: float = 0.1, other_episode: float = 0.1,
                generator: Optional[torch.Generator] = None):
    """Uniformly sampled state-play windows with relabelled goals, e.g. for a goal-conditioned value over plays."""
    return GoalReplayBuffer(storage=data.storage, sampler=RandomSampler(), batch_size=batch_size,
                            relabel=GoalRelabel(data, p, other_episode, generator))
