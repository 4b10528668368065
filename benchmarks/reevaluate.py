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

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro

from torchrl_playbook.baselines import action_spec, make_baseline, recorded_config
from torchrl_playbook.benchmarking.table18 import cell_path
from torchrl_playbook.config import DataConfig, EvalConfig, cli
from torchrl_playbook.evaluation import evaluate_task
from torchrl_playbook.pipeline import Run, load_data, load_playbook_bc, playbook_bc_policy
from torchrl_playbook.training import load_checkpoint


@dataclass
class ReevaluateConfig:
    """Which finished cells to evaluate again, and on which episodes."""

    out: tyro.conf.Positional[Path] = tyro.MISSING
    """a --out folder of benchmarks/table18.py"""
    methods: tuple[str, ...] = ("bc", "cql", "iql", "playbook_bc")
    """methods whose cells are evaluated"""
    tasks: tuple[str, ...] = ("PushCube-v1", "LiftPegUpright-v1")
    """tasks whose cells are evaluated"""
    train_seeds: tuple[int, ...] = (0,)
    """training seeds whose cells are evaluated"""
    eval_seed: int = 3
    """evaluation seed of the new episodes"""
    episodes: int = 100
    """episodes per cell"""
    data_dir: str = "datasets"
    """folder of the baselines' demonstrations (TASK.h5)"""
    replan_every: Optional[int] = None
    """Playbook+BC: re-choose the play every K steps (default: the playbook's window H)"""
    fresh_scene: bool = False
    """rebuild the scene before every episode (table18 runs a cell's episodes in one scene)"""


def cell_policy(out: Path, method: str, task: str, seed: int, cell: dict, data_dir: str, demos_cache: dict,
                replan_every: int | None = None):
    """``(make_policy, obs_dim, demos)`` of a finished cell: its trained policy, loaded from the run's checkpoint,
    and the demonstrations it was trained on (shared through ``demos_cache``: a playbook's data, all tasks'
    files, is loaded once for all its tasks)."""

    def demonstrations(data: DataConfig):
        if data.files not in demos_cache:
            scratch = out / "reevaluated" / "buffers" / str(len(demos_cache))
            demos_cache[data.files] = load_data(data, Run(scratch), horizon=1)
        return demos_cache[data.files]

    if method == "playbook_bc":
        pb, selectors, tasks, config = load_playbook_bc(out / "runs" / f"playbook_bc__{seed}" / "checkpoints"
                                                        / "playbook_bc.pt")
        bc, task_id = selectors[task], tasks.index(task)
        return ((lambda env: playbook_bc_policy(pb, bc, task_id, env.action_spec, replan_every)), pb.config.obs_dim,
                demonstrations(DataConfig.from_dict(config["data"])))
    demos = demonstrations(DataConfig(files=(str(Path(data_dir) / f"{task}.h5"),)))
    run_dir = out / "runs" / f"{method}__{task}__{seed}"
    record = json.loads((run_dir / "config.json").read_text())["baseline"] if (run_dir / "config.json").exists() \
        else None
    # the actor as it was trained (a clip of its inputs, say): the run's record, not today's defaults
    baseline = make_baseline(method, recorded_config(record, hidden=cell["hidden"]), demos,
                             action_spec(demos.action_dim))
    state = load_checkpoint(run_dir / "checkpoint.pt")
    baseline.loss.load_state_dict(state["module"])
    actor = baseline.actor.eval()
    return (lambda env: actor), demos.obs_dim, demos


def main(argv=None) -> None:
    cfg = cli(ReevaluateConfig, argv=argv, description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    rows, cache = [], {}
    for method in cfg.methods:
        for task in cfg.tasks:
            for seed in cfg.train_seeds:
                cp = cell_path(cfg.out, method, task, seed)
                if not cp.exists():
                    continue
                cell = json.loads(cp.read_text())
                make_policy, obs_dim, demos = cell_policy(cfg.out, method, task, seed, cell, cfg.data_dir, cache,
                                                          cfg.replan_every)
                eval_cfg = EvalConfig(episodes=cfg.episodes, seed=cfg.eval_seed, video=False,
                                      fresh_scene=cfg.fresh_scene)
                data_seeds = demos.episode_seeds(task)
                orig_seen = sum(s in data_seeds for s in cell["episode_seeds"])
                tag = f"__replan{cfg.replan_every}" if cfg.replan_every and method == "playbook_bc" else ""
                tag += "__fresh" if cfg.fresh_scene else ""
                out_dir = cfg.out / "reevaluated" / f"{method}__{task}__{seed}__eval{cfg.eval_seed}{tag}"
                new = evaluate_task(make_policy, task, obs_dim, eval_cfg, out_dir, progress=True, demos=demos)
                rows.append(dict(method=method, task=task, train_seed=seed, orig=cell["success_once"],
                                 orig_seen=orig_seen, orig_n=cell["episodes"], eval_seed=cfg.eval_seed,
                                 new=new["success_once"], new_seen=new.get("seen_initial_states"),
                                 new_n=new["episodes"]))
    print("| method | task | train seed | success (eval seed = train seed) | seen | "
          f"success (eval seed {cfg.eval_seed}) | seen |\n| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['method']} | {r['task']} | {r['train_seed']} | {r['orig']:.2f} | {r['orig_seen']}/{r['orig_n']} "
              f"| {r['new']:.2f} | {r['new_seen']}/{r['new_n']} |")
    if rows:
        tag = (f"_replan{cfg.replan_every}" if cfg.replan_every else "") + ("_fresh" if cfg.fresh_scene else "")
        (cfg.out / "reevaluated" / f"summary_eval{cfg.eval_seed}{tag}.json").write_text(json.dumps(rows, indent=1))
        diff = np.array([r["new"] - r["orig"] for r in rows])
        print(f"\nmean change {diff.mean():+.3f} over {len(rows)} cells")


if __name__ == "__main__":
    main()
