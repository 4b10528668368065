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
from torchrl.envs import Compose, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_playbook.envs import ManiSkillEnv
from torchrl_playbook.io import read_json, write_json
from torchrl_playbook.progress import Progress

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
        policy: a TorchRL policy (reads ``observation``, writes ``action``); a policy that keeps state across steps
            gives its ``TensorDictPrimer`` through ``make_tensordict_primer()`` (as TorchRL's recurrent modules
            and :func:`~torchrl_playbook.modules.policy.make_playbook_policy` do) and ``env`` is wrapped with it
            unless it has a primer already.
        env: a :class:`~torchrl_playbook.envs.ManiSkillEnv` (or any env with ``("next", "success")``, a
            ``max_episode_steps`` attribute and batch size [num_envs]); with num_envs > 1 episodes run in
            parallel and truncate together.
        episodes: how many episodes; rounded up to a multiple of ``num_envs``.
        seed: evaluation seed (see the module docstring for the episode seeds).
        deterministic: act with the policy's mode (``ExplorationType.DETERMINISTIC``) rather than sampling.
        video_dir: when given, the first ``video_episodes`` episodes are rendered to mp4 files there.
    """
    num_envs = int(env.batch_size.numel()) if len(env.batch_size) else 1
    rounds = math.ceil(episodes / num_envs)
    result = EvalResult(task=getattr(env, "task", type(env).__name__), seed=seed)
    primer = getattr(policy, "make_tensordict_primer", None)
    if primer is not None and not _has_primer(env):
        env = TransformedEnv(env, primer())  # the env carries the policy's state (e.g. the play in use) step to step
    steps = int(env.max_episode_steps)
    start = time.time()
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = Progress(rounds * num_envs, f"eval {result.task}", unit="ep", enabled=progress)
    with set_exploration_type(mode):
        for r, episode_seed in enumerate(episode_seeds(episodes, seed, num_envs)[::num_envs]):
            env.set_seed(episode_seed)
            td = env.reset()
            record = video_dir is not None and r * num_envs < video_episodes
            frames = [env.render()[0].numpy()] if record else []
            # a fresh reset: the policy's acting state (e.g. the play in use) starts over with every episode
            rollout = env.rollout(steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False,
                                  callback=(lambda e, _: frames.append(e.render()[0].numpy())) if record else None)
            if record and len(frames) < steps + 1:  # rollout's callback does not run after the last step
                frames.append(env.render()[0].numpy())
            success = rollout["next", "success"].reshape(num_envs, steps).cpu()
            ret = rollout["next", "reward"].reshape(num_envs, steps).cpu().sum(1)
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


def _has_primer(env) -> bool:
    if not isinstance(env, TransformedEnv):
        return False
    transforms = env.transform if isinstance(env.transform, Compose) else [env.transform]
    return any(isinstance(t, TensorDictPrimer) for t in transforms)


def seen_initial_states(demos, task: str, cfg) -> int:
    """How many of the evaluation episodes of ``cfg`` (an ``EvalConfig``) start from a state (ManiSkill seed) a
    demonstration of ``task`` started from; warns when there are any, since those episodes are not held out."""
    seen = demos.episode_seeds(task)
    n = sum(s in seen for s in episode_seeds(cfg.episodes, cfg.seed))
    if n:
        logger.warning("%s: %d of the %d evaluation episodes (eval seed %d) start where a demonstration in %s "
                       "started; they are not held out (generate data with another --seed, or evaluate with "
                       "another seed)", task, n, cfg.episodes, cfg.seed, ", ".join(map(str, demos.files)))
    return n


def evaluate_task(make_policy: Callable, task: str, obs_dim: int, cfg, out_dir: Path, progress: bool = True,
                  demos=None) -> dict:
    """Evaluate ``make_policy(env)`` on the ManiSkill ``task`` under ``cfg`` (an ``EvalConfig``); the summary
    with per-episode outcomes is cached as ``out_dir/{task}.json`` and returned from there when it exists and was
    evaluated under the same protocol (episodes and their seeds, episode length, fresh scenes); otherwise the
    task is evaluated again and the cache replaced.

    With ``demos`` the summary also counts ``seen_initial_states``: episodes that start where a demonstration did.
    """
    cached = out_dir / f"{task}.json"
    protocol = dict(max_episode_steps=cfg.max_episode_steps, fresh_scene=bool(cfg.fresh_scene))
    if cached.exists():
        summary = read_json(cached, "delete it to evaluate again")
        same = summary.get("episode_seeds") == episode_seeds(cfg.episodes, cfg.seed) and all(
            summary.get("protocol", protocol).get(k) == v for k, v in protocol.items())  # older caches: seeds only
        if same:
            return summary
        logger.info("%s was evaluated under another protocol (episodes, seed, length or scenes): evaluating again",
                    cached)
    seen = seen_initial_states(demos, task, cfg) if demos is not None else None
    extra = dict(reconfiguration_freq=1) if cfg.fresh_scene else {}
    env = ManiSkillEnv(task, obs_pad_to=obs_dim, render_size=cfg.video_size, max_episode_steps=cfg.max_episode_steps,
                       **extra)
    try:
        result = evaluate(make_policy(env), env, cfg.episodes, cfg.seed, video_dir=out_dir if cfg.video else None,
                          progress=progress)
    finally:
        env.close()
    summary = result.summary()
    summary.update(success_once_per_episode=result.success_once, success_at_end_per_episode=result.success_at_end,
                   episode_seeds=result.episode_seeds, videos=result.videos, protocol=protocol)
    if seen is not None:
        summary["seen_initial_states"] = seen
    write_json(summary, cached)
    return summary


def results_table(rows: list[dict]) -> str:
    """Markdown table of :func:`evaluate_task` summaries (± is the std over episodes' 0/1 outcomes)."""
    lines = ["| task | success_once (mean ± std) | success_at_end (mean ± std) | episodes | wall time (s) |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        once, end = np.asarray(r["success_once_per_episode"], float), np.asarray(r["success_at_end_per_episode"], float)
        lines.append(f"| {r['task']} | {once.mean():.2f} ± {once.std():.2f} | {end.mean():.2f} ± {end.std():.2f} | "
                     f"{r['episodes']} | {r['wall_time_s']:.0f} |")
    return "\n".join(lines)
