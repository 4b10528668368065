"""Demonstrations in TorchRL replay buffers.

:func:`load_demonstrations` streams one or more ManiSkill trajectory files into a single
``LazyMemmapStorage`` on disk (memory stays at one chunk, whatever the dataset size) and computes
normalization statistics on the way. From that storage, :meth:`Demonstrations.window_buffer` gives a
``TensorDictReplayBuffer`` whose ``SliceSampler`` draws windows of H consecutive steps inside one episode,
shaped for the playbook::

    observation          [B, D]     s_t
    action               [B, H, A]  a_{t:t+H}
    ("window", "observation") [B, H, D]  s_{t:t+H}
    ("next", "observation") [B, D]  s_{t+H}
    episode, task, step_count  [B]
    index                [B]        the storage index of s_t (sampled windows)

and :meth:`Demonstrations.step_buffer` gives single transitions for the offline-RL baselines.
Step keys in the storage: ``observation``, ``action``, ``("next", "observation" | "reward" | "done" |
"terminated" | "truncated" | "success")``, ``episode``, ``task``, ``step_count``. ``("next", "reward")`` is
ManiSkill's normalized dense reward; ``("next", "success")`` is the sparse one.
"""
from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, RandomSampler, SliceSampler, TensorDictReplayBuffer

from torchrl_playbook.data.trajectories import (
    TrajectoryFileError, check_metadata, env_id_of, iter_episodes, read_metadata, scan,
)

logger = logging.getLogger(__name__)
_CHUNK_STEPS = 16384


def scratch_folder(scratch_dir: Optional[str | os.PathLike], prefix: str) -> Path:
    """The folder a storage is written into anew: a new temporary one, or ``scratch_dir`` rid of the memory-mapped
    files (``*.memmap``, at any depth: nested keys are subfolders) an earlier storage left there, and nothing else.
    So ``scratch_dir`` is the storage's own folder, never one that holds other storages.

    Rewriting those files in place would be seen through every memory map still open on them (an earlier
    conversion of the same run, say), and TensorDict refuses to grow one for a larger storage from its 0.17 on.
    Unlinked, they stay readable by whoever has them mapped, and the new storage gets files of its own size.
    """
    if not scratch_dir:
        return Path(tempfile.mkdtemp(prefix=prefix))
    folder = Path(scratch_dir)
    for old in folder.rglob("*.memmap"):
        old.unlink()
    return folder


class _RunningMoments:
    """Streaming mean / std in float64 (sums of x and x^2 over chunks)."""

    def __init__(self, dim: int):
        self.n, self.s, self.ss = 0, np.zeros(dim), np.zeros(dim)

    def update(self, x: np.ndarray) -> None:
        x = x.astype(np.float64)
        self.n += len(x)
        self.s += x.sum(0)
        self.ss += (x * x).sum(0)

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.s / max(self.n, 1)
        var = np.maximum(self.ss / max(self.n, 1) - mean * mean, 0.0)
        std = np.sqrt(var)
        std[std < 1e-6] = 1.0  # constant (e.g. zero-padded) dimensions stay unscaled
        return torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)


