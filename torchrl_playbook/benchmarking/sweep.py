"""Sweeps of a recipe's config on Ray Tune: every combination of the swept flags x seeds is one trial, one run of
the recipe (train + evaluate) in its own run folder.

    python benchmarks/sweep.py --grid playbook.horizon=5,10 playbook.num-plays=8,32 --seeds 0 1 2 --out results/sweep
    python benchmarks/sweep.py --grid playbook.c3=0,0.1 --fixed preset=smoke --seeds 0      # a minute-long sweep
    python benchmarks/sweep.py ... --address auto                                          # an existing Ray cluster

A trial runs the recipe as a subprocess with ``--threads`` = its CPU share, so trials side by side do not fight
over the cores (two torch processes at the default thread count on two cores slow each other several-fold).
Trials are scheduled by Ray Tune (local Ray on ``--cpus`` cores unless ``--address`` names a cluster; a GPU share
per trial with ``--gpus-per-trial``). A finished trial (``trials/NAME/trial.json``) is never rerun; an unfinished
one resumes from its checkpoints, since each trial's run folder resumes; so a killed sweep resumes when started
again. New trials beside finished ones are refused when the finished trials' flags now give another config than
they recorded (a recipe default changed since): their flags are named (their old values in ``--fixed`` of another
``--out`` train those trials' config). Results: ``OUT/sweep.csv`` (one row per trial and task), ``OUT/sweep.md`` (mean ± std over seeds per
grid point) and ``OUT/sweep_<axis>.png`` per swept axis. Each trial logs through the recipe's TorchRL logger
(``--fixed logger.backend=wandb``: one wandb run per trial, offline by default, grouped by the sweep's folder name).
"""
from __future__ import annotations

import csv
import itertools
import json
import logging
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from torchrl_playbook.checks import FieldError, check_range, positive, run_checks
from torchrl_playbook.config import ROOT, cli
from torchrl_playbook.io import (
    ConfigMismatchError, atomic_path, compare_config, read_json, write_json, write_text, written,
)

logger = logging.getLogger(__name__)


SWEEP_OWNS = {"seed": "--seeds", "eval.seed": "each trial's seed", "threads": "--cpus-per-trial",
              "run-dir": "one folder per trial under --out", "force": "a finished trial is never rerun",
              "no-progress": "always set"}
"""recipe flags every trial gets from the sweep itself, so neither --grid nor --fixed may set them"""


