"""Learning curve of the main job: Playbook+BC success against playbook training steps, per seed.

    python benchmarks/learning_curve.py --points 5000 10000 20000 30000 --seeds 0 1 2 --job.threads 1
    python benchmarks/learning_curve.py --report-only          # the table from finished points

One playbook per seed trains to the last point (its dead-play reseeding schedule is that of the last point's
length); at each point its weights are kept (``OUT/seed{k}/at_{steps}/playbook.pt``) and the rest of the main
job runs from them: conversion, play BC per task, evaluation on the main job's episodes. A killed run started
again resumes the playbook from its checkpoint and skips finished points. Writes ``OUT/learning_curve.md``
(mean ± std over seeds of each point's per-seed success rate) and ``OUT/learning_curve.png``.
"""
from __future__ import annotations

import dataclasses
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchrl_playbook.checks import FieldError, run_checks
from torchrl_playbook.config import PlaybookBCConfig, cli, replace
from torchrl_playbook.evaluation import evaluate_task
from torchrl_playbook.io import atomic_save, read_json, write_json, written
from torchrl_playbook.training.trainer import load_checkpoint
from torchrl_playbook.pipeline import (
    Run, build_playbook, convert, load_data, open_run, playbook_bc_policy, train_play_bc, train_playbook,
)


@dataclass
class LearningCurveConfig:
    """Success against playbook training steps (the main job's config otherwise)."""

    points: tuple[int, ...] = (5_000, 10_000, 20_000, 30_000)
    """playbook steps at which the main job's later stages run and are evaluated"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds"""
    out: str = "results/learning_curve"
    """output folder"""
    report_only: bool = False
    """train nothing: write the table from the finished points"""
    job: PlaybookBCConfig = field(default_factory=PlaybookBCConfig)

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if not self.points or self.points[0] < 1 or list(self.points) != sorted(set(self.points)):
            raise FieldError(self, "points", f"must be >= 1 and increase strictly, got {self.points}")


def run_seed(cfg: LearningCurveConfig, seed: int) -> None:
    job = replace(cfg.job, dict(seed=seed, playbook=dict(steps=cfg.points[-1])))
    job = dataclasses.replace(job, run=dataclasses.replace(job.run, run_dir=str(Path(cfg.out) / f"seed{seed}")))
    run = open_run(job, "learning_curve", seed, job.run)
    demos = load_data(job.data, run, job.playbook.horizon)
    run.record_config()
    for steps in cfg.points:
        point = Run(dir=run.dir / f"at_{steps}", progress=run.progress)
        if all((point.dir / "eval" / f"{t}.json").exists() for t in demos.tasks):
            continue
        weights = point.dir / "playbook.pt"
        if weights.exists():
            playbook = build_playbook(job.playbook, demos)
            playbook.load_state_dict(torch.load(weights, weights_only=True))
        else:
            trained = run.dir / "checkpoints" / "playbook.pt"
            reached = load_checkpoint(trained)["step"] if trained.exists() else 0
            if reached > steps:  # training only goes on: the weights of this point are gone
                raise FieldError(cfg, "points", f"{steps} is below the {reached} steps {run.dir}'s playbook has "
                                 "trained, and it has no saved weights there: pick points above it, or another --out")
            playbook = train_playbook(job.playbook, demos, run, stop_at=steps)
            atomic_save(playbook.state_dict(), weights)
        playbook.eval()
        start = time.time()
        state_play = convert(playbook, demos, point, job.play_bc.window_stride)
        selectors = train_play_bc(job.play_bc, state_play, playbook, point)
        for task_id, task in enumerate(demos.tasks):
            def policy(env, bc=selectors[task], task_id=task_id):
                return playbook_bc_policy(playbook, bc, task_id, env.action_spec)
            evaluate_task(policy, task, demos.obs_dim, job.eval, point.dir / "eval", run.progress)
        write_json(dict(after_playbook_s=time.time() - start), point.dir / "timings.json")


def report(cfg: LearningCurveConfig) -> str:
    found = {}
    for steps in cfg.points:
        for seed in cfg.seeds:
            for f in written(Path(cfg.out) / f"seed{seed}" / f"at_{steps}" / "eval", "*.json"):
                s = read_json(f)
                found.setdefault(f.stem, {}).setdefault(steps, []).append(s["success_once"])
    tasks = sorted(found)
    lines = ["| playbook steps | " + " | ".join(f"{t} (seeds)" for t in tasks) + " |",
             "|---|" + "---|" * len(tasks)]
    for steps in cfg.points:
        cells = []
        for t in tasks:
            v = found[t].get(steps, [])
            cells.append(f"{np.mean(v):.2f} ± {np.std(v):.2f} ({len(v)})" if v else "-")
        lines.append(f"| {steps} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    (Path(cfg.out) / "learning_curve.md").write_text(table + "\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for t in tasks:
            xs = [s for s in cfg.points if found[t].get(s)]
            m = np.array([np.mean(found[t][s]) for s in xs])
            sd = np.array([np.std(found[t][s]) for s in xs])
            ax.errorbar(xs, m, yerr=sd, marker="o", capsize=3, label=t)
        ax.set_xlabel("playbook training steps"), ax.set_ylabel("success_once"), ax.set_ylim(0, 1)
        ax.legend(), fig.tight_layout(), fig.savefig(Path(cfg.out) / "learning_curve.png", dpi=120)
    except ImportError:
        pass
    return table


def main(argv=None) -> None:
    cfg = cli(LearningCurveConfig, argv=argv, description=__doc__)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    if not cfg.report_only:
        for seed in cfg.seeds:
            run_seed(cfg, seed)
    print(report(cfg))


if __name__ == "__main__":
    sys.exit(main())
