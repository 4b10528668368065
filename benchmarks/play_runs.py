"""How often a selector keeps its play from one choice to the next, from a planning run's evaluation files.

    python benchmarks/play_runs.py --evals results/play_table/runs/seed*_pb30k_plain/eval/gcbc_k3.json

For each file group (the files given, read together) it prints the share of choices that repeat the previous
choice, and the longest run of one play per episode (in choices; a choice holds its play for ``--every`` steps,
the playbook's window H): its median, mean and the share of episodes with a run of at least ``--long``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from torchrl_playbook.config import cli
from torchrl_playbook.io import read_json


@dataclass
class PlayRunsConfig:
    """Play persistence in evaluation files."""

    evals: list[str] = field(default_factory=list)
    """eval/{selector}_k{k}.json files of maniskill_plan runs, read together"""
    every: int = 10
    """steps a choice holds its play (the run's replan interval)"""
    long: int = 8
    """a run of at least this many choices counts as long"""


def runs(plays: list[int], every: int) -> tuple[list[bool], int]:
    """The choices' repeats of the previous choice and the longest run of one play, in choices."""
    choices = plays[::every]
    repeats = [a == b for a, b in zip(choices, choices[1:])]
    longest = current = 1
    for same in repeats:
        current = current + 1 if same else 1
        longest = max(longest, current)
    return repeats, longest


def main(argv=None) -> None:
    cfg = cli(PlayRunsConfig, argv=argv, description=__doc__)
    if not cfg.evals:
        raise SystemExit("--evals: give at least one eval/{selector}_k{k}.json file")
    repeats, longest = [], []
    for path in cfg.evals:
        for episode in read_json(path)["results"]:
            r, n = runs(episode["plays"], cfg.every)
            repeats += r
            longest.append(n)
    longest = np.array(longest)
    print(f"{len(longest)} episodes from {len(cfg.evals)} file(s): the previous choice's play again in "
          f"{np.mean(repeats):.3f} of choices; longest run median {np.median(longest):.0f}, mean "
          f"{longest.mean():.1f} choices; runs of >= {cfg.long}: {np.mean(longest >= cfg.long):.2f} of episodes")


if __name__ == "__main__":
    main()
