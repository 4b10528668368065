"""Which step's plays each task's windows are assigned to by a grown playbook, under four play distances.

    python benchmarks/play_assignment.py --run-dir results/continual/runs/extend4_seed0_isolayout --step 3
    python benchmarks/play_assignment.py --run-dir results/play_table/runs/anchored300_seed0 --step 1

Rebuilds the playbook of a ``recipes/extend_playbook.py`` or ``recipes/extend_play_table.py`` run after
``--step`` (its config and ``checkpoints/step{k}.pt``), embeds ``--windows`` random H-step windows of every task
learned so far (on the play table: of every step's play data so far, one row per step), and prints the share of
each row's windows nearest to the base plays and to each step's plays under:

- ``sum``: the squared distance over the primitives a play weighs, summed (:meth:`PlaySet.nearest` by default);
- ``mean``: the same divided by that number of primitives (``nearest`` with ``--extension.mean-distance``);
- ``own``: each play measured only on the primitives that existed when it was made (a play's weight on later
  primitives is a constant 0, as an isolated play's on earlier ones), summed;
- ``own-mean``: ``own`` divided by its number of primitives.

Also printed per task: how far the step moved the windows' raw play vector w on the primitives that existed before
it (mean absolute change against the playbook after step k-1, or the base playbook) and the mean of w on the
step's new primitives, where every older play is exactly 0. Trains nothing.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_playbook.checks import FieldError, run_checks
from torchrl_playbook.config import cli
from torchrl_playbook.data import load_demonstrations
from torchrl_playbook.data.trajectories import scan
from torchrl_playbook.modules.plays import _support_sq_distance
from torchrl_playbook.envs.play_table import step_subtasks
from torchrl_playbook.pipeline.extend import load_grown_playbook, read_play_table_data


@dataclass
class AssignmentConfig:
    """An extension run and the step to read."""

    run_dir: str = "results/continual/runs/extend4_seed0_isolayout"
    """a recipes/extend_playbook.py or recipes/extend_play_table.py run folder"""
    step: int = 1
    """the extension step whose checkpoint to read (1..k)"""
    windows: int = 2000
    """windows drawn per task"""
    seed: int = 0

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        run = Path(self.run_dir)
        config = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
        if not {"tasks", "steps"} & set(config):
            raise FieldError(self, "run_dir", f"no extension run's config.json in {run}: not a "
                             "recipes/extend_playbook.py or recipes/extend_play_table.py run folder")
        tasks = config.get("tasks") or config["steps"]
        if not 1 <= self.step < len(tasks):
            raise FieldError(self, "step", f"must be in 1..{len(tasks) - 1} for the run's {len(tasks)} steps")
        if not (run / "checkpoints" / f"step{self.step}.pt").is_file():
            raise FieldError(self, "step", f"no checkpoints/step{self.step}.pt in {run}: the step has not run")


def own_support(plays) -> torch.Tensor:
    """[N, M] 1 on the primitives each play could weigh when it was made (and its isolated mask)."""
    own = plays.support.clone()
    start = 0
    for block in plays._blocks():
        own[start:start + len(block), block.shape[1]:] = 0
        start += len(block)
    return own


def main(cfg: AssignmentConfig) -> None:
    torch.manual_seed(cfg.seed)
    run = Path(cfg.run_dir)
    rc = json.loads((run / "config.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        if "tasks" in rc:
            tasks = rc["tasks"]
            files = [Path(rc["data_dir"]) / f"{t}.h5" for t in tasks]
            pad = max(scan(f)[2] for f in files)  # states padded to the widest task's, as the recipe does
            H = rc["playbook"]["model"]["horizon"]
            demos = [load_demonstrations([f], obs_pad_to=pad, action_dim=7, min_length=H, drop_short=True,
                                         scratch_dir=Path(tmp) / t) for f, t in zip(files, tasks)]
        else:  # the play table: a row per step's play data, named by its sub-tasks
            rc, _, demos = read_play_table_data(run, Path(tmp))
            tasks = [f"step {i} data ({'+'.join(step_subtasks(s))})" for i, s in enumerate(rc["steps"])]
            H = rc["playbook"]["model"]["horizon"]
        before, _ = load_grown_playbook(run, cfg.step - 1, demos)
        pb, sizes = load_grown_playbook(run, cfg.step, demos)
        plays, P, S = pb.plays, pb.plays.plays, pb.plays.support
        own = own_support(plays)
        edges = list(zip([0, *sizes[:-1]], sizes))
        labels = ["base"] + [f"step {k}" for k in range(1, len(sizes))]
        m_before = before.plays.num_primitives
        print(f"{run} after step {cfg.step}; shares of each task's windows on {' / '.join(labels)}\n")
        print("| task | sum | mean | own | own-mean | mean abs change of w on old primitives | mean w on new |")
        print("|---|---|---|---|---|---|---|")
        e_before, e_now = before.embedding_module(), pb.embedding_module()
        for t, d in zip(tasks[: cfg.step + 1], demos):
            batch = d.window_buffer(H, cfg.windows).sample()
            with torch.no_grad():
                w = e_now(batch.select(*e_now.in_keys).clone())["play_raw"]
                w0 = e_before(batch.select(*e_before.in_keys).clone())["play_raw"]
            d_sum = _support_sq_distance(w, P, S)
            d_own = _support_sq_distance(w, P, own)
            cells = []
            for dist in (d_sum, d_sum / S.sum(-1), d_own, d_own / own.sum(-1)):
                hist = torch.bincount(dist.argmin(-1), minlength=len(P)).float()
                hist /= hist.sum()
                cells.append(" / ".join(f"{float(hist[a:b].sum()):.2f}" for a, b in edges))
            moved = (w[..., :m_before] - w0).abs().mean()
            print(f"| {t} | " + " | ".join(cells) + f" | {moved:.3f} | {w[..., m_before:].mean():.3f} |")


if __name__ == "__main__":
    main(cli(AssignmentConfig, description=__doc__))
