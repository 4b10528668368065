"""State-play data (Appendix C): demonstrations converted by a trained playbook.

Every H steps of every episode (every ``stride`` steps if asked: overlapping windows, more pairs for play BC), the
playbook's embedding model picks the play of the window (s_t, a_{t:t+H}); one entry per window is written to its
own on-disk storage with keys
``observation`` (s_t), ``play_index``, ``("next", "observation")`` (s_{t+H}), ``("next", "done")`` (last window
of its episode), ``episode``, ``task`` and ``step_count`` (t). Windows are in episode order, so planners can read
state-play sequences from it with a ``SliceSampler`` on ``episode`` (non-overlapping windows only).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, SliceSampler, TensorDictReplayBuffer

from torchrl_playbook.data.buffer import Demonstrations, scratch_folder


@dataclass
class StatePlayData:
    """A converted dataset; ``storage`` holds ``num_windows`` entries."""

    storage: LazyMemmapStorage
    num_windows: int
    num_plays: int
    horizon: int
    tasks: list[str]
    stride: Optional[int] = None
    """steps between window starts (None: the horizon)"""

    def state_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-dimension (low, high) [D] over every window's first and last state: the states a goal-conditioned
        model trained on this data saw (its relabeled goals among them)."""
        data = self.storage[: self.num_windows]
        states = torch.cat([data["observation"], data["next", "observation"]])
        return states.min(0).values, states.max(0).values

    def buffer(self, batch_size: int, task: Optional[int] = None) -> TensorDictReplayBuffer:
        """Uniformly sampled (state, play) pairs; with ``task``, only that task's (copied to memory: it is small)."""
        if task is None:
            return TensorDictReplayBuffer(storage=self.storage, sampler=RandomSampler(), batch_size=batch_size)
        data = self.storage[: self.num_windows]
        data = data[data["task"] == task]
        if len(data) == 0:
            raise ValueError(f"no state-play entries for task id {task} ({self.tasks})")
        storage = LazyTensorStorage(len(data))
        rb = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=batch_size)
        rb.extend(data)
        return rb

    def sequence_buffer(self, length: int, batch_size: int, pad: bool = False) -> TensorDictReplayBuffer:
        """Sequences of ``length`` consecutive plays inside one episode (for trajectory models and planners).

        By default only episodes of at least ``length`` windows are sampled, and a batch is flat ([batch_size *
        length]). With ``pad``, every episode is: a shorter one comes whole, right-padded with copies of its last
        window, and the batch is [batch_size, length] with ``("collector", "mask")`` marking the real windows
        (TorchRL's ``SliceSampler(strict_length=False, output_layout="batch_time")``; :func:`padded_sequences`).
        The sampler draws an episode uniformly, then a start in it, so a short episode's windows come more often
        than a long one's.
        """
        if self.stride not in (None, self.horizon):
            # with overlapping windows, neighbouring entries are not one play after the other
            raise ValueError(f"sequence_buffer needs non-overlapping windows; this data was converted with "
                             f"stride={self.stride} < horizon={self.horizon}")
        sampler = SliceSampler(slice_len=length, traj_key="episode", strict_length=not pad, cache_values=True,
                               output_layout="batch_time" if pad else "flat")
        return TensorDictReplayBuffer(storage=self.storage, sampler=sampler, batch_size=batch_size * length)

    def play_histogram(self, task: Optional[int] = None) -> torch.Tensor:
        """Windows per play, of one task or all (with a stride below H, overlapping windows each count)."""
        data = self.storage[: self.num_windows]
        idx = data["play_index"] if task is None else data["play_index"][data["task"] == task]
        return torch.bincount(idx, minlength=self.num_plays)


def padded_sequences(batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A padded batch of :meth:`StatePlayData.sequence_buffer` ([B, L]) as a trajectory model's training sequence:
    ``(states [B, L, D], plays [B, L], state_real [B, L], play_real [B, L])``.

    In a sequence of n < L real windows (a whole short episode), position n holds the state at the end of its last
    window (``("next", "observation")``; steps after the last whole window are not converted), a real state without
    a real play after it; the positions after it are padding. So a model trained on these learns every transition
    of a short episode, its last included, and nothing from the padding once it is masked out of the loss (causal
    attention never reads later positions).
    """
    states, plays = batch["observation"].clone(), batch["play_index"]
    play_real = batch["collector", "mask"]
    state_real = play_real.clone()
    n = play_real.sum(1)
    L = play_real.shape[1]
    if not torch.equal(play_real, torch.arange(L, device=n.device) < n.unsqueeze(1)) or not (n > 0).all():
        raise ValueError("padded_sequences: every sequence must be real windows first, then padding")
    rows = (n < L).nonzero().squeeze(-1)
    states[rows, n[rows]] = batch["next", "observation"][rows, n[rows] - 1]
    state_real[rows, n[rows]] = True
    return states, plays, state_real, play_real


@torch.no_grad()
def convert(playbook, demos: Demonstrations, *, scratch_dir: Optional[str | os.PathLike] = None,
            batch_size: int = 4096, stride: Optional[int] = None) -> StatePlayData:
    """Run ``playbook`` (in eval mode: the mean action latent) over every demonstration, one play per H steps.

    ``stride`` (1..H, default H) starts a window every ``stride`` steps instead: each entry is still a whole H-step
    window, (s_t, play, s_{t+H}), but neighbouring windows overlap.
    """
    H = playbook.horizon
    step_size = H if stride is None else int(stride)
    if not 1 <= step_size <= H:
        raise ValueError(f"stride must be in 1..horizon={H}, got {stride}")
    lengths = demos.episode_lengths
    starts = torch.cumsum(lengths, 0) - lengths
    rows, episode, step = [], [], []
    for e, (s, T) in enumerate(zip(starts.tolist(), lengths.tolist())):
        t = torch.arange(0, T - H + 1, step_size)
        rows.append(s + t)
        episode.append(torch.full_like(t, e))
        step.append(t)
    rows, episode, step = torch.cat(rows), torch.cat(episode), torch.cat(step)
    last = torch.ones_like(rows, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    storage = LazyMemmapStorage(len(rows), scratch_dir=scratch_folder(scratch_dir, "playbook_stateplay_"), existsok=True)
    was_training = playbook.training
    playbook.eval()
    embed = playbook.embedding_module()
    offsets = torch.arange(H)
    for i in range(0, len(rows), batch_size):
        r = rows[i : i + batch_size]
        first = demos.storage[r]
        actions = demos.storage[(r[:, None] + offsets).flatten()]["action"].reshape(len(r), H, -1)
        td = embed(TensorDict(observation=first["observation"], action=actions, batch_size=[len(r)]))
        out = TensorDict(
            {
                "observation": first["observation"],
                "play_index": td["play_index"],
                ("next", "observation"): demos.storage[r + H - 1]["next", "observation"],
                ("next", "done"): last[i : i + batch_size].unsqueeze(-1),
                "episode": episode[i : i + batch_size],
                "task": first["task"],
                "step_count": step[i : i + batch_size],
            },
            batch_size=[len(r)],
        )
        storage.set(torch.arange(i, i + len(r)), out)
    playbook.train(was_training)
    return StatePlayData(storage=storage, num_windows=len(rows), num_plays=playbook.plays.num_plays, horizon=H,
                         tasks=list(demos.tasks), stride=None if step_size == H else step_size)