@dataclass
class SweepConfig:
    """A grid of recipe flags, the seeds, and where the trials run."""

    grid: tuple[str, ...] = ("playbook.horizon=5,10", "playbook.num-plays=8,32")
    """swept flags, each FLAG=V1,V2,... (the recipe's flag without its dashes); every combination is run"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds of every grid point (each trial is evaluated on its own seed's episodes)"""
    fixed: tuple[str, ...] = ()
    """flags every trial gets: FLAG=VALUE, or FLAG alone for a switch (e.g. preset=smoke eval.no-video)"""
    recipe: str = "recipes/maniskill_bc.py"
    """the recipe each trial runs (one whose run folder holds an ``eval/{task}.json`` per task, as the main job's
    does)"""
    out: str = "results/sweep"
    """output folder: trials/ (one run folder each), sweep.csv, sweep.md, plots"""
    address: Optional[str] = None
    """Ray cluster to run on ("auto": the one this machine belongs to); default: local Ray on --cpus cores"""
    cpus: Optional[int] = None
    """cores of the local Ray (default: all)"""
    cpus_per_trial: int = 1
    """cores (and torch threads) per trial"""
    gpus_per_trial: float = 0.0
    """GPU share Ray reserves per trial, where GPUs exist (the recipes train on the CPU for now: the share only keeps
    trials apart on a GPU machine)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if Path(self.recipe).name != "maniskill_bc.py":  # trial_args and run_trial speak the main job's flags and files
            raise FieldError(self, "recipe", f"must be recipes/maniskill_bc.py (the main job), got {self.recipe!r}")
        positive(self, "cpus_per_trial")
        positive(self, "cpus", optional=True)
        check_range(self, "gpus_per_trial", 0)
        if not self.seeds or any(not isinstance(s, int) or s < 0 for s in self.seeds):
            raise FieldError(self, "seeds", f"must be one or more integers >= 0, got {list(self.seeds)}")
        for item in self.grid:
            flag, _, values = item.partition("=")
            if not flag or not values or any(v == "" for v in values.split(",")):
                raise FieldError(self, "grid", f"items must read FLAG=V1,V2,..., got {item!r}")
        for name in ("grid", "fixed"):
            for item in getattr(self, name):
                flag = item.partition("=")[0].replace("_", "-")
                if flag in SWEEP_OWNS:
                    raise FieldError(self, name, f"{flag!r} is the sweep's own ({SWEEP_OWNS[flag]}), got {item!r}")


def _flag_args(item: str) -> list[str]:
    """``a.b=c`` -> ``["--a.b", "c"]``; ``a.b=c d`` -> ``["--a.b", "c", "d"]`` (a list flag); ``a.b`` ->
    ``["--a.b"]``."""
    flag, sep, value = item.partition("=")
    return [f"--{flag}", *value.split()] if sep else [f"--{flag}"]


def trials(cfg: SweepConfig) -> list[dict]:
    """Every (grid point, seed): ``name``, ``point`` ({axis: value}) and ``seed``."""
    axes = [item.partition("=")[0] for item in cfg.grid]
    values = [item.partition("=")[2].split(",") for item in cfg.grid]
    out = []
    for combo in itertools.product(*values):
        point = dict(zip(axes, combo))
        for seed in cfg.seeds:
            name = "__".join([f"{a}={v}" for a, v in point.items()] + [f"seed={seed}"])
            out.append(dict(name=name, point=point, seed=seed))
    return out


def trial_args(trial: dict, cfg: SweepConfig) -> list[str]:
    """The recipe's flags of one trial (its run folder aside)."""
    args = ["--threads", str(cfg.cpus_per_trial), "--seed", str(trial["seed"]), "--eval.seed", str(trial["seed"]),
            "--no-progress"]
    for item in cfg.fixed:
        args += _flag_args(item)
    for axis, value in trial["point"].items():
        args += _flag_args(f"{axis}={value}")
    return args


def finished(trial: dict, cfg: SweepConfig, out: Path) -> bool:
    """Whether the trial has its result; one that ran with other flags (another ``--fixed``) is refused."""
    path = out / "trials" / trial["name"] / "trial.json"
    if not path.exists():
        return False
    recorded = read_json(path, "delete it to run the trial again")
    if [cfg.recipe, *trial_args(trial, cfg)] != recorded.get("command"):
        raise ValueError(f"{path.parent} was run with other flags ({' '.join(recorded.get('command', []))}); "
                         "pick another --out")
    return True


def resolved_config(trial: dict, cfg: SweepConfig, out: Path) -> dict:
    """The config the recipe reads from ``trial``'s flags today (``--print-config``: parsed, nothing run), the
    defaults it reads older records with, and each field's flag."""
    cmd = [sys.executable, str(ROOT / cfg.recipe), "--run-dir", str(out / "trials" / trial["name"]),
           *trial_args(trial, cfg), "--print-config"]
    from torchrl_playbook.pipeline.run import PRINT_CONFIG_PREFIX

    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    lines = [line for line in done.stdout.splitlines() if line.startswith(PRINT_CONFIG_PREFIX)]
    if done.returncode != 0 or not lines:
        raise ValueError(f"{cfg.recipe} --print-config on trial {trial['name']}'s flags gave no config (a recipe "
                         f"run through run_recipe prints one): {done.stderr.strip()[-2000:]}")
    return json.loads(lines[-1][len(PRINT_CONFIG_PREFIX):])


