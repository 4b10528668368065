"""How each planning set of a recipes/extend_play_table.py run rates each goal sub-task: Psi_i's max over plays of
Q(s, g, .), averaged over the states of the last step's first play episodes (every H-th) and over the cached
1-chain scenarios' goals of that sub-task. MCTS chooses among the sets by these values at its leaves, so a set
whose Psi never saw a sub-task yet rates it as high as the set that learned it competes on equal terms.

    python benchmarks/set_values.py --run-dir results/play_table/runs/extend300_seed0_ext15k

Every Psi_i is read from the run's checkpoint (``checkpoints/psi_step{i}.pt``, by ``load_planning_set``); nothing is
trained or written.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import h5py
import torch
import torch.nn.functional as F

from torchrl_playbook.config import PlaybookTrainConfig, cli, replace
from torchrl_playbook.io import read_json
from torchrl_playbook.pipeline.extend import load_planning_set, read_play_table_run


@dataclass
class SetValuesConfig:
    """Each planning set's max-Q per goal sub-task."""

    run_dir: str = "results/play_table/runs/extend300_seed0_ext15k"
    """a recipes/extend_play_table.py run folder whose every step's Psi is trained"""
    episodes: int = 40
    """the first this many episodes of the last step's file give the states"""


def main(argv=None) -> None:
    cfg = cli(SetValuesConfig, argv=argv, description=__doc__)
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir)
    config, files, demos, scenarios = read_play_table_run(run_dir, Path("/tmp/set_values"))
    H = replace(PlaybookTrainConfig(), config["playbook"]).horizon
    D = demos[0].obs_dim
    meta = read_json(files[-1].with_suffix(".json"))["episodes"]
    with h5py.File(files[-1]) as f:
        obs = torch.cat([torch.from_numpy(f[f"traj_{e['episode_id']}/obs"][()][::H])
                         for e in meta[:cfg.episodes]]).float()
    obs = F.pad(obs, (0, D - obs.shape[-1]))
    out = {}
    for k in range(len(files)):
        _, psi, _ = load_planning_set(run_dir, k, demos)
        by = defaultdict(list)
        with torch.no_grad():
            for s in scenarios:
                g = F.pad(s["goal"].float(), (0, D - s["goal"].shape[-1])).expand(len(obs), -1)
                by[s["subtasks"][0]].append(psi.q_values(obs, g).max(-1).values.mean().item())
        out[k] = {t: sum(v) / len(v) for t, v in by.items()}
    print("| goal sub-task | " + " | ".join(f"Psi_{k} mean max Q" for k in out) + " |\n|" + "---|" * (len(out) + 1))
    for t in sorted(out[0]):
        print(f"| {t} | " + " | ".join(f"{out[k][t]:.3f}" for k in out) + " |")


if __name__ == "__main__":
    main()
