"""Generate demonstrations with the scripted experts, in ManiSkill's trajectory format.

    python -m torchrl_playbook.data.collect --task PushCube-v1 --episodes 10000 --out demos/PushCube-v1.h5

Attempts run in parallel worker processes; each finished attempt is written at once (atomically) to
``OUT.parts/``, so a killed run keeps what it wrote and the same command resumes it. When enough successful
episodes exist, the first ``--episodes`` of them (in attempt order, whatever order the workers finished them
in) are merged into ``OUT`` (``.h5``) and ``OUT.json``, and the parts are removed.

Attempt ``j`` uses ManiSkill seed ``seed + j``; the expert's strategy, speed and noise are drawn from the same
seed. ManiSkill's CPU scene keeps some simulator state from one episode into the next (a seeded reset restores
every observed quantity, yet an attempt's trajectory can still depend on the attempts its worker ran before), so
by default a file is regenerated in distribution, not bit for bit. ``--exact`` rebuilds the scene before every
attempt: each attempt is then what a fresh environment gives, independent of order and number of workers, and
the file is regenerated exactly, at about 4.5x the time. Keep seeds below 10**9: evaluation episodes
(``torchrl_playbook.evaluation``) start from seeds 10**9 and up, which keeps them held out from the data.
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections import defaultdict
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from torchrl_playbook.checks import FieldError, check_range, positive, run_checks
from torchrl_playbook.config import cli
from torchrl_playbook.data.experts import EXPERTS
from torchrl_playbook.envs.maniskill import CONTROL_MODE, max_episode_steps
from torchrl_playbook.evaluation import EPISODE_SEED_BASE
from torchrl_playbook.data.trajectories import create_file, json_path, write_episode
from torchrl_playbook.io import (ConfigMismatchError, atomic_path, check_config, config_differences, read_json,
                                 write_json)
from torchrl_playbook.progress import Progress

logger = logging.getLogger(__name__)

REWARD_MODE = "normalized_dense"
_WORKER: dict = {}


def _make_env(task: str, exact: bool = False):
    """The generator's env; ``exact`` rebuilds the scene at every reset (ManiSkill's ``reconfiguration_freq=1``),
    so that nothing of earlier episodes carries into the next one."""
    import gymnasium as gym
    from torchrl_playbook.envs.maniskill import check_vulkan, register_tasks

    register_tasks()

    check_vulkan()
    return gym.make(
        task,
        obs_mode="state",
        control_mode=CONTROL_MODE,
        reward_mode=REWARD_MODE,
        sim_backend="physx_cpu",
        render_backend="cpu",
        reconfiguration_freq=1 if exact else None,
    )


def run_episode(env, task: str, seed: int, max_steps: int, hold_steps: int, strategy: str | None = None,
                subtasks: tuple[str, ...] | None = None) -> dict:
    """One expert attempt; stops ``hold_steps`` after the first success or at ``max_steps``.

    A successful attempt is cut after its last successful step, so it ends in success: ManiSkill's own tools
    (``replay_trajectory``) judge an episode by its last step, and an object that drifts out of the goal while
    the expert holds still would otherwise make a kept demonstration a failure there.

    A play expert (one with ``finished()``, for ``PlayTable-v1``) instead stops ``hold_steps`` after its plan is
    done, is successful when it completed every sub-task of its plan, and the attempt also records, per step,
    which sub-tasks hold (``subtasks``, [T, n] bool, in the env's ``subtasks`` order) so that its data can be
    relabelled.

    ``strategy`` forces one of the expert's strategies (default: drawn from the seed); ``subtasks`` limits a play
    expert to those sub-tasks (continual learning's per-task datasets).
    """
    import torch

    obs, _ = env.reset(seed=seed)
    kwargs = {} if subtasks is None else dict(subtasks=subtasks)
    expert = EXPERTS[task](env.unwrapped, np.random.default_rng(seed), strategy=strategy, **kwargs)
    play = hasattr(expert, "finished")
    obs_l, act_l, rew_l, term_l, succ_l, flags_l = [obs[0].numpy()], [], [], [], [], []
    first = None
    for t in range(max_steps):
        action = expert.act()
        obs, reward, terminated, _, info = env.step(torch.from_numpy(action)[None])
        obs_l.append(obs[0].numpy())
        act_l.append(action)
        rew_l.append(float(reward[0]))
        term_l.append(bool(terminated[0]))
        succ_l.append(bool(info["success"][0]))
        if play:
            flags_l.append([bool(info[f"{name}_now"][0]) for name in expert.subtasks])
        done = expert.finished() if play else succ_l[-1]
        if done and first is None:
            first = t
        if first is not None and t - first >= hold_steps:
            break
    if first is not None and not play:
        T = max(t for t, s in enumerate(succ_l) if s) + 1
        obs_l, act_l, rew_l, term_l, succ_l = obs_l[: T + 1], act_l[:T], rew_l[:T], term_l[:T], succ_l[:T]
    T = len(act_l)
    truncated = np.zeros(T, bool)
    truncated[-1] = True  # the episode was cut here, by the time limit or after the hold
    success = first is not None and (not play or len(expert.completed) == expert.strategy.count(">") + 1)
    ep = dict(
        obs=np.stack(obs_l).astype(np.float32),
        actions=np.stack(act_l).astype(np.float32),
        rewards=np.asarray(rew_l, np.float32),
        terminated=np.asarray(term_l, bool),
        truncated=truncated,
        success=np.asarray(succ_l, bool),
        meta=dict(
            episode_seed=seed,
            strategy=expert.strategy,
            speed=round(expert.speed, 4),
            noise=round(expert.noise, 4),
            elapsed_steps=T,
            first_success_step=first,
            success=success,
        ),
    )
    if play:
        ep["subtasks"] = np.asarray(flags_l, bool)
        ep["meta"]["completed"] = list(expert.completed)
    return ep


def _worker_init(task: str, exact: bool) -> None:
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    _WORKER["env"] = _make_env(task, exact)
    _WORKER["task"] = task


def _worker_attempt(job: tuple) -> tuple[int, dict]:
    attempt, seed, parts, max_steps, hold_steps, subtasks = job
    ep = run_episode(_WORKER["env"], _WORKER["task"], seed, max_steps, hold_steps, subtasks=subtasks)
    meta = ep.pop("meta")
    with atomic_path(Path(parts) / f"attempt_{attempt:07d}.npz") as tmp:  # a part is either whole or absent
        np.savez(tmp, meta=json.dumps(meta), **ep)
    return attempt, meta


def _read_part(path: Path) -> tuple[dict, dict]:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        ep = {k: z[k] for k in z.files if k != "meta"}
    return ep, meta


def collect(
    task: str,
    episodes: int,
    out: str | os.PathLike,
    *,
    workers: int | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    hold_steps: int = 5,
    keep_failed: bool = False,
    exact: bool = False,
    subtasks: tuple[str, ...] | None = None,
) -> dict:
    """Generate ``episodes`` demonstrations of ``task`` into ``out`` (.h5 + .json); returns the statistics.

    ``exact`` rebuilds the scene before every attempt, which makes the file independent of the number of workers
    and of resumes (see the module docstring). ``subtasks`` limits ``PlayTable-v1``'s play to those sub-tasks.
    """
    subtasks = None if subtasks is None else tuple(subtasks)
    CollectConfig(task, episodes, str(out), workers, seed, max_steps, hold_steps, keep_failed, exact,
                  subtasks)  # checks
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for {task!r}; experts exist for: {', '.join(EXPERTS)}")
    if seed + 2 * episodes >= EPISODE_SEED_BASE:
        logger.warning("seeds from %d reach the evaluation's (>= %d): evaluation episodes may start where these "
                       "demonstrations did", seed, EPISODE_SEED_BASE)
    max_steps = max_steps or max_episode_steps(task)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = Path(str(out) + ".parts")
    config = dict(task=task, seed=seed, max_steps=max_steps, hold_steps=hold_steps, control_mode=CONTROL_MODE,
                  exact=exact)
    if subtasks is not None:
        config["subtasks"] = list(subtasks)
    if out.exists() and json_path(out).exists() and not parts.exists():  # a finished collection: not redone
        done = read_json(json_path(out), "delete it and the .h5 to collect again").get("generator", {})
        asked = dict(config, keep_failed=keep_failed, episodes=episodes)
        # the generator's record also holds statistics: compare the settings only ("subtasks" absent: all)
        fields = set(asked) | {"subtasks"}
        changed = config_differences({k: v for k, v in done.items() if k in fields}, asked,
                                     defaults=dict(exact=False, subtasks=None))
        if not changed:
            logger.info("%s already holds this collection (%d episodes); nothing to do", out, episodes)
            return {k: v for k, v in done.items() if k not in config}
        differ = ", ".join(f"{k}={done.get(k)!r}" for k in changed)
        raise FileExistsError(f"{out} already holds another collection ({differ}); delete it (and "
                              f"{json_path(out).name}) or pick another --out")
    parts.mkdir(exist_ok=True)
    # parts written before --exact existed record no "exact": they resume as exact=False
    check_config(parts / "config.json", config, hint="remove it or use those settings", defaults=dict(exact=False))

    done: dict[int, dict] = {}
    for path in sorted(parts.glob("attempt_*.npz")):
        if path.name.endswith(".tmp.npz"):
            path.unlink()
            continue
        try:
            done[int(path.stem.split("_")[1])] = _read_part(path)[1]
        except Exception:  # a part cut short by a crash before os.replace cannot exist; be safe anyway
            path.unlink()
    ok = lambda meta: meta["success"] or keep_failed  # noqa: E731
    workers = workers or max(1, (os.cpu_count() or 1))
    t0, resumed = time.time(), len(done)

    prefix = [0, 0]  # settled()'s answer so far: ``done`` only grows, so the gap-free prefix only lengthens

    def settled() -> tuple[int, int]:
        """(p, kept): attempts 0..p-1 are all done, kept of them are kept. The file is the first ``episodes`` kept
        attempts in attempt order, so it is complete once the gap-free prefix holds them: a later attempt that
        finished first cannot stand in for an earlier one still running (or lost to a kill)."""
        p, n = prefix
        while p in done and n < episodes:
            n += ok(done[p])
            p += 1
        prefix[:] = p, n
        return p, n

    kept, succeeded = sum(map(ok, done.values())), sum(m["success"] for m in done.values())

    bar = Progress(episodes, f"{task} demos", initial=settled()[1], unit="ep")
    # SAPIEN's renderer is not fork-safe. An executor rather than multiprocessing.Pool: a worker that cannot build
    # its env (or dies) breaks it with an error, where a pool starts replacements that fail the same way, forever.
    # At most 2 attempts per worker are in flight, so an interrupt or the end waits for few episodes.
    executor = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                   initargs=(task, exact))
    running: dict = {}
    try:
        while True:
            attempt, n = settled()
            if n >= episodes:
                break
            # the earliest attempts neither done nor running: the gaps a kill left first, then new ones
            in_flight = set(running.values())
            while len(running) < 2 * workers:
                while attempt in done or attempt in in_flight:
                    attempt += 1
                in_flight.add(attempt)
                running[executor.submit(_worker_attempt, (attempt, seed + attempt, str(parts), max_steps,
                                                          hold_steps, subtasks))] = attempt
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                del running[future]
                attempt, meta = future.result()
                done[attempt] = meta
                kept, succeeded = kept + ok(meta), succeeded + meta["success"]
            bar.set_postfix(attempt_success=f"{succeeded / len(done):.2f}")
            bar.set(min(kept, episodes))
    except BrokenProcessPool as err:
        raise RuntimeError(f"a {task} collection worker stopped: it could not build its env (its error is printed "
                           f"above) or it crashed; the attempts finished are kept in {parts}, and the same command "
                           "resumes them") from err
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
    bar.close()
    elapsed = time.time() - t0

    # merge the first `episodes` kept attempts, in attempt order (all attempts before the last are done)
    chosen = [a for a in sorted(done) if ok(done[a])][:episodes]
    last = chosen[-1]
    attempted = list(range(last + 1))
    episodes_meta = []
    with atomic_path(out) as tmp, create_file(tmp) as h5:
        for i, a in enumerate(chosen):
            ep, meta = _read_part(parts / f"attempt_{a:07d}.npz")
            write_episode(h5, i, ep)
            episodes_meta.append(
                dict(
                    episode_id=i,
                    episode_seed=meta["episode_seed"],
                    reset_kwargs=dict(seed=meta["episode_seed"]),
                    control_mode=CONTROL_MODE,
                    elapsed_steps=meta["elapsed_steps"],
                    info=dict(success=meta["success"]),
                    **{k: meta[k] for k in ("success", "strategy", "speed", "noise", "first_success_step", "completed")
                       if k in meta},
                )
            )
    per_strategy: dict[str, list[bool]] = defaultdict(list)
    for a in attempted:
        per_strategy[done[a]["strategy"]].append(done[a]["success"])
    stats = dict(
        episodes=len(chosen),
        attempts=len(attempted),
        attempt_success_rate=float(np.mean([done[a]["success"] for a in attempted])),
        kept_success_rate=float(np.mean([done[a]["success"] for a in chosen])),
        per_strategy={
            s: dict(attempts=len(v), attempt_success_rate=float(np.mean(v))) for s, v in sorted(per_strategy.items())
        },
        mean_length=float(np.mean([done[a]["elapsed_steps"] for a in chosen])),
        workers=workers,
        wall_time_s=round(elapsed, 1),
        resumed_attempts=resumed,
        episodes_per_min=round(60 * (len(done) - resumed) / elapsed, 1) if elapsed > 0 else None,
    )
    metadata = dict(
        env_info=dict(
            env_id=task,
            max_episode_steps=max_steps,
            env_kwargs=dict(
                obs_mode="state",
                control_mode=CONTROL_MODE,
                reward_mode=REWARD_MODE,
                sim_backend="physx_cpu",
                render_backend="cpu",
                # what an --exact file was recorded with; ManiSkill's replay_trajectory makes its env with these
                # kwargs, so it too replays every episode in a fresh scene (and then reproduces each one)
                **(dict(reconfiguration_freq=1) if exact else {}),
            ),
        ),
        source_type="scripted",
        source_desc="torchrl_playbook.data.experts: scripted pd_ee_delta_pose experts, multi-strategy, mixed speed/noise",
        generator=dict(config, keep_failed=keep_failed, **stats),
        episodes=episodes_meta,
    )
    write_json(metadata, json_path(out), indent=1)
    shutil.rmtree(parts)
    logger.info("wrote %s: %s", out, stats)
    return stats


@dataclass
class CollectConfig:
    """What to generate, and where."""

    task: Literal[tuple(sorted(EXPERTS))] = tyro.MISSING  # type: ignore[valid-type]
    """task with a scripted expert"""
    episodes: int = 1000
    """successful episodes to keep"""
    out: str = tyro.MISSING
    """output .h5 (a .json is written beside it)"""
    workers: int | None = None
    """processes (default: all cores)"""
    seed: int = 0
    """seed of attempt 0; attempt j uses seed + j"""
    max_steps: int | None = None
    """episode limit (default: the task's registered one)"""
    hold_steps: int = 5
    """steps recorded after the first success"""
    keep_failed: bool = False
    """keep failed attempts too"""
    exact: bool = False
    """rebuild the scene before every attempt: bit-exact regeneration, about 4.5x slower"""
    subtasks: tuple[str, ...] | None = None
    """PlayTable-v1 only: play with these sub-tasks alone (each episode does 2 or more of them in random order, or
    the one given), e.g. the datasets of continual learning"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "episodes")
        positive(self, "workers", "max_steps", optional=True)
        check_range(self, "seed", 0, integer=True)
        check_range(self, "hold_steps", 0, integer=True)
        if self.subtasks is not None:
            from torchrl_playbook.envs.play_table import SUBTASKS

            if self.task != "PlayTable-v1":
                raise FieldError(self, "subtasks", f"only PlayTable-v1 has sub-tasks, not {self.task}")
            unknown = [s for s in self.subtasks if s not in SUBTASKS]
            if unknown or not self.subtasks or len(set(self.subtasks)) != len(self.subtasks):
                raise FieldError(self, "subtasks", f"must name different sub-tasks of {', '.join(SUBTASKS)}; got "
                                 f"{list(self.subtasks)}")


def main(argv=None) -> None:
    cfg = cli(CollectConfig, argv=argv, description=__doc__.split("\n\n")[0],
              prog="python -m torchrl_playbook.data.collect")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        stats = collect(
            cfg.task, cfg.episodes, cfg.out, workers=cfg.workers, seed=cfg.seed, max_steps=cfg.max_steps,
            hold_steps=cfg.hold_steps, keep_failed=cfg.keep_failed, exact=cfg.exact, subtasks=cfg.subtasks,
        )
    except (FileExistsError, ConfigMismatchError) as e:  # bad input: one line, status 2
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    json.dump(stats, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
