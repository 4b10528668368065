"""Evaluate the trained policies of finished Table-18 cells again, on other episode seeds.

    python benchmarks/reevaluate.py results/shipped --train-seeds 0 --eval-seed 3

``benchmarks/table18.py`` evaluates the policy of training seed s on the episodes of evaluation seed s. This
loads the policies of the cells in ``OUT/runs`` (baselines: ``checkpoint.pt``; Playbook+BC:
``checkpoints/playbook_bc.pt``), evaluates them with the same ``evaluate`` on ``--eval-seed``'s episodes and
prints, per cell, both success rates and how many of each set of episodes start where a demonstration did
(ManiSkill seed shared with the data: not held out). Results go to ``OUT/reevaluated/``.

``--replan-every K`` makes Playbook+BC re-choose its play every K steps instead of every window H (a
diagnostic: does a shorter window help through more frequent play choices alone?). ``--fresh-scene`` rebuilds
the scene before every episode; with ``--eval-seed`` equal to the training seed it measures how much a cell's
result owes to the simulator state its episodes pass on to each other.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_playbook.baselines import BaselineConfig, action_spec, make_baseline  # noqa: E402
from torchrl_playbook.benchmarking.table18 import cell_path  # noqa: E402
from torchrl_playbook.config import DataConfig, EvalConfig  # noqa: E402
from torchrl_playbook.evaluation import evaluate_task  # noqa: E402
from torchrl_playbook.pipeline import Run, load_data, load_playbook_bc, playbook_bc_policy  # noqa: E402


def cell_policy(out: Path, method: str, task: str, seed: int, cell: dict, data_dir: str, demos_cache: dict,
                replan_every: int | None = None):
    """``(make_policy, obs_dim, demos)`` of a finished cell: its trained policy, loaded from the run's checkpoint,
    and the demonstrations it was trained on (shared through ``demos_cache``: a playbook's data, all tasks'
    files, is loaded once for all its tasks)."""

    def demonstrations(files: tuple[str, ...]):
        if files not in demos_cache:
            scratch = out / "reevaluated" / "buffers" / str(len(demos_cache))
            demos_cache[files] = load_data(DataConfig(files=files), Run(scratch), horizon=1)
        return demos_cache[files]

    if method == "playbook_bc":
        pb, selectors, tasks, config = load_playbook_bc(out / "runs" / f"playbook_bc__{seed}" / "checkpoints"
                                                        / "playbook_bc.pt")
        bc, task_id = selectors[task], tasks.index(task)
        return ((lambda env: playbook_bc_policy(pb, bc, task_id, env.action_spec, replan_every)), pb.config.obs_dim,
                demonstrations(tuple(config["data"]["files"])))
    demos = demonstrations((str(Path(data_dir) / f"{task}.h5"),))
    baseline = make_baseline(method, BaselineConfig(hidden=cell["hidden"]), demos, action_spec(demos.action_dim))
    state = torch.load(out / "runs" / f"{method}__{task}__{seed}" / "checkpoint.pt", weights_only=False)
    baseline.loss.load_state_dict(state["module"])
    actor = baseline.actor.eval()
    return (lambda env: actor), demos.obs_dim, demos


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="a --out folder of benchmarks/table18.py")
    p.add_argument("--methods", nargs="+", default=["bc", "cql", "iql", "playbook_bc"])
    p.add_argument("--tasks", nargs="+", default=["PushCube-v1", "LiftPegUpright-v1"])
    p.add_argument("--train-seeds", nargs="+", type=int, default=[0])
    p.add_argument("--eval-seed", type=int, default=3)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--data-dir", default="datasets")
    p.add_argument("--replan-every", type=int, default=None,
                   help="Playbook+BC: re-choose the play every K steps (default: the playbook's window H)")
    p.add_argument("--fresh-scene", action="store_true",
                   help="rebuild the scene before every episode (table18 runs a cell's episodes in one scene)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    rows, cache = [], {}
    for method in args.methods:
        for task in args.tasks:
            for seed in args.train_seeds:
                cp = cell_path(args.out, method, task, seed)
                if not cp.exists():
                    continue
                cell = json.loads(cp.read_text())
                make_policy, obs_dim, demos = cell_policy(args.out, method, task, seed, cell, args.data_dir, cache,
                                                          args.replan_every)
                eval_cfg = EvalConfig(episodes=args.episodes, seed=args.eval_seed, video=False,
                                      fresh_scene=args.fresh_scene)
                data_seeds = demos.episode_seeds(task)
                orig_seen = sum(s in data_seeds for s in cell["episode_seeds"])
                tag = f"__replan{args.replan_every}" if args.replan_every and method == "playbook_bc" else ""
                tag += "__fresh" if args.fresh_scene else ""
                out_dir = args.out / "reevaluated" / f"{method}__{task}__{seed}__eval{args.eval_seed}{tag}"
                new = evaluate_task(make_policy, task, obs_dim, eval_cfg, out_dir, progress=True, demos=demos)
                rows.append(dict(method=method, task=task, train_seed=seed, orig=cell["success_once"],
                                 orig_seen=orig_seen, orig_n=cell["episodes"], eval_seed=args.eval_seed,
                                 new=new["success_once"], new_seen=new.get("seen_initial_states"),
                                 new_n=new["episodes"]))
    print("| method | task | train seed | success (eval seed = train seed) | seen | "
          f"success (eval seed {args.eval_seed}) | seen |\n| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['method']} | {r['task']} | {r['train_seed']} | {r['orig']:.2f} | {r['orig_seen']}/{r['orig_n']} "
              f"| {r['new']:.2f} | {r['new_seen']}/{r['new_n']} |")
    if rows:
        tag = (f"_replan{args.replan_every}" if args.replan_every else "") + ("_fresh" if args.fresh_scene else "")
        (args.out / "reevaluated" / f"summary_eval{args.eval_seed}{tag}.json").write_text(json.dumps(rows, indent=1))
        diff = np.array([r["new"] - r["orig"] for r in rows])
        print(f"\nmean change {diff.mean():+.3f} over {len(rows)} cells")


if __name__ == "__main__":
    main()
