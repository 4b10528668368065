"""Continual play learning on ManiSkill tasks (sec. 4, App. H): a base playbook on the first task, then one task
added per step by extension (everything trained so far frozen; new plays, primitives and embedding branch),
Playbook+BC evaluated on every task learned so far after every step (Table 3's layout).

    python recipes/extend_playbook.py --tasks PushCube-v1 PullCube-v1 LiftPegUpright-v1 PokeCube-v1
    python recipes/extend_playbook.py --finetune          # reference: the same growth, every parameter trained
    python recipes/extend_playbook.py --extension.distill-steps 2000    # compress the embedding after each step
    python recipes/extend_playbook.py --preset anchored   # keep old tasks' windows on their plays (docs/continual.md)
    python recipes/extend_playbook.py --preset smoke

Data: ``{data_dir}/{task}.h5`` per task (``python -m torchrl_playbook.data.collect --task T --out ...``); every
step trains on the new task's file plus the first ``keep_old`` share of each earlier file's episodes. States are
zero-padded to the largest task's. An earlier task keeps the play BC it was trained with, acting with the grown
playbook (the new plays get no probability), so with freezing its behaviour is the one it had. Writes
``results.md`` (Table 3's layout) and ``continual_usage.json`` (Figure 6: the share of old and new plays in the
conversion of each task's data, per step). Resumes every stage in the same ``--run-dir``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import h5py
import torch

from torchrl_playbook.checks import FieldError, run_checks
from torchrl_playbook.config import (
    ANCHORED_EXTENSION, DataConfig, EvalConfig, ExtensionConfig, LoggerConfig, PlayBCTrainConfig, PlaybookTrainConfig,
    RunConfig, _Flat,
)
from torchrl_playbook.data import TrajectoryFileError
from torchrl_playbook.evaluation import evaluate_task
from torchrl_playbook.io import atomic_save, write_json, write_text
from torchrl_playbook.pipeline import convert, load_data, open_run, train_play_bc, train_playbook
from torchrl_playbook.pipeline.extend import (
    MixedSampler, PaddedSelector, distill_embedding, kept_episodes, step_extension, train_extension,
)
from torchrl_playbook.modules.playbook import Normalizer
from torchrl_playbook.modules.policy import make_playbook_policy
from torchrl_playbook.pipeline.run import remove_matching, run_recipe, wall_time
from torchrl_playbook.training.trainer import load_checkpoint, rng_state, set_rng_state


@dataclass
class ExtendConfig:
    """Continual play learning, one task per step."""

    tasks: tuple[str, ...] = ("PushCube-v1", "LiftPegUpright-v1")
    """tasks in the order they are learned (the first trains the base playbook)"""
    data_dir: str = "datasets"
    """folder of {task}.h5 demonstration files"""
    finetune: bool = False
    """reference without freezing: every parameter trained at every step (forgetting)"""
    playbook: PlaybookTrainConfig = field(default_factory=PlaybookTrainConfig)
    extension: ExtensionConfig = field(default_factory=ExtensionConfig)
    play_bc: PlayBCTrainConfig = field(default_factory=PlayBCTrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    isolate_tasks: tuple[str, ...] = ()
    """later tasks whose step grows isolated (--extension.isolate for those steps only): for a task whose states
    the frozen networks never saw"""
    max_episodes_per_file: int | None = None
    """read at most this many episodes per task"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    run: Annotated[RunConfig, _Flat] = field(default_factory=RunConfig)
    seed: int = 0
    """training seed"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if len(self.tasks) < 2 or len(set(self.tasks)) != len(self.tasks):
            raise FieldError(self, "tasks", f"must name two or more different tasks, got {self.tasks}")
        unknown = [t for t in self.isolate_tasks if t not in self.tasks[1:]]
        if unknown:
            raise FieldError(self, "isolate_tasks", f"{unknown} are not among the tasks added after the first "
                             f"({list(self.tasks[1:])})")
        if self.isolate_tasks and not self.extension.new_primitives:
            raise FieldError(self, "isolate_tasks", "isolated steps need extension.new_primitives >= 1")
        if self.play_bc.task_conditioned:  # each step's data holds one task: a task id would say nothing
            raise FieldError(self, "play_bc.task_conditioned", "does not apply here: each step trains its new "
                             "task's own selector (leave it off)")


PRESETS = {
    "default": dict(),
    "anchored": dict(extension=ANCHORED_EXTENSION),
    "smoke": dict(playbook=dict(steps=40, batch_size=32, reseed_every=20),
                  extension=dict(steps=30, batch_size=32, new_plays=2, new_primitives=1, keep_old=0.2),
                  play_bc=dict(steps=30, batch_size=64), eval=dict(episodes=2, max_episode_steps=8, video=False),
                  max_episodes_per_file=30),
}


def remove_stale_outputs(run_dir: Path, changed: list[str], old: dict, new: dict) -> list[Path]:
    """What ``--force`` removes: every checkpoint for a changed base (playbook, tasks, data, seed, threads); the
    extension steps and every selector for a changed extension (``extension``, ``isolate_tasks``, ``finetune``);
    the selectors for changed play-BC settings; the evaluations always (their files do not record the training)."""
    heads = {f.split(".")[0] for f in changed}
    steps, selectors = {"extension", "isolate_tasks", "finetune"}, {"play_bc"}
    patterns = ["eval"]
    if heads - steps - selectors - {"eval"}:
        patterns.append("checkpoints")
    if heads & steps:
        patterns.append("checkpoints/step*")
    if heads & (steps | selectors):
        patterns.append("checkpoints/play_bc*.pt")
    return remove_matching(run_dir, patterns)


def _obs_dim(path: Path) -> int:
    with h5py.File(path) as f:
        return int(f["traj_0/obs"].shape[-1])


def main(cfg: ExtendConfig) -> dict:
    start = time.time()
    files = [Path(cfg.data_dir) / f"{t}.h5" for t in cfg.tasks]
    missing = [str(f) for f in files if not f.exists()]
    if missing:  # before any work
        raise TrajectoryFileError(f"no demonstrations at {', '.join(missing)}: make them with python -m "
                                  "torchrl_playbook.data.collect --task TASK --out FILE")
    pad = max(_obs_dim(f) for f in files)
    run = open_run(cfg, "extend" if not cfg.finetune else "finetune", cfg.seed, cfg.run, cfg.logger,
                   on_force=remove_stale_outputs)
    data = lambda f, n=cfg.max_episodes_per_file: DataConfig(files=(str(f),), obs_pad_to=pad,  # noqa: E731
                                                             max_episodes_per_file=n)
    with run.stage("load"):
        demos = [load_data(data(f), run, cfg.playbook.horizon, buffer=f"demos_{t}") for f, t in zip(files, cfg.tasks)]
    run.record_config()
    with run.stage("playbook"):
        playbook = train_playbook(cfg.playbook, demos[0], run)
    selectors, rows, usage, distilled = {}, [], {}, {}
    sizes = [playbook.plays.num_plays]
    for step, task in enumerate(cfg.tasks):
        if step:
            kept = []
            for f, d, t in zip(files[:step], demos[:step], cfg.tasks):
                kept.append(load_data(data(f, kept_episodes(cfg.extension.keep_old, d.num_episodes)), run, cfg.playbook.horizon, buffer=f"kept_{t}_step{step}"))
            ext = step_extension(cfg.extension, task, cfg.isolate_tasks)
            with run.stage(f"extend_{step}"):
                train_extension(ext, playbook, demos[step], kept, run, f"step{step}", cfg.playbook.loss,
                                finetune=cfg.finetune)
            if cfg.extension.distill_steps:
                path = run.dir / "checkpoints" / f"step{step}_distilled.pt"
                if path.exists():
                    state = load_checkpoint(path)
                    playbook.embedding.branches = torch.nn.ModuleList()
                    _resize_projection(playbook, state["model"])
                    playbook.load_state_dict(state["model"])
                    distilled[step] = state["fit"]
                    if "rng" in state:  # the RNGs as the distillation left them: the run goes on as uninterrupted
                        set_rng_state(state["rng"])
                else:
                    sampler = MixedSampler([demos[step], *kept], playbook.horizon, cfg.extension.batch_size)
                    with run.stage(f"distill_{step}"):
                        distilled[step] = distill_embedding(playbook, sampler.sample, cfg.extension.distill_steps)
                    atomic_save(dict(model=playbook.state_dict(), fit=distilled[step], rng=rng_state()), path)
            sizes.append(playbook.plays.num_plays)
        with run.stage(f"play_bc_{step}"):
            state_play = convert(playbook, demos[step], run)  # (its buffer is rewritten at each step)
            norm = None
            if cfg.extension.own_statistics:  # the task's own statistics (at step 0 the playbook's)
                norm = Normalizer.from_stats(demos[step].obs_loc, demos[step].obs_scale)
            selectors[task] = train_play_bc(cfg.play_bc, state_play, playbook, run, normalizer=norm)[task]
        row = {}
        for t_id, t in enumerate(cfg.tasks[: step + 1]):
            bc = selectors[t]
            # an earlier task's selector over the plays that existed when it was trained
            def policy(env, bc=bc):
                sel = bc.td_module()
                if bc.net[-1].out_features < playbook.plays.num_plays:
                    sel = PaddedSelector(sel, playbook.plays.num_plays)
                return make_playbook_policy(playbook, sel, spec=env.action_spec)
            summary = evaluate_task(policy, t, pad, cfg.eval, run.dir / "eval" / f"step{step}", run.progress)
            row[t] = summary["success_once"]
            hist = convert_share(playbook, demos[t_id], run, sizes)
            usage.setdefault(f"step{step}", {})[t] = hist
        rows.append(row)
    table = _table(cfg.tasks, rows)
    write_text(table + "\n", run.dir / "results.md")
    write_json(dict(usage=usage, plays_per_step=sizes, distilled=distilled), run.dir / "continual_usage.json",
               indent=1)
    _plot_usage(usage, cfg.tasks, run.dir / "continual_usage.png")
    run.write_timings(time.time() - start)
    return dict(rows=rows, table=table, usage=usage, run_dir=str(run.dir), timings=run.timings, total_timings=run.total_timings)


def _resize_projection(playbook, state: dict) -> None:
    """Give the embedding's last projection layer the width a distilled checkpoint has."""
    proj = playbook.embedding.projection
    out = state[f"embedding.projection.{len(proj) - 1}.weight"].shape[0]
    if out != proj[-1].out_features:
        with torch.random.fork_rng(devices=[]):  # its values come from the checkpoint: draw no random numbers
            proj[-1] = torch.nn.Linear(proj[-1].in_features, out)