def check_defaults_unchanged(done: Sequence[dict], cfg: SweepConfig, out: Path) -> None:
    """Refuse to add trials beside finished ones whose command now gives another config (a recipe default changed
    since they ran: the same flags would train something else). The newest finished trial is checked, by its
    recorded ``config.json`` against what its flags give today."""
    recorded = [(t, out / "trials" / t["name"] / "config.json") for t in done]
    recorded = [(t, p) for t, p in recorded if p.exists()]
    if not recorded:
        return
    trial, path = max(recorded, key=lambda tp: tp[1].stat().st_mtime)
    now = resolved_config(trial, cfg, out)
    from torchrl_playbook.pipeline.run import NOT_RESULTS, same_files

    try:
        flags = now.get("flags", {})
        compare_config(path, now["config"], ignore=NOT_RESULTS, defaults=now["defaults"], canonical=same_files,
                       name_of=lambda field: flags.get(field, field),
                       hint=f"the same flags now give another config than when {out}'s trials ran; pick another "
                            "--out, with the changed flags' old values in --fixed (e.g. --fixed preset=wide, or "
                            "--fixed playbook.steps=10000) to train the config of these trials")
    except ConfigMismatchError as e:
        raise ValueError(str(e)) from None


def run_trial(trial: dict, cfg: SweepConfig, out: Path) -> dict:
    """One recipe run; returns (and writes to ``trial.json``) its evaluation summary per task."""
    run_dir = out / "trials" / trial["name"]
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(ROOT / cfg.recipe), "--run-dir", str(run_dir), *trial_args(trial, cfg)]
    # wandb groups a sweep's trials by its folder (WANDB_RUN_GROUP: no flag, so the trials' commands stay as recorded)
    env = dict(os.environ, OMP_NUM_THREADS=str(cfg.cpus_per_trial), MKL_NUM_THREADS=str(cfg.cpus_per_trial),
               WANDB_RUN_GROUP=os.environ.get("WANDB_RUN_GROUP", Path(cfg.out).resolve().name))
    with open(run_dir / "log.txt", "a") as log:
        done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"trial {trial['name']} failed (exit status {done.returncode}); see {run_dir / 'log.txt'}")
    rows = [read_json(p) for p in written(run_dir / "eval", "*.json")]
    result = dict(trial, command=[cfg.recipe, *trial_args(trial, cfg)],
                  tasks={r["task"]: dict(success_once=r["success_once"], success_at_end=r["success_at_end"],
                                         episodes=r["episodes"]) for r in rows})
    write_json(result, run_dir / "trial.json", indent=1)
    return result


def run_on_tune(jobs: Sequence[dict], run_job: Callable[[dict], dict], storage: Path, *, address: Optional[str] = None,
                cpus: Optional[int] = None, cpus_per_trial: int = 1, gpus_per_trial: float = 0.0) -> list[str]:
    """Run ``run_job(job)`` for every job, each one Ray Tune trial with ``cpus_per_trial`` cores (and a GPU share):
    local Ray on ``cpus`` cores, or the cluster at ``address``. ``run_job`` returns a dict of numbers, reported to
    Tune; it must itself skip what is finished, so a killed run resumes. Returns the errors of failed trials."""
    import ray  # the optional dependency of sweeps: pip install -e '.[sweep]'
    from ray import tune

    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    try:
        def trainable(config):
            tune.report(run_job(config["job"]))

        resources = {"cpu": cpus_per_trial, "gpu": gpus_per_trial}
        tuner = tune.Tuner(
            tune.with_resources(trainable, resources),
            param_space={"job": tune.grid_search(list(jobs))},
            run_config=tune.RunConfig(storage_path=str(storage), name="tune", verbose=0),
        )
        errors = [str(r.error) for r in tuner.fit() if r.error is not None]
    finally:
        ray.shutdown()
    if errors:
        logger.error("%d trials failed: %s", len(errors), "; ".join(errors))
    return errors


