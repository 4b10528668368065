"""How much of an episode depends on the episodes run before it in the same ManiSkill CPU scene.

    python benchmarks/scene_carryover.py --task PushCube-v1 --episodes 30

Runs the scripted expert on seeds ``--seed .. --seed + episodes - 1`` in one env three times (forward,
reversed, shuffled), once as the generator does by default and once with the scene rebuilt before every attempt
(``collect --exact``), and prints how many seeds took another trajectory in some order, and the time per attempt.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from torchrl_playbook.config import cli
from torchrl_playbook.data.collect import _make_env, run_episode


@dataclass
class SceneCarryoverConfig:
    """Which task and seeds to run."""

    task: str = "PushCube-v1"
    """ManiSkill task with a scripted expert"""
    episodes: int = 30
    """seeds to run, from --seed on"""
    seed: int = 1_000_000
    """first seed"""


def main(argv=None) -> None:
    cfg = cli(SceneCarryoverConfig, argv=argv, description=__doc__.split("\n\n")[0])
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    seeds = list(range(cfg.seed, cfg.seed + cfg.episodes))
    orders = [seeds, seeds[::-1], np.random.default_rng(0).permutation(seeds).tolist()]
    for exact in (False, True):
        env = _make_env(cfg.task, exact)
        runs, t = [], time.perf_counter()
        for order in orders:
            runs.append({s: run_episode(env, cfg.task, s, 50, 5)["obs"] for s in order})
        per_attempt = (time.perf_counter() - t) / (len(orders) * len(seeds))
        env.close()
        differ = sum(any(r[s].shape != runs[0][s].shape or not np.array_equal(r[s], runs[0][s]) for r in runs[1:])
                     for s in seeds)
        print(f"{'exact' if exact else 'default'}: {differ} of {len(seeds)} seeds differ with the order; "
              f"{per_attempt:.3f} s per attempt")


if __name__ == "__main__":
    main()
