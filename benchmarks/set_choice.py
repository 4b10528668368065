"""Which planning set MCTS's executed play comes from, per critic (``--mcts.critic``), on a
recipes/extend_play_table.py run: from the first state of each of the last step's first play episodes toward the
cached 1-chain scenarios' goals of each sub-task, MCTS over every step's set, against MCTS over the newest set
alone. Per goal sub-task and critic: the share of first plays from each set, the share of root visits each set
got, and the gap between the sets' mean values at the root, beside the spread of the values there (the UCB term
that chooses a set is about 1 after 16 searches).

    python benchmarks/set_choice.py --run-dir results/play_table/runs/extend300_seed0_ext15k [--normalize]

Every set is read from the run's checkpoints (``load_planning_set``); nothing is trained or written.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import h5py
import torch
import torch.nn.functional as F

from torchrl_playbook.config import cli
from torchrl_playbook.io import read_json
from torchrl_playbook.pipeline.extend import load_planning_set, read_play_table_run
from torchrl_playbook.planning import PsiGreedy
from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

CRITICS = ("own", "last", "gain")


@dataclass
class SetChoiceConfig:
    """The set MCTS's first play comes from, per critic."""

    run_dir: str = "results/play_table/runs/extend300_seed0_ext15k"
    """a recipes/extend_play_table.py run folder whose every planning set is trained"""
    starts: int = 4
    """start states: the first state of each of the last step's first this many episodes"""
    goals: int = 10
    """goals per sub-task: its first this many cached 1-chain scenarios"""
    normalize: bool = False
    """min-max normalize the values inside every search (``--mcts.normalize``)"""
    seed: int = 0


def main(argv=None) -> None:
    cfg = cli(SetChoiceConfig, argv=argv, description=__doc__)
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir)
    config, files, demos, scenarios = read_play_table_run(run_dir, Path("/tmp/set_choice"))
    sets = []
    for k in range(len(files)):
        _, psi, delta = load_planning_set(run_dir, k, demos)
        sets.append(PlanningSet(delta, PsiGreedy(psi).q_values))
    D = demos[0].obs_dim
    meta = read_json(files[-1].with_suffix(".json"))["episodes"]
    with h5py.File(files[-1]) as f:
        starts = torch.stack([torch.from_numpy(f[f"traj_{e['episode_id']}/obs"][0]) for e in meta[:cfg.starts]]).float()
    starts = F.pad(starts, (0, D - starts.shape[-1]))
    mcts = {k: v for k, v in config["mcts"].items() if k in MCTSConfig.__dataclass_fields__}
    mcts.update(normalize=cfg.normalize)
    mcts.pop("critic", None)
    mcts.pop("goal_support", None)  # the sets here carry no state ranges: the searches of App. E
    g = torch.Generator().manual_seed(cfg.seed)
    by_task = defaultdict(list)
    for s in scenarios:
        by_task[s["subtasks"][0]].append(F.pad(s["goal"].float(), (0, D - s["goal"].shape[-1])))
    last = len(sets) - 1
    print(f"| goal sub-task | critic | first play from set {last} | ... same play as set {last} alone | "
          f"root visits to set {last} | mean value, set 0 - set {last} | spread of root values |\n|" + "---|" * 7)
    for task in sorted(by_task):
        stats = defaultdict(list)
        for goal in by_task[task][:cfg.goals]:
            for o in starts:
                alone = MCTSPlanner([sets[-1]], MCTSConfig(**mcts), generator=g).plan(o, goal)[0][0][1]
                for critic in CRITICS:
                    root = MCTSPlanner(sets, MCTSConfig(**mcts, critic=critic), generator=g).search(o, goal)
                    (i, a), _ = max(root.children.items(), key=lambda kv: kv[1].value)
                    stats[critic, 0].append(float(i == last))
                    stats[critic, 1].append(float(i == last and a == alone))
                    stats[critic, 2].append(root.set_visits.get(last, 0) / sum(root.set_visits.values()))
                    mean = {j: root.set_values[j] / root.set_visits[j] for j in root.set_visits}
                    stats[critic, 3].append(mean.get(0, float("nan")) - mean.get(last, float("nan")))
                    values = [c.value for c in root.children.values()]
                    stats[critic, 4].append(max(values) - min(values))
        for critic in CRITICS:
            row = [sum(stats[critic, j]) / len(stats[critic, j]) for j in range(5)]
            print(f"| {task} | {critic} | {row[0]:.2f} | {row[1]:.2f} | {row[2]:.2f} | {row[3]:+.4f} | {row[4]:.4f} |",
                  flush=True)


if __name__ == "__main__":
    main()
