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
step's new primitives, where every older play is exactly 0. On the play table each step's row is followed by
one row per sub-task its windows are doing (the first of the episode's sub-tasks, in its order, not yet done at
the window's first step, from the file's per-step sub-task flags), and where the run used
``--extension.anchor-explained``, the share of the step's own windows it flagged as explained. Trains nothing.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from torchrl_playbook.checks import FieldError, run_checks
from torchrl_playbook.config import DataConfig, cli
from torchrl_playbook.data import load_demonstrations
from torchrl_playbook.data.trajectories import scan
from torchrl_playbook.modules.plays import _support_sq_distance
from torchrl_playbook.envs.play_table import SUBTASKS, step_subtasks
from torchrl_playbook.pipeline import Run, load_data
from torchrl_playbook.pipeline.extend import (
    explained_windows, kept_episodes, load_grown_playbook, read_play_table_data,
)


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


def window_subtasks(demos, batch) -> list[str]:
    """The sub-task each play-table window of ``batch`` is doing: the first of its episode's sub-tasks (in the
    order of the episode's ``strategy``) not yet done before the window's first step; "none left" after the last."""
    strategies = demos.episode_field("strategy")
    first_done = {}  # stored episode -> {sub-task: first step after which it holds}
    out = []
    for ep, t in zip(batch["episode"].tolist(), batch["step_count"].tolist()):
        if ep not in first_done:
            f, traj = demos.episode_sources[ep].tolist()
            with h5py.File(demos.files[f], "r") as h5:
                flags = np.asarray(h5[f"traj_{traj}"]["subtasks"])
            first_done[ep] = {s: (int(flags[:, j].argmax()) if flags[:, j].any() else 10**9)
                              for j, s in enumerate(SUBTASKS)}
        order = strategies[ep].split(">")
        out.append(next((s for s in order if first_done[ep][s] >= t), "none left"))
    return out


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
            rc, files, demos = read_play_table_data(run, Path(tmp))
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
        explained = None
        quantile = rc["extension"].get("anchor_explained")
        if quantile is not None and "tasks" not in rc:  # the step's flags, as train_extension drew them
            keep, scratch = rc["extension"]["keep_old"], Run(dir=Path(tmp))
            kept = [load_data(DataConfig(files=(str(f),), max_episodes_per_file=kept_episodes(keep, d.num_episodes)),
                              scratch, H, buffer=f"kept_step{j}")
                    for j, (f, d) in enumerate(zip(files, demos[:cfg.step]))]
            explained, _ = explained_windows(before, demos[cfg.step], kept, quantile)
        print("| task | sum | mean | own | own-mean | mean abs change of w on old primitives | mean w on new |"
              + (" explained |" if explained is not None else ""))
        print("|---|---|---|---|---|---|---|" + ("---|" if explained is not None else ""))
        e_before, e_now = before.embedding_module(), pb.embedding_module()
        for k, (t, d) in enumerate(zip(tasks[: cfg.step + 1], demos)):
            batch = d.window_buffer(H, cfg.windows).sample()
            with torch.no_grad():
                w = e_now(batch.select(*e_now.in_keys).clone())["play_raw"]
                w0 = e_before(batch.select(*e_before.in_keys).clone())["play_raw"]
            d_sum = _support_sq_distance(w, P, S)
            d_own = _support_sq_distance(w, P, own)
            groups = [(t, torch.ones(len(w), dtype=torch.bool))]
            if "tasks" not in rc:
                doing = np.array(window_subtasks(d, batch))
                groups += [(f"... of which {s} ({(doing == s).mean():.2f})", torch.from_numpy(doing == s))
                           for s in (*SUBTASKS, "none left") if (doing == s).any()]
            for name, rows in groups:
                cells = []
                for dist in (d_sum, d_sum / S.sum(-1), d_own, d_own / own.sum(-1)):
                    hist = torch.bincount(dist[rows].argmin(-1), minlength=len(P)).float()
                    hist /= hist.sum()
                    cells.append(" / ".join(f"{float(hist[a:b].sum()):.2f}" for a, b in edges))
                moved = (w[rows][..., :m_before] - w0[rows]).abs().mean()
                extra = ""
                if explained is not None:
                    extra = f" {explained[batch['index']][rows].float().mean():.2f} |" if k == cfg.step else " – |"
                print(f"| {name} | " + " | ".join(cells) + f" | {moved:.3f} | {w[rows][..., m_before:].mean():.3f} |"
                      + extra)


if __name__ == "__main__":
    main(cli(AssignmentConfig, description=__doc__))
