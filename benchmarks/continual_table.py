"""The paper's Table 3 over training seeds, from finished continual-learning runs: rows init, step 1..k (extension),
the fine-tuning reference's steps and the joint reference; columns the tasks; mean ± std over the runs given.

    python benchmarks/continual_table.py \
        --extension results/continual/runs/extend_seed0_own results/continual/runs/extend_seed1 \
        --finetune results/continual/runs/finetune_seed0_own results/continual/runs/finetune_seed1 \
        --joint results/continual/runs/joint_seed0 results/continual/runs/joint_seed1 \
        --out results/continual/table3

Each extension or fine-tuning run is one ``recipes/extend_playbook.py`` call (``eval/step{k}/{task}.json``), each
joint run one ``recipes/maniskill_bc.py`` call on every task's file (``eval/{task}.json``). Trains nothing; writes
``OUT.md`` and ``OUT.png`` (success per task after each step, with the joint reference as a line).

On PlayTable-v1 (``recipes/extend_play_table.py`` runs, the joint reference ``recipes/maniskill_plan.py
--selectors mcts`` on every step's data at once), the columns are the goal sub-tasks of the 1-chains and the
2-chains' average length:

    python benchmarks/continual_table.py --play-table results/play_table/runs/extend_seed0 \
        --joint results/play_table/runs/extend_seed0_joint --out results/play_table/table3

reads the evaluations of the paper's search; ``--critic``, ``--normalize`` and ``--goal-support`` read those the
recipe ran with ``--mcts.critic``, ``--mcts.normalize`` and ``--mcts.goal-support`` instead.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from torchrl_playbook.checks import FieldError, run_checks
from torchrl_playbook.config import cli
from torchrl_playbook.io import written
from torchrl_playbook.planning.mcts import CRITIC_SUFFIX, MCTSConfig, search_suffix
from torchrl_playbook.planning.scenarios import mean_std


@dataclass
class Table3Config:
    """Runs to aggregate (folders), and where to write."""

    extension: tuple[str, ...] = ()
    """extension runs, one per seed"""
    play_table: tuple[str, ...] = ()
    """PlayTable-v1 extension runs (recipes/extend_play_table.py), one per seed, instead of extension runs"""
    finetune: tuple[str, ...] = ()
    """fine-tuning runs, one per seed"""
    joint: tuple[str, ...] = ()
    """joint runs, one per seed"""
    out: str = "results/continual/table3"
    """output path without suffix"""
    metric: str = "success_once"
    """the evaluation summary's field"""
    critic: str = "own"
    """on PlayTable-v1, the search whose evaluations are read: ``--mcts.critic`` of the runs' evaluations"""
    normalize: bool = False
    """on PlayTable-v1, read the evaluations of ``--mcts.normalize``"""
    goal_support: Optional[float] = None
    """on PlayTable-v1, read the evaluations of ``--mcts.goal-support`` (MCTS over several sets)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if bool(self.extension) == bool(self.play_table):
            raise FieldError(self, "extension", "name the extension run folders, or --play-table's (not both)")
        if self.critic not in CRITIC_SUFFIX:
            raise FieldError(self, "critic", f"must be one of {', '.join(CRITIC_SUFFIX)}, got {self.critic!r}")
        for name in ("extension", "play_table", "finetune", "joint"):
            missing = [r for r in getattr(self, name) if not Path(r).is_dir()]
            if missing:
                raise FieldError(self, name, f"no run folder at {', '.join(missing)}")


def _tasks(run: Path) -> list[str]:
    tasks = json.loads((run / "config.json").read_text())["tasks"]
    return list(tasks)


def step_rows(runs: list[Path], metric: str) -> dict[int, dict[str, list[float]]]:
    """step -> task -> one value per run (the tasks learned by that step)."""
    rows: dict[int, dict[str, list[float]]] = {}
    for run in runs:
        for step_dir in sorted((run / "eval").glob("step*")):
            step = int(step_dir.name[4:])
            for f in written(step_dir, "*.json"):
                rows.setdefault(step, {}).setdefault(f.stem, []).append(json.loads(f.read_text())[metric])
    return rows


def play_table_report(cfg: Table3Config) -> str:
    """Table 3 on PlayTable-v1 (:func:`~torchrl_playbook.planning.continual_chain_table`) from the runs'
    ``eval/step{i}_{planner}{search}_k{k}.json`` and the joint runs' ``eval/mcts{search}_k{k}.json``, where
    ``search`` names ``--critic``, ``--normalize`` and ``--goal-support`` as the recipe does (the other searches' files are left out)."""
    from torchrl_playbook.planning import continual_chain_table

    mcts = MCTSConfig(critic=cfg.critic, normalize=cfg.normalize, goal_support=cfg.goal_support)
    runs = [Path(r) for r in cfg.play_table]
    steps = json.loads((runs[0] / "config.json").read_text())["steps"]
    per_run = []
    for run in runs:
        cells = {}
        for f in written(run / "eval", "step*_k*.json"):
            step, rest = f.stem[4:].split("_", 1)
            name, k = rest.rsplit("_k", 1)
            for planner, sets in (("mcts", 2), ("mcts_newest", 1)):
                if name == planner + search_suffix(mcts, sets if int(step) else 1):
                    cells[int(step), planner, int(k)] = json.loads(f.read_text())
        per_run.append(cells)
    joint_name = "mcts" + search_suffix(mcts, 1)
    joint = [{int(k): json.loads(f.read_text()) for f in written(Path(r) / "eval", "mcts*_k*.json")
              for name, k in [f.stem.rsplit("_k", 1)] if name == joint_name} for r in cfg.joint]
    table = continual_chain_table(steps, per_run, joint)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(table + "\n")
    return table


def _cell(values, runs: int) -> str:
    """``mean_std`` of a cell, with its count where fewer of the ``runs`` hold it (a run missing a step or task)."""
    text = mean_std(values)
    return f"{text} (n={len(values)})" if values and len(values) < runs else text


def report(cfg: Table3Config) -> str:
    if cfg.play_table:
        return play_table_report(cfg)
    ext = [Path(r) for r in cfg.extension]
    tasks = _tasks(ext[0])
    lines = ["| after | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    series = {}
    for label, runs in (("extended", ext), ("fine-tuned", [Path(r) for r in cfg.finetune])):
        rows = step_rows(runs, cfg.metric) if runs else {}
        for step, cells in sorted(rows.items()):
            name = "init" if step == 0 else f"step {step} (+{tasks[step]}), {label}"
            if step == 0 and label != "extended":
                continue  # one base for both: the extension's first row
            lines.append(f"| {name} | " + " | ".join(_cell(cells.get(t), len(runs)) for t in tasks) + " |")
            series.setdefault(label, {})[step] = cells
    joint = {}
    for run in cfg.joint:
        for t in tasks:
            f = Path(run) / "eval" / f"{t}.json"
            if f.exists():
                joint.setdefault(t, []).append(json.loads(f.read_text())[cfg.metric])
    if joint:
        lines.append("| joint (all at once) | " + " | ".join(_cell(joint.get(t), len(cfg.joint)) for t in tasks)
                     + " |")
    counts = f"runs: extension {len(ext)}, fine-tuning {len(cfg.finetune)}, joint {len(cfg.joint)}"
    table = "\n".join(lines) + f"\n\n{cfg.metric}; mean ± std over runs ({counts})"
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(table + "\n")
    _plot(series, joint, tasks, out.with_suffix(".png"))
    return table


def _plot(series: dict, joint: dict, tasks: list[str], path: Path) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.2), squeeze=False)
    for ax, (i, t) in zip(axes[0], enumerate(tasks)):
        for label, style in (("extended", "o-"), ("fine-tuned", "s--")):
            steps = [s for s in sorted(series.get(label, {})) if t in series[label][s]]
            if steps:
                means = [np.mean(series[label][s][t]) for s in steps]
                stds = [np.std(series[label][s][t]) for s in steps]
                ax.errorbar(steps, means, yerr=stds, fmt=style, capsize=3, label=label)
        if t in joint:
            ax.axhline(np.mean(joint[t]), color="gray", ls=":", label="joint")
        ax.set_title(f"{t} (learned at step {i})", fontsize=9)
        ax.set_xlabel("after step"), ax.set_ylim(-0.05, 1.05), ax.set_xticks(range(len(tasks)))
    axes[0][0].set_ylabel("success"), axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> None:
    cfg = cli(Table3Config, argv=argv, description=__doc__)
    print(report(cfg))


if __name__ == "__main__":
    main()
