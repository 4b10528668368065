"""How reliably the scripted play expert does each PlayTable-v1 sub-task, and what the order of push_a and stack_c
does to the end state.

    python benchmarks/play_table_expert.py --episodes 20

Each plan runs from the same initial states (ManiSkill seeds 0..episodes-1, a fresh scene each); prints, per plan,
the share of episodes in which every planned sub-task held when the expert finished it, the share in which each
sub-task holds at the end, and the mean episode length.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchrl_playbook.config import cli
from torchrl_playbook.data.experts import PlayTableExpert
from torchrl_playbook.envs import ManiSkillEnv
from torchrl_playbook.envs.play_table import SUBTASKS

PLANS = [["push_a"], ["pull_b"], ["stack_c"], ["press_button"], ["push_a", "stack_c"], ["stack_c", "push_a"]]


@dataclass
class ExpertConfig:
    """Expert reliability on PlayTable-v1."""

    episodes: int = 20
    """initial states per plan"""


def main(argv=None) -> None:
    cfg = cli(ExpertConfig, argv=argv, description=__doc__)
    env = ManiSkillEnv("PlayTable-v1", max_episode_steps=10**6, reconfiguration_freq=1)
    print(f"| plan | all planned done when finished | holding at the end ({', '.join(SUBTASKS)}) | steps |")
    print("|---|---|---|---|")
    try:
        for plan in PLANS:
            done, held, steps = [], [], []
            for seed in range(cfg.episodes):
                env.set_seed(seed)
                td = env.reset()
                expert = PlayTableExpert(env.unwrapped, np.random.default_rng(seed), plan=plan)
                t = 0
                while not expert.finished() and t < 600:
                    td["action"] = torch.from_numpy(expert.act())[None]
                    td = env.step(td)["next"].clone()
                    t += 1
                done.append(expert.completed == plan)
                held.append(env.unwrapped.conditions()[0].numpy())
                steps.append(t)
            end = " / ".join(f"{v:.2f}" for v in np.mean(held, 0))
            print(f"| {' > '.join(plan)} | {np.mean(done):.2f} | {end} | {np.mean(steps):.0f} |")
    finally:
        env.close()


if __name__ == "__main__":
    main()
