"""How each planning set of a recipes/extend_play_table.py run rates each goal sub-task: Psi_i's max over plays of
Q(s, g, .), averaged over the states of the last step's first 40 play episodes (every H-th) and over the cached
1-chain scenarios' goals of that sub-task. MCTS chooses among the sets by these values at its leaves, so a set
whose Psi never saw a sub-task yet rates it as high as the set that learned it competes on equal terms.

    python benchmarks/set_values.py results/play_table/runs/extend300_seed0_ext15k

Psi_i is loaded from the run's finished checkpoint (``checkpoints/psi_step{i}.pt``); the state-play conversions it
needs are written to the run's buffers under their own names.
"""
import importlib.util
import sys
from collections import defaultdict
from pathlib import Path

import h5py
import torch

spec = importlib.util.spec_from_file_location(
    "extend_play_table", Path(__file__).resolve().parents[1] / "recipes" / "extend_play_table.py")
recipe = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = recipe
spec.loader.exec_module(recipe)
from torchrl_playbook.config import DataConfig, replace  # noqa: E402
from torchrl_playbook.io import read_json  # noqa: E402
from torchrl_playbook.pipeline import Run, convert, load_data, train_psi  # noqa: E402
from torchrl_playbook.pipeline.extend import load_grown_playbook  # noqa: E402

torch.set_num_threads(1)
run_dir = Path(sys.argv[1])
recorded = read_json(run_dir / "config.json")  # the run's config, as it trained (lists recorded as lists)
cfg = replace(recipe.ExtendPlanConfig(), {k: v for k, v in recorded.items() if k in
                                          ("steps", "episodes", "data_dir", "playbook", "psi", "scenarios")})

run = Run(dir=run_dir, progress=False)
files = [recipe.step_file(cfg.data_dir, s) for s in cfg.steps]
demos = [load_data(DataConfig(files=(str(f),)), run, cfg.playbook.horizon, buffer=f"pre_demos_step{i}")
         for i, f in enumerate(files)]
cache = Path(cfg.scenarios.cache_dir or run_dir / "scenarios")  # where the recipe put them
scen = torch.load(cache / f"k1_n{cfg.scenarios.scenarios}.pt", weights_only=True)["scenarios"]
H, D = cfg.playbook.horizon, demos[0].obs_dim
meta = read_json(files[1].with_suffix(".json"))["episodes"]
with h5py.File(files[1]) as f:
    obs = torch.cat([torch.from_numpy(f[f"traj_{e['episode_id']}/obs"][()][::H]) for e in meta[:40]]).float()
obs = torch.nn.functional.pad(obs, (0, D - obs.shape[-1]))
out = {}
for k in range(len(cfg.steps)):
    pb, sizes = load_grown_playbook(run_dir, k, demos)
    sp = convert(pb, demos[k], run, name=f"sv_state_play_step{k}")
    psi = train_psi(cfg.psi, sp, pb, run, name=f"psi_step{k}")
    by = defaultdict(list)
    with torch.no_grad():
        for s in scen:
            g = torch.nn.functional.pad(s["goal"].float(), (0, D - s["goal"].shape[-1]))
            q = psi.q_values(obs, g.expand(len(obs), -1))
            by[s["subtasks"][0]].append(q.max(-1).values.mean().item())
    out[k] = {t: sum(v) / len(v) for t, v in by.items()}
print("| goal sub-task | " + " | ".join(f"Psi_{k} mean max Q" for k in out) + " |\n|" + "---|" * (len(out) + 1))
for t in sorted(out[0]):
    print(f"| {t} | " + " | ".join(f"{out[k][t]:.3f}" for k in out) + " |")
