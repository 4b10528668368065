"""Can a trained playbook's plays and primitives redo a PlayTable-v1 play episode? Each window of a recorded
episode is converted to its play (the playbook's embedding, as the state-play conversion does), and the
playbook then acts in ManiSkill from the episode's own initial state with exactly that play sequence, the
selector taken out of the question.

    python benchmarks/play_replay.py --run-dir results/play_table/runs/seed0 --episodes 40
    python benchmarks/play_replay.py --run-dir RUN --file 1   # episodes of the run's second data file
    python benchmarks/play_replay.py --run-dir EXT --file 1 --step 1   # a recipes/extend_play_table.py run, after step 1

Prints, per sub-task, how many of the episodes that did it in the data also have it done after the replay (held
at some step, as the data's flags count it). The shipped file is recorded with ``--exact``, so each episode's
seed gives its initial state in a fresh scene.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from torchrl_playbook.config import DataConfig, PlaybookTrainConfig, cli, replace
from torchrl_playbook.envs import ManiSkillEnv
from torchrl_playbook.envs.play_table import SUBTASKS, step_file
from torchrl_playbook.io import read_json
from torchrl_playbook.modules.policy import PLAY_INDEX, make_playbook_policy
from torchrl_playbook.pipeline import Run, build_playbook, load_data
from torchrl_playbook.pipeline.extend import load_grown_playbook


@dataclass
class ReplayConfig:
    """Open-loop play replay of recorded PlayTable-v1 episodes."""

    run_dir: str = "results/play_table/runs/seed0"
    """a maniskill_plan run folder (its checkpoints/playbook.pt and config.json), or a recipes/extend_play_table.py
    one (with --step)"""
    episodes: int = 40
    """the first this many episodes of the file"""
    file: int = 0
    """which of the run's data files (its position in the run's --data.files, or its step) the episodes come from"""
    step: Optional[int] = None
    """for a recipes/extend_play_table.py run: act with the playbook as grown after this step (0: the base)"""


class _Sequence(TensorDictModuleBase):
    in_keys, out_keys = ["observation"], [PLAY_INDEX]

    def __init__(self, plays: torch.Tensor):
        super().__init__()
        self.plays, self.i = plays, 0

    def forward(self, td):
        td.set(PLAY_INDEX, self.plays[min(self.i, len(self.plays) - 1)].reshape(td.batch_size))
        self.i += 1
        return td


def main(argv=None) -> None:
    cfg = cli(ReplayConfig, argv=argv, description=__doc__)
    run_dir = Path(cfg.run_dir)
    config = read_json(run_dir / "config.json")
    grown = "extension" in config
    if grown != (cfg.step is not None):
        raise SystemExit(f"--step: {run_dir} is " + ("an extension run: name the step whose playbook acts" if grown
                                                      else "not an extension run (no 'extension' in its config.json)"))
    pb_cfg = replace(PlaybookTrainConfig(), config["playbook"])  # the model the run recorded
    scratch = Run(dir=Path("/tmp/play_replay"))
    if grown:
        files = [str(step_file(config["data_dir"], s)) for s in config["steps"]]
        if not 0 <= cfg.step < len(files):
            raise SystemExit(f"--step {cfg.step}: {run_dir / 'config.json'} has steps 0..{len(files) - 1}")
    else:
        files = list(DataConfig.from_dict(config["data"]).files)
    if not 0 <= cfg.file < len(files):
        raise SystemExit(f"--file {cfg.file}: {run_dir / 'config.json'} names {len(files)} data file(s)")
    source = Path(files[cfg.file])
    if grown:  # each step's data, as the recipe loaded it (the base is built on step 0's)
        demos = [load_data(DataConfig(files=(f,)), scratch, pb_cfg.horizon, buffer=f"demos_step{i}")
                 for i, f in enumerate(files[:cfg.step + 1])]
        playbook, _ = load_grown_playbook(run_dir, cfg.step, demos)
    else:
        demos = load_data(DataConfig.from_dict(config["data"]), scratch, pb_cfg.horizon)
        playbook = build_playbook(pb_cfg, demos)
        playbook.load_state_dict(torch.load(run_dir / "checkpoints" / "playbook.pt", weights_only=True)["module"])
        playbook.eval()
    H = playbook.horizon
    meta = read_json(source.with_suffix(".json"))["episodes"]
    env = ManiSkillEnv("PlayTable-v1", max_episode_steps=10**6, reconfiguration_freq=1)
    in_data, replayed = np.zeros(len(SUBTASKS)), np.zeros(len(SUBTASKS))
    with h5py.File(source) as f:
        for e in range(cfg.episodes):
            g = f[f"traj_{meta[e]['episode_id']}"]
            obs, act, flags = (torch.from_numpy(g[k][()]) for k in ("obs", "actions", "subtasks"))
            T = len(act) // H * H
            with torch.no_grad():
                td = playbook.embedding_module()(TensorDict(observation=obs[:T:H].float(),
                                                            action=act[:T].reshape(-1, H, act.shape[-1]).float(),
                                                            batch_size=[T // H]))
            policy = make_playbook_policy(playbook, _Sequence(td["play_index"]), spec=env.action_spec)
            env.set_seed(meta[e]["episode_seed"])
            state = env.reset()
            for _ in range(T):
                state = env.step(policy(state))["next"].clone()
            did = flags.any(0).numpy()
            done = np.array([bool(env.unwrapped.evaluate()[s][0]) for s in SUBTASKS])
            in_data += did
            replayed += did & done
    env.close()
    print("| sub-task | episodes doing it in the data | of those, done after the play replay |\n|---|---|---|")
    for i, s in enumerate(SUBTASKS):
        print(f"| {s} | {int(in_data[i])} | {int(replayed[i])} |")


if __name__ == "__main__":
    main()