def observation_moments(demos: list["Demonstrations"]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of the observations of every step of ``demos`` pooled (constant dimensions get std 1, as a
    file's own statistics do)."""
    m = _RunningMoments(demos[0].obs_dim)
    for d in demos:
        m.update(d.storage[: d.num_steps]["observation"].numpy())
    return m.result()


def windows(batch: TensorDictBase, horizon: int) -> TensorDictBase:
    """Reshape a ``SliceSampler`` batch of [B * H] steps into [B] windows (keys in the module docstring)."""
    seq = batch.reshape(-1, horizon)
    if not (seq["episode"] == seq["episode"][:, :1]).all():
        raise RuntimeError("a sampled window crosses an episode boundary")  # guards the sampler contract
    extra = {}
    if "index" in seq.keys():  # the first step's storage index (a 1-D storage's come as [B * H, 1])
        extra["index"] = seq["index"][:, 0].reshape(seq.shape[0])
    return TensorDict(
        {
            **extra,
            "observation": seq["observation"][:, 0],
            "action": seq["action"],
            ("window", "observation"): seq["observation"],
            ("next", "observation"): seq["next", "observation"][:, -1],
            "episode": seq["episode"][:, 0],
            "task": seq["task"][:, 0],
            "step_count": seq["step_count"][:, 0],
        },
        batch_size=seq.shape[:1],
    )


class WindowReplayBuffer(TensorDictReplayBuffer):
    """A ``TensorDictReplayBuffer`` over a ``SliceSampler`` whose ``sample()`` returns [B] windows of H steps.

    ``batch_size`` counts windows; the sampler draws ``batch_size * horizon`` steps.
    """

    def __init__(self, *, horizon: int, batch_size: int, **kwargs):
        self.horizon = horizon
        super().__init__(batch_size=batch_size * horizon, **kwargs)

    def sample(self, batch_size: Optional[int] = None, return_info: bool = False):
        steps = None if batch_size is None else batch_size * self.horizon
        out, info = super().sample(steps, return_info=True)
        if "index" not in out.keys() and isinstance(info.get("index"), torch.Tensor):
            out.set("index", info["index"].reshape(out.shape[0], -1))  # where TorchRL stops writing it in
        out = windows(out, self.horizon)
        return (out, info) if return_info else out


@dataclass
class Demonstrations:
    """Demonstrations on disk and what is known about them."""

    storage: LazyMemmapStorage
    tasks: list[str]
    files: list[Path]
    num_episodes: int
    num_steps: int
    obs_dim: int
    action_dim: int
    obs_loc: torch.Tensor
    obs_scale: torch.Tensor
    action_loc: torch.Tensor
    action_scale: torch.Tensor
    metadata: list[dict] = field(default_factory=list)
    episode_lengths: Optional[torch.Tensor] = None
    episode_sources: Optional[torch.Tensor] = None
    """[num_episodes, 2]: (index into ``files``, ``traj_<i>`` id in that file) of each stored episode"""
    file_tasks: list[str] = field(default_factory=list)
    """the task of each of ``files``"""
    without_rewards: dict[Path, list[int]] = field(default_factory=dict)
    """{file: ``traj_<i>`` ids} of the stored episodes whose file has no ``rewards`` (their reward is success)"""

    def window_buffer(self, horizon: int, batch_size: int, *, prefetch: Optional[int] = None) -> TensorDictReplayBuffer:
        """A replay buffer of H-step windows inside one episode (``sample()`` returns [batch_size] windows).

        TorchRL's ``SliceSampler`` draws an episode uniformly, then a start inside it: a short episode's windows are
        drawn more often per step than a long one's, and in a pool of tasks each task weighs by its episode count.
        """
        if self.episode_lengths is not None and int(self.episode_lengths.max()) < horizon:
            raise ValueError(f"no episode has {horizon} steps (the longest has {int(self.episode_lengths.max())})")
        sampler = SliceSampler(slice_len=horizon, traj_key="episode", strict_length=True, cache_values=True)
        return WindowReplayBuffer(horizon=horizon, storage=self.storage, sampler=sampler, batch_size=batch_size,
                                  prefetch=prefetch)

    def step_buffer(self, batch_size: int, *, prefetch: Optional[int] = None) -> TensorDictReplayBuffer:
        """A replay buffer of single transitions, sampled uniformly."""
        return TensorDictReplayBuffer(
            storage=self.storage, sampler=RandomSampler(), batch_size=batch_size, prefetch=prefetch
        )

    def task_id(self, task: str) -> int:
        try:
            return self.tasks.index(task)
        except ValueError:
            raise KeyError(f"task {task!r} not in this dataset's tasks {self.tasks}") from None

    def episode_field(self, key: str) -> list:
        """``key`` of each stored episode's entry in its file's JSON (e.g. ``"strategy"`` or ``"episode_seed"``),
        in storage order (index with the stored ``"episode"``); None where the JSON has no such entry."""
        if self.episode_sources is None:
            raise ValueError("these demonstrations do not record their episodes' sources")
        by_file = [{e.get("episode_id"): e.get(key) for e in meta.get("episodes", [])} for meta in self.metadata]
        return [by_file[f].get(traj) for f, traj in self.episode_sources.tolist()]

    def episode_seeds(self, task: Optional[str] = None) -> set[int]:
        """ManiSkill reset seeds of the stored episodes (of one task's files), from the files' JSON."""
        if task is not None:
            self.task_id(task)  # raises for an unknown task
        seeds = self.episode_field("episode_seed")
        return {s for (f, _), s in zip(self.episode_sources.tolist(), seeds)
                if s is not None and (task is None or self.file_tasks[f] == task)}

    def success_rate(self, at_end: bool = False) -> float:
        """Share of episodes with a success at any step (ManiSkill's ``success_once``) or at their last step."""
        data = self.storage[: self.num_steps]
        success = data["next", "success"].reshape(-1)
        if at_end:
            ends = torch.cumsum(self.episode_lengths, 0) - 1
            return float(success[ends].float().mean())
        once = torch.zeros(self.num_episodes, dtype=torch.bool).index_put_((data["episode"],), success, accumulate=True)
        return float(once.float().mean())


def load_demonstrations(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    tasks: Optional[Sequence[str]] = None,
    obs_pad_to: Optional[int] = None,
    action_dim: Optional[int] = None,
    min_length: int = 1,
    drop_short: bool = False,
    scratch_dir: Optional[str | os.PathLike] = None,
    max_episodes_per_file: Optional[int] = None,
    require_metadata: bool = False,
    control_mode: Optional[str] = None,
    obs_mode: Optional[str] = None,
    is_known_task: Optional[Callable[[str], bool]] = None,
) -> Demonstrations:
    """Read ManiSkill trajectory files into one on-disk TorchRL storage.

    Args:
        paths: one or more ``.h5`` files (a ``.json`` beside each names its task).
        tasks: task names in id order; default: the files' ``env_id`` s in order of first appearance.
        obs_pad_to: zero-pad observations to this size (default: the largest in the files).
        action_dim: expected action dimension (e.g. ``env.action_dim``); a mismatch is an error.
        min_length: shortest acceptable episode (use the window H); shorter ones raise unless ``drop_short``.
        scratch_dir: folder of the memory-mapped storage (default: a new temporary folder); the ``*.memmap`` files
            of an earlier storage there are replaced (:func:`scratch_folder`).
        max_episodes_per_file: read at most this many episodes of each file.
        require_metadata: every file must have its JSON, checked by
            :func:`~torchrl_playbook.data.trajectories.check_metadata` against ``control_mode``, ``obs_mode`` and
            ``is_known_task`` (e.g. ManiSkill's registry) before any episode is read; without it a file with no
            JSON takes its stem as its task.

    Raises:
        TrajectoryFileError: for a missing, corrupt or inconsistent file, naming the file and key.
    """
    files = [Path(paths)] if isinstance(paths, (str, os.PathLike)) else [Path(p) for p in paths]
    if not files:
        raise ValueError("no demonstration files given")
    shapes = [scan(f) for f in files]
    metas = [read_metadata(f) for f in files]
    if require_metadata:
        file_tasks = [check_metadata(f, m, control_mode=control_mode, obs_mode=obs_mode, is_known_task=is_known_task)
                      for f, m in zip(files, metas)]
    else:
        file_tasks = [env_id_of(f, m) or f.stem for f, m in zip(files, metas)]
    tasks = list(tasks) if tasks is not None else list(dict.fromkeys(file_tasks))
    for f, t in zip(files, file_tasks):
        if t not in tasks:
            raise TrajectoryFileError(f"{f}: task {t!r} is not among tasks={tasks}")
    act_dims = {s[3] for s in shapes}
    if len(act_dims) > 1:
        detail = ", ".join(f"{f}: {s[3]}" for f, s in zip(files, shapes))
        raise TrajectoryFileError(f"files disagree on the action dimension ({detail})")
    raw_obs_dim = max(s[2] for s in shapes)
    obs_dim = obs_pad_to or raw_obs_dim
    if obs_dim < raw_obs_dim:
        raise ValueError(f"obs_pad_to={obs_pad_to} is smaller than the largest observation ({raw_obs_dim})")
    capacity = sum(s[1] for s in shapes)  # an upper bound; rows past num_steps are never sampled
    storage = LazyMemmapStorage(capacity, scratch_dir=scratch_folder(scratch_dir, "playbook_demos_"), existsok=True)

    obs_m, act_m = _RunningMoments(obs_dim), _RunningMoments(next(iter(act_dims)))
    cursor, episode, lengths = 0, 0, []
    pending: list[TensorDict] = []
    pending_steps = 0

    def flush():
        nonlocal cursor, pending, pending_steps
        if not pending:
            return
        td = torch.cat(pending)
        storage.set(torch.arange(cursor, cursor + len(td)), td)
        cursor += len(td)
        pending, pending_steps = [], 0

    sources, without_rewards = [], {}
    dropped_total, longest = 0, 0
    for file_index, (f, task) in enumerate(zip(files, file_tasks)):
        task_id = tasks.index(task)
        dropped: list[int] = []
        for k, ep in enumerate(iter_episodes(f, action_dim=action_dim, min_length=min_length, drop_short=drop_short,
                                             dropped=dropped)):
            if max_episodes_per_file is not None and k >= max_episodes_per_file:
                break
            T = len(ep)
            obs = np.zeros((T + 1, obs_dim), np.float32)
            obs[:, : ep.obs.shape[1]] = ep.obs
            obs_m.update(obs[:-1])
            act_m.update(ep.actions)
            done = ep.terminated | ep.truncated
            done[-1] = True  # every stored episode ends, whatever its flags say
            pending.append(
                TensorDict(
                    {
                        "observation": torch.from_numpy(obs[:-1]),
                        "action": torch.from_numpy(ep.actions),
                        ("next", "observation"): torch.from_numpy(obs[1:]),
                        ("next", "reward"): torch.from_numpy(ep.rewards).unsqueeze(-1),
                        ("next", "success"): torch.from_numpy(ep.success).unsqueeze(-1),
                        ("next", "terminated"): torch.from_numpy(ep.terminated).unsqueeze(-1),
                        ("next", "truncated"): torch.from_numpy(done & ~ep.terminated).unsqueeze(-1),
                        ("next", "done"): torch.from_numpy(done).unsqueeze(-1),
                        "episode": torch.full((T,), episode, dtype=torch.long),
                        "task": torch.full((T,), task_id, dtype=torch.long),
                        "step_count": torch.arange(T, dtype=torch.long),
                    },
                    batch_size=[T],
                )
            )
            lengths.append(T)
            sources.append((file_index, ep.episode_id))
            if not ep.rewards_recorded:
                without_rewards.setdefault(f, []).append(ep.episode_id)
            episode += 1
            pending_steps += T
            if pending_steps >= _CHUNK_STEPS:
                flush()
        if dropped:
            logger.info("%s: %d episodes dropped, shorter than %d steps", f, len(dropped), min_length)
        dropped_total += len(dropped)
        longest = max([longest, *dropped])
    flush()
    if episode == 0:
        why = (f": all {dropped_total} are shorter than {min_length} steps (the longest has {longest}); use a "
               f"shorter window") if dropped_total else ""
        raise TrajectoryFileError(f"no usable episodes in {', '.join(map(str, files))}{why}")
    # samplers see the storage's length: the rows written, not the capacity (an upper bound)
    if len(storage) != cursor:
        raise RuntimeError(f"the demonstration storage reports {len(storage)} rows after {cursor} were written")
    obs_loc, obs_scale = obs_m.result()
    action_loc, action_scale = act_m.result()
    return Demonstrations(
        storage=storage,
        tasks=tasks,
        files=files,
        num_episodes=episode,
        num_steps=cursor,
        obs_dim=obs_dim,
        action_dim=next(iter(act_dims)),
        obs_loc=obs_loc,
        obs_scale=obs_scale,
        action_loc=action_loc,
        action_scale=action_scale,
        metadata=metas,
        episode_lengths=torch.tensor(lengths),
        episode_sources=torch.tensor(sources),
        file_tasks=file_tasks,
        without_rewards=without_rewards,
    )
