"""One evaluator for every policy, following ManiSkill's protocol.

Episodes run for the environment's full ``max_episode_steps`` (success does not end them) and both
``success_once`` (success at any step) and ``success_at_end`` are reported. Episode ``i`` of seed ``s`` is
reset with ManiSkill seed ``10**9 + s * 100_000 + i`` (:func:`episode_seeds`), so every method meets the same
initial states, and they are held out from demonstrations generated with seeds below 10**9 (the generator
starts at 0): an episode reset with a seed a demonstration used would start from that demonstration's state.
``Demonstrations.episode_seeds()`` gives the data's seeds to check against.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

logger = logging.getLogger(__name__)

EPISODE_SEED_BASE = 10**9
EPISODE_SEED_STRIDE = 100_000


@dataclass
class EvalResult:
    """Per-episode outcomes of :func:`evaluate` and their summaries."""

    task: str
    seed: int
    success_once: list[bool] = field(default_factory=list)
    success_at_end: list[bool] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    episode_seeds: list[int] = field(default_factory=list)
    wall_time_s: float = 0.0
    videos: list[str] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return len(self.success_once)

    def summary(self) -> dict:
        return dict(
            task=self.task,
            seed=self.seed,
            episodes=self.episodes,
            success_once=float(np.mean(self.success_once)) if self.episodes else math.nan,
            success_at_end=float(np.mean(self.success_at_end)) if self.episodes else math.nan,
            return_mean=float(np.mean(self.returns)) if self.episodes else math.nan,
            wall_time_s=round(self.wall_time_s, 2),
        )


def write_video(frames: list[np.ndarray], path: str | Path, fps: int = 20) -> Path:
    """Write uint8 [H, W, 3] frames to an mp4 (imageio's ffmpeg)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1) as writer:
        for frame in frames:
            writer.append_data(np.asarray(frame))
    return path


def episode_seeds(episodes: int, seed: int = 0, num_envs: int = 1) -> list[int]:
    """The ManiSkill reset seed of each episode :func:`evaluate` runs (one seed per round of ``num_envs``)."""
    rounds = math.ceil(episodes / num_envs)
    limit = (2**32 - EPISODE_SEED_BASE) // EPISODE_SEED_STRIDE  # ManiSkill seeds are uint32
    if not 0 <= seed < limit:
        raise ValueError(f"evaluation seed {seed} is out of range (0 <= seed < {limit})")
    return [EPISODE_SEED_BASE + seed * EPISODE_SEED_STRIDE + r for r in range(rounds) for _ in range(num_envs)]


@torch.no_grad()
def evaluate(
    policy: Callable[[TensorDictBase], TensorDictBase],
    env,
    episodes: int,
    seed: int = 0,
    *,
    deterministic: bool = True,
    video_dir: Optional[str | Path] = None,
    video_episodes: int = 1,
    progress: bool = True,
) -> EvalResult:
    """Roll ``policy`` out for ``episodes`` full-length episodes of ``env`` and record success.

    Args:
        policy: a TorchRL policy (reads ``observation``, writes ``action``; may keep state keys).
        env: a :class:`~torchrl_playbook.envs.ManiSkillEnv` (or any env with ``("next", "success")``, a
            ``max_episode_steps`` attribute and batch size [num_envs]); with num_envs > 1 episodes run in
            parallel and truncate together.
        episodes: how many episodes; rounded up to a multiple of ``num_envs``.
        seed: evaluation seed (see the module docstring for the episode seeds).
        deterministic: act with the policy's mode (``ExplorationType.DETERMINISTIC``) rather than sampling.
        video_dir: when given, the first ``video_episodes`` episodes are rendered to mp4 files there.
    """
    from tqdm.auto import tqdm

    num_envs = int(env.batch_size.numel()) if len(env.batch_size) else 1
    rounds = math.ceil(episodes / num_envs)
    result = EvalResult(task=getattr(env, "task", type(env).__name__), seed=seed)
    steps = int(env.max_episode_steps)
    start = time.time()
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = tqdm(total=rounds * num_envs, desc=f"eval {result.task}", unit="ep", disable=not progress, leave=False)
    with set_exploration_type(mode):
        for r, episode_seed in enumerate(episode_seeds(episodes, seed, num_envs)[::num_envs]):
            env.set_seed(episode_seed)
            td = env.reset()
            record = video_dir is not None and r * num_envs < video_episodes
            frames = [env.render()[0].numpy()] if record else []
            success = torch.zeros(num_envs, steps, dtype=torch.bool)
            ret = torch.zeros(num_envs)
            for t in range(steps):
                td = policy(td)
                td = env.step(td)
                success[:, t] = td["next", "success"].reshape(num_envs).cpu()
                ret += td["next", "reward"].reshape(num_envs).cpu()
                if record:
                    frames.append(env.render()[0].numpy())
                td = step_mdp(td, keep_other=True)
            result.success_once += success.any(1).tolist()
            result.success_at_end += success[:, -1].tolist()
            result.returns += ret.tolist()
            result.episode_seeds += [episode_seed] * num_envs
            if record:
                name = f"{result.task}_seed{seed}_ep{r}.mp4"
                result.videos.append(str(write_video(frames, Path(video_dir) / name)))
            bar.update(num_envs)
    bar.close()
    result.wall_time_s = time.time() - start
    return result
