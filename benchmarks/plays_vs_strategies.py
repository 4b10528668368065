"""Do a trained playbook's plays line up with the strategies that made the demonstrations?

    python benchmarks/plays_vs_strategies.py runs/playbook_bc__0__<time>

Converts the run's demonstrations with its playbook (Appendix C) and, per task, compares the play of each
window with the episode's ``strategy`` (from the files' JSON, written by ``torchrl_playbook.data.collect``):

* ``nmi_first``: normalized mutual information between the first window's play and the strategy (1: the
  opening play names the strategy; 0: unrelated);
* ``purity``: share of windows whose play's most common strategy is their own (chance: the largest strategy's
  share, printed beside it);
* ``plays``: plays in use for the task, and how many of them serve more than one strategy (>= 10% of the
  play's windows each).
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

from torchrl_playbook.config import DataConfig, cli
from torchrl_playbook.data.state_play import convert
from torchrl_playbook.pipeline import Run, load_data, load_playbook_bc


@dataclass
class PlaysVsStrategiesConfig:
    """Which run to analyse."""

    run_dir: tyro.conf.Positional[Path] = tyro.MISSING
    """a run folder of recipes/maniskill_bc.py (or benchmarks/table18.py)"""
    json: Optional[str] = None
    """also write the rows here"""


def nmi(x: np.ndarray, y: np.ndarray) -> float:
    """Normalized mutual information I(x; y) / sqrt(H(x) H(y)) of two label arrays."""
    _, xi = np.unique(x, return_inverse=True)
    _, yi = np.unique(y, return_inverse=True)
    joint = np.zeros((xi.max() + 1, yi.max() + 1))
    np.add.at(joint, (xi, yi), 1)
    joint /= joint.sum()
    px, py = joint.sum(1), joint.sum(0)
    nz = joint > 0
    mi = float((joint[nz] * np.log(joint[nz] / np.outer(px, py)[nz])).sum())
    hx, hy = -(px * np.log(px)).sum(), -(py * np.log(py)).sum()
    return mi / np.sqrt(hx * hy) if hx > 0 and hy > 0 else 0.0


def analyse(run_dir: Path) -> list[dict]:
    pb, _, tasks, config = load_playbook_bc(run_dir / "checkpoints" / "playbook_bc.pt")
    with tempfile.TemporaryDirectory() as tmp:
        demos = load_data(DataConfig.from_dict(config["data"]), Run(Path(tmp)), pb.horizon)
        sp = convert(pb, demos, scratch_dir=Path(tmp) / "state_play")
        windows = sp.storage[: sp.num_windows]
        play, episode, task, step = (windows[k].numpy() for k in ("play_index", "episode", "task", "step_count"))
    strategies = demos.episode_field("strategy")
    if any(s is None for s in strategies):
        raise SystemExit("some episodes have no 'strategy' in their JSON; only our generator's files carry it")
    strat = np.array(strategies)[episode]
    rows = []
    for t, name in enumerate(demos.tasks):
        m = task == t
        p, s, first = play[m], strat[m], step[m] == 0
        majority = {q: max(set(s[p == q]), key=list(s[p == q]).count) for q in np.unique(p)}
        shared = sum(1 for q in np.unique(p)
                     if sum(np.mean(s[p == q] == k) >= 0.1 for k in np.unique(s)) > 1)
        chance = max(np.mean(s == k) for k in np.unique(s))
        rows.append(dict(task=name, windows=int(m.sum()), nmi_first=nmi(p[first], s[first]),
                         nmi_all=nmi(p, s), purity=float(np.mean([majority[q] == k for q, k in zip(p, s)])),
                         chance=float(chance), plays=len(np.unique(p)), shared=shared))
    return rows


def main(argv=None) -> None:
    cfg = cli(PlaysVsStrategiesConfig, argv=argv, description=__doc__.split("\n\n")[0])
    torch.manual_seed(0)
    rows = analyse(cfg.run_dir)
    print("| task | windows | nmi_first | nmi_all | purity (chance) | plays (multi-strategy) |\n"
          "| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['task']} | {r['windows']} | {r['nmi_first']:.2f} | {r['nmi_all']:.2f} | {r['purity']:.2f} "
              f"({r['chance']:.2f}) | {r['plays']} ({r['shared']}) |")
    if cfg.json:
        Path(cfg.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