def convert_share(playbook, demos, run, sizes) -> list[float]:
    """Share of a task's windows the current playbook puts on each step's plays (Figure 6)."""
    from torchrl_playbook.data.state_play import convert as convert_demonstrations

    sp = convert_demonstrations(playbook, demos, scratch_dir=run.dir / "buffers" / "usage")
    hist = sp.play_histogram().float()
    edges = [0, *sizes]
    return [float(hist[a:b].sum() / hist.sum()) for a, b in zip(edges[:-1], edges[1:])]


def _plot_usage(usage: dict, tasks, path: Path) -> None:
    """Figure 6's question as a chart: per step, each learned task's windows split by the step their play came
    from."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    steps = list(usage)
    fig, axes = plt.subplots(1, len(steps), figsize=(3.2 * len(steps), 3), squeeze=False, sharey=True)
    for ax, step in zip(axes[0], steps):
        names = list(usage[step])
        bottom = [0.0] * len(names)
        for origin in range(len(next(iter(usage[step].values())))):
            share = [usage[step][t][origin] for t in names]
            ax.bar(range(len(names)), share, bottom=bottom, label="base plays" if origin == 0 else f"step {origin}")
            bottom = [b + v for b, v in zip(bottom, share)]
        ax.set_xticks(range(len(names)), [t.replace("-v1", "") for t in names], rotation=30, ha="right", fontsize=8)
        ax.set_title(f"after {step}", fontsize=9)
    axes[0][0].set_ylabel("share of the task's windows")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _table(tasks, rows) -> str:
    lines = ["| after | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for step, row in enumerate(rows):
        label = "init" if step == 0 else f"step {step} (+{tasks[step]})"
        lines.append(f"| {label} | " + " | ".join(f"{row[t]:.2f}" if t in row else "—" for t in tasks) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    run_recipe(ExtendConfig, PRESETS, main, __doc__, lambda out: f"\nContinual play learning, run folder "
               f"{out['run_dir']}\n\n{out['table']}\n\n{wall_time(out['total_timings'], {})}")