def run_sweep(cfg: SweepConfig) -> tuple[list[dict], list[str]]:
    """Run the trials that are not finished on Ray Tune; returns every finished trial's result and the errors of
    the trials that failed."""
    out = Path(cfg.out).resolve()
    done = [t for t in trials(cfg) if finished(t, cfg, out)]
    todo = [t for t in trials(cfg) if t not in done]
    logger.info("%d trials, %d to run", len(trials(cfg)), len(todo))
    errors = []
    if todo:
        check_defaults_unchanged(done, cfg, out)
        def job(trial):
            result = run_trial(trial, cfg, out)
            return {f"{task}/success_once": r["success_once"] for task, r in result["tasks"].items()}

        errors = run_on_tune(todo, job, out / "ray", address=cfg.address, cpus=cfg.cpus,
                             cpus_per_trial=cfg.cpus_per_trial, gpus_per_trial=cfg.gpus_per_trial)
    results = [read_json(out / "trials" / t["name"] / "trial.json") for t in trials(cfg)
               if (out / "trials" / t["name"] / "trial.json").exists()]
    return results, errors


def exit_if_failed(errors: Sequence[str]) -> None:
    """After the outputs of the finished trials are written: failed trials end the run with exit status 1."""
    if errors:
        print(f"error: {len(errors)} trials failed, so the table holds only the finished ones; the same command "
              f"runs the rest again. First failure: {errors[0]}", file=sys.stderr)
        raise SystemExit(1)


def write_outputs(cfg: SweepConfig, results: Sequence[dict]) -> str:
    """``sweep.csv``, ``sweep.md`` (mean ± std over seeds per grid point and task) and a plot per swept axis."""
    out = Path(cfg.out)
    axes = [item.partition("=")[0] for item in cfg.grid]
    rows = [dict(**r["point"], seed=r["seed"], task=task, **v) for r in results for task, v in r["tasks"].items()]
    with atomic_path(out / "sweep.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=axes + ["seed", "task", "success_once", "success_at_end", "episodes"])
        w.writeheader()
        w.writerows(rows)
    tasks = sorted({r["task"] for r in rows})
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(r[a] for a in axes), {}).setdefault(r["task"], []).append(r["success_once"])
    lines = ["| " + " | ".join(axes + [f"{t} success_once" for t in tasks]) + " |",
             "| " + " | ".join(["---"] * (len(axes) + len(tasks))) + " |"]
    for key, per_task in groups.items():
        cells = [f"{np.mean(v):.2f} ± {np.std(v):.2f} (n={len(v)})" if (v := per_task.get(t)) else "–" for t in tasks]
        lines.append("| " + " | ".join(list(key) + cells) + " |")
    table = "\n".join(lines)
    write_text(table + "\n", out / "sweep.md")
    _plots(out, axes, tasks, rows)
    return table


def _plots(out: Path, axes: list[str], tasks: list[str], rows: list[dict]) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        logger.warning("matplotlib is not installed (pip install -e '.[bench]'); no plots")
        return
    for axis in axes:
        values = list(dict.fromkeys(r[axis] for r in rows))
        fig, ax = plt.subplots(figsize=(4, 3))
        for task in tasks:
            means = [np.mean([r["success_once"] for r in rows if r[axis] == v and r["task"] == task]) for v in values]
            ax.plot(values, means, marker="o", label=task)
        ax.set_xlabel(axis)
        ax.set_ylabel("success_once (mean over the other axes and seeds)")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"sweep_{axis}.png", dpi=110)
        plt.close(fig)


def main(argv: Optional[Sequence[str]] = None) -> None:
    cfg = cli(SweepConfig, argv=argv, description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    results, errors = run_sweep(cfg)
    print(write_outputs(cfg, results))
    exit_if_failed(errors)
