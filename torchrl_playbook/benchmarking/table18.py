"""Table 18 of the paper on our data: BC, CQL, IQL (TorchRL) against Playbook+BC, same data, same evaluation.

    python benchmarks/table18.py                 # PushCube-v1 + LiftPegUpright-v1, 3 seeds, 100 episodes each
    python benchmarks/table18.py --quick         # a few minutes: 1 seed, short training, 10 episodes
    python benchmarks/table18.py --tasks PushCube-v1 PullCube-v1 --seeds 0 1 2
    python benchmarks/table18.py --out results/full --report-only   # only the table, from finished cells

Per (method, task, seed) cell the result is cached in ``OUT/cells/``; an interrupted run started again skips
finished cells. ``--ray`` runs the unfinished cells as a sweep on Ray Tune (one trial per playbook seed and
per baseline cell, ``--cpus-per-trial`` cores and torch threads each; local Ray, or ``--address`` for a
cluster), into the same cells::

    python benchmarks/table18.py --ray --cpus 2 --seeds 0 1 2 Writes ``OUT/table18.md`` (mean ± std over seeds of the per-seed success rate, with the
paper's numbers beside ours), ``OUT/episodes.csv`` (every evaluation episode) and ``OUT/table18.png``.

Playbook+BC trains one playbook per seed on all tasks' data (zero-padded states, as in App. K) and one play
BC per task; the baselines train per task. Every policy is evaluated by the same
``torchrl_playbook.evaluation.evaluate`` on the same episode seeds.
"""
from __future__ import annotations

import csv
import dataclasses
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from torchrl_playbook.baselines import METHODS, RECORDED_BEFORE, BaselineConfig, unread_fields
from torchrl_playbook.benchmarking.sweep import exit_if_failed, run_on_tune
from torchrl_playbook.checks import FieldError, positive, run_checks
from torchrl_playbook.config import (
    MAIN_JOB_STEPS, MAX_EVAL_SEED, DataConfig, EvalConfig, LoggerConfig, PlayBCTrainConfig, PlaybookTrainConfig,
    RunConfig, check_window_stride, cli, main_job_playbook, resolve_files,
)
from torchrl_playbook.evaluation import evaluate_task
from torchrl_playbook.data import TrajectoryFileError
from torchrl_playbook.io import (
    ConfigMismatchError, UnreadableFileError, atomic_path, check_config, read_json, write_json, write_text, written,
)
from torchrl_playbook.pipeline import (
    Run, baseline_policy, build_playbook, convert, load_data, open_run, playbook_bc_policy, save_playbook_bc,
    train_baseline, train_play_bc, train_playbook,
)
from torchrl_playbook.pipeline.run import same_files

PAPER = {  # Table 18 of the paper: mean ± std over 3 seeds x 100 episodes
    "PushCube-v1": dict(bc="0.67 ± 0.06", cql="0.57 ± 0.13", iql="0.67 ± 0.04", playbook_bc="0.76 ± 0.04"),
    "PullCube-v1": dict(bc="0.45 ± 0.11", cql="0.36 ± 0.11", iql="0.43 ± 0.15", playbook_bc="0.58 ± 0.04"),
    "PokeCube-v1": dict(bc="0.56 ± 0.13", cql="0.41 ± 0.09", iql="0.58 ± 0.09", playbook_bc="0.66 ± 0.10"),
    "LiftPegUpright-v1": dict(bc="0.30 ± 0.12", cql="0.16 ± 0.03", iql="0.19 ± 0.04", playbook_bc="0.46 ± 0.08"),
}
ALL_METHODS = ("bc", "cql", "iql", "playbook_bc")
logger = logging.getLogger(__name__)


@dataclass
class Table18Config:
    """Table 18 benchmark."""

    tasks: tuple[str, ...] = ("PushCube-v1", "LiftPegUpright-v1")
    """ManiSkill tasks, each with its datasets/{task}.h5 (shipped: PushCube-v1, LiftPegUpright-v1, PullCube-v1,
    PokeCube-v1; others from python -m torchrl_playbook.data.collect)"""
    data_dir: str = "datasets"
    """folder of {task}.h5 demonstration files"""
    methods: tuple[str, ...] = ALL_METHODS
    """methods to run"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds (evaluation seed = training seed)"""
    episodes: int = 100
    """evaluation episodes per (method, task, seed)"""
    out: str = "results"
    """output folder"""
    quick: bool = False
    """a smoke-sized run: 1 seed, short training, 10 episodes (overrides the sizes below)"""
    playbook: PlaybookTrainConfig = field(default_factory=main_job_playbook)
    play_bc: PlayBCTrainConfig = field(default_factory=PlayBCTrainConfig)
    baseline: BaselineConfig = field(default_factory=lambda: BaselineConfig(steps=MAIN_JOB_STEPS))
    """the baselines' training (as many steps as the playbook's by default)"""
    max_episodes_per_file: Optional[int] = None
    """read at most this many demonstrations per task"""
    progress: bool = True
    """progress bars"""
    report_only: bool = False
    """train and evaluate nothing: write the outputs from the finished cells (missing cells are left out)"""
    ray: bool = False
    """run the cells as a sweep: one Ray Tune trial per playbook seed and per baseline (method, task, seed)"""
    cpus: Optional[int] = None
    """with --ray: cores of the local Ray (default: all)"""
    address: Optional[str] = None
    """with --ray: the Ray cluster to run on instead ("auto": the one this machine belongs to)"""
    cpus_per_trial: int = 1
    """with --ray: cores (and torch threads) per trial"""
    gpus_per_trial: float = 0.0
    """with --ray: GPU share Ray reserves per trial, where GPUs exist (training runs on the CPU for now)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "episodes", "cpus_per_trial")
        positive(self, "max_episodes_per_file", "cpus", optional=True)
        unknown = sorted(set(self.methods) - set(ALL_METHODS))
        if unknown:
            raise FieldError(self, "methods", f"must be among {', '.join(ALL_METHODS)}, got {unknown}")
        if not self.tasks:
            raise FieldError(self, "tasks", "must name at least one task")
        if any(not isinstance(s, int) or not 0 <= s <= MAX_EVAL_SEED for s in self.seeds):  # each is an eval seed
            raise FieldError(self, "seeds", f"must be integers in 0..{MAX_EVAL_SEED}, got {list(self.seeds)}")
        check_window_stride(self)


def quick(cfg: Table18Config) -> Table18Config:
    cfg.seeds = cfg.seeds[:1]
    cfg.episodes = min(cfg.episodes, 10)
    cfg.playbook = dataclasses.replace(cfg.playbook, steps=min(cfg.playbook.steps, 400), batch_size=64)
    cfg.play_bc = dataclasses.replace(cfg.play_bc, steps=min(cfg.play_bc.steps, 300))
    cfg.baseline = dataclasses.replace(cfg.baseline, steps=min(cfg.baseline.steps, 150))
    cfg.max_episodes_per_file = cfg.max_episodes_per_file or 300
    return cfg


def cell_path(out: Path, method: str, task: str, seed: int) -> Path:
    return out / "cells" / f"{method}__{task}__{seed}.json"


@dataclass
class PlaybookCellConfig:
    """What a Playbook+BC cell's results depend on (recorded in its run folder)."""

    data: DataConfig
    playbook: PlaybookTrainConfig
    play_bc: PlayBCTrainConfig
    eval: EvalConfig
    seed: int

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        check_window_stride(self)


HINT = "delete that folder, or pick another --out"


def data_file(data_dir: str, task: str) -> str:
    """A task's demonstration file, as given (run folders compare files resolved: ``same_files``)."""
    return str(Path(data_dir) / f"{task}.h5")


def _same_folder(field: str, value):
    """``cells_config.json``'s data folder compared resolved (relative: from the working directory, then the
    repository), its files as run folders compare them."""
    if field == "data_dir" and isinstance(value, str):
        return str(resolve_files([value])[0].resolve())
    return same_files(field, value)


DEFAULT_DATA_DIR = Table18Config.data_dir
"""the data of records made before they named their files"""


def run_playbook_cells(cfg: Table18Config, out: Path, seed: int) -> None:
    """One playbook on all tasks' data, one play BC per task, each task evaluated: the main recipe's stages."""
    if all(cell_path(out, "playbook_bc", t, seed).exists() for t in cfg.tasks):
        return
    # the other seeds' playbooks must have learned from the same tasks (cells recorded before this name none)
    other = {(k[2], tuple(c["playbook_tasks"])) for k, c in finished_cells(out).items()
             if k[0] == "playbook_bc" and "playbook_tasks" in c and tuple(c["playbook_tasks"]) != tuple(cfg.tasks)}
    if other:
        seed_other, tasks = sorted(other)[0]
        raise ConfigMismatchError(f"{out}: the playbook of seed {seed_other} learned from {list(tasks)}; this one "
                                  f"would learn from {list(cfg.tasks)} (--tasks), and one row would mix them; give "
                                  "--tasks as those cells were trained, or pick another --out")
    cell = PlaybookCellConfig(
        data=DataConfig(files=tuple(str(Path(cfg.data_dir) / f"{t}.h5") for t in cfg.tasks),
                        max_episodes_per_file=cfg.max_episodes_per_file),
        playbook=cfg.playbook, play_bc=cfg.play_bc, eval=EvalConfig(episodes=cfg.episodes, seed=seed, video=False),
        seed=seed)
    run = open_run(cell, "playbook_bc", seed, RunConfig(run_dir=str(out / "runs" / f"playbook_bc__{seed}"),
                                                         progress=cfg.progress), LoggerConfig(), hint=HINT)
    demos = load_data(cell.data, run, cell.playbook.horizon)
    run.record_config()
    playbook = train_playbook(cell.playbook, demos, run)
    state_play = convert(playbook, demos, run, cell.play_bc.window_stride)
    selectors = train_play_bc(cell.play_bc, state_play, playbook, run)
    save_playbook_bc(run.dir / "checkpoints" / "playbook_bc.pt", cell, playbook, selectors, demos.tasks)
    for task_id, task in enumerate(demos.tasks):
        def policy(env, bc=selectors[task], task_id=task_id):
            return playbook_bc_policy(playbook, bc, task_id, env.action_spec)

        row = evaluate_task(policy, task, demos.obs_dim, cell.eval, run.dir / "eval", run.progress, demos=demos)
        write_cell(cell_path(out, "playbook_bc", task, seed), dict(row, method="playbook_bc", train_seed=seed,
                                                                   playbook_tasks=list(cfg.tasks)))


def write_cell(path: Path, row: dict) -> None:
    """A finished cell, with the torch threads it ran at (a thread count changes float rounding, so results; not
    compared on resume: --ray trials run at --cpus-per-trial, local runs at torch's default)."""
    write_json(dict(row, threads=row.get("threads", torch.get_num_threads())), path)


def run_baseline_cell(cfg: Table18Config, out: Path, method: str, task: str, seed: int, match_params: int) -> None:
    """A baseline trained on one task's data and evaluated there."""
    path = cell_path(out, method, task, seed)
    if path.exists():
        return
    reads = METHODS[method].reads  # only these are recorded (a record made before this held every field)
    record = dict(method=method, task=task, seed=seed,
                  baseline={k: v for k, v in dataclasses.asdict(cfg.baseline).items() if k in reads},
                  max_episodes_per_file=cfg.max_episodes_per_file, match_params=match_params,
                  files=[data_file(cfg.data_dir, task)])
    run = open_run(record, f"{method}__{task}", seed,
                   RunConfig(run_dir=str(out / "runs" / f"{method}__{task}__{seed}"), progress=cfg.progress), hint=HINT,
                   defaults={"files": [data_file(DEFAULT_DATA_DIR, task)],  # a record naming no file
                             "baseline": RECORDED_BEFORE},
                   ignore=unread_fields(method))
    data = DataConfig(files=(str(Path(cfg.data_dir) / f"{task}.h5"),), max_episodes_per_file=cfg.max_episodes_per_file)
    demos = load_data(data, run, horizon=1)
    run.record_config()
    baseline, train_s = train_baseline(method, cfg.baseline, demos, run, match_params, name=f"{method}_{task}")
    summary = evaluate_task(lambda env: baseline_policy(baseline, demos, env.action_spec), task, demos.obs_dim,
                            EvalConfig(episodes=cfg.episodes, seed=seed, video=False), run.dir / "eval",
                            cfg.progress, demos=demos)
    write_cell(path, dict(summary, method=method, train_seed=seed, params=baseline.num_params(),
                          hidden=baseline.hidden, train_s=train_s))


def playbook_param_count(cfg: Table18Config) -> int:
    """Parameters of the playbook every baseline is matched to (built on the first task's data)."""
    demos = load_data(DataConfig(files=tuple(str(Path(cfg.data_dir) / f"{t}.h5") for t in cfg.tasks),
                                 max_episodes_per_file=5), Run(Path(cfg.out) / "runs" / "param_count"),
                      cfg.playbook.horizon)
    return sum(p.numel() for p in build_playbook(cfg.playbook, demos).parameters())


def folder_match_params(out: Path) -> Optional[int]:
    """The parameter count ``OUT``'s cells were matched to (its ``cells_config.json``), if recorded: cells added
    later for one task (``--tasks LiftPegUpright-v1``) keep the folder's, where the playbook built on that task's
    states alone would be smaller."""
    path = out / "cells_config.json"
    return int(read_json(path, "delete it to record the folder's config again")["match_params"]) if path.exists() \
        else None


def cells_config(cfg: Table18Config, match_params: int) -> dict:
    """What every cell of an ``--out`` folder is trained under, recorded as ``OUT/cells_config.json``: cells added
    later (another method, seed or task) must share it, or one table would mix models (the playbook's sizes, the
    baselines' width matched to it, the training lengths, the episodes)."""
    return dict(playbook=dataclasses.asdict(cfg.playbook), play_bc=dataclasses.asdict(cfg.play_bc),
                baseline=dataclasses.asdict(cfg.baseline), match_params=match_params, episodes=cfg.episodes,
                max_episodes_per_file=cfg.max_episodes_per_file, data_dir=cfg.data_dir)


def guard_cells(cfg: Table18Config, out: Path, match_params: int) -> None:
    """Refuse (:class:`ConfigMismatchError`, naming the fields) to add cells to a folder whose cells were trained
    under another :func:`cells_config`; record it in a new folder. Only the baseline fields the methods run now
    read are compared; the record is not rewritten for the others. A folder whose cells predate the record is
    not checked (a warning says so)."""
    path = out / "cells_config.json"
    if not path.exists() and finished_cells(out):
        logger.warning("%s: its cells predate cells_config.json; new cells are not checked against them", out)
        return
    check_config(path, cells_config(cfg, match_params), defaults={"data_dir": DEFAULT_DATA_DIR,
                                                                  "baseline": RECORDED_BEFORE},
                 ignore=unread_fields(*cfg.methods),
                 canonical=_same_folder, hint=f"pick another --out, or give the flags {out}'s cells were trained "
                 "with (its cells_config.json)")


def finished_cells(out: Path) -> dict:
    """{(method, task, seed): cell} for every finished cell in ``OUT/cells``."""
    rows = {}
    for p in written(out / "cells", "*__*__*.json"):
        method, task, seed = p.stem.split("__")
        if method in ALL_METHODS:
            rows[(method, task, int(seed))] = read_json(p, "delete it to run the cell again")
    return rows


def write_outputs(cfg: Table18Config, out: Path) -> str:
    """Writes the table, CSV and chart from every finished cell in OUT, not only this run's: a run of one method
    or one task (e.g. ``--methods cql``) adds its column to the folder's table instead of replacing the table."""
    rows = finished_cells(out)
    methods = [m for m in ALL_METHODS if m in cfg.methods or any(k[0] == m for k in rows)]
    tasks = list(cfg.tasks) + sorted({k[1] for k in rows} - set(cfg.tasks))
    with atomic_path(out / "episodes.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "task", "seed", "episode", "episode_seed", "success_once", "success_at_end"])
        for (method, task, seed), r in sorted(rows.items()):
            for i, (once, end, es) in enumerate(zip(r["success_once_per_episode"], r["success_at_end_per_episode"],
                                                   r["episode_seeds"])):
                w.writerow([method, task, seed, i, es, int(once), int(end)])
    table = table_from_csv(out / "episodes.csv", methods, tasks)
    write_text(table + "\n", out / "table18.md")
    bar_chart(out / "episodes.csv", methods, tasks, out / "table18.png")
    return table


def _per_seed(csv_path: Path) -> dict:
    """{(method, task): {seed: success_once rate}} from an episodes CSV."""
    acc: dict = {}
    with open(csv_path) as f:
        for r in csv.DictReader(f):
            acc.setdefault((r["method"], r["task"]), {}).setdefault(int(r["seed"]), []).append(int(r["success_once"]))
    return {k: {s: float(np.mean(v)) for s, v in seeds.items()} for k, seeds in acc.items()}


def table_from_csv(csv_path: Path, methods=ALL_METHODS, tasks=None) -> str:
    """The paper's layout: one row per task, one column per method (ours, then the paper's in brackets)."""
    stats = _per_seed(csv_path)
    tasks = tasks or sorted({t for _, t in stats})
    head = "| Task | " + " | ".join(f"{m} (ours) | {m} (paper)" for m in methods) + " |"
    lines = [head, "| --- |" + " --- | --- |" * len(methods)]
    for task in tasks:
        cells = []
        for m in methods:
            v = list(stats.get((m, task), {}).values())
            ours = f"{np.mean(v):.2f} ± {np.std(v):.2f} (n={len(v)})" if v else "–"
            cells += [ours, PAPER.get(task, {}).get(m, "–")]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bar_chart(csv_path: Path, methods, tasks, png: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        logging.warning("matplotlib is not installed (pip install -e '.[bench]'); no bar chart")
        return
    stats = _per_seed(csv_path)
    fig, ax = plt.subplots(figsize=(2 + 1.6 * len(tasks), 3.2))
    width = 0.8 / len(methods)
    for k, m in enumerate(methods):
        means = [np.mean(list(stats.get((m, t), {0: np.nan}).values())) for t in tasks]
        stds = [np.std(list(stats.get((m, t), {0: np.nan}).values())) for t in tasks]
        ax.bar(np.arange(len(tasks)) + k * width, means, width, yerr=stds, label=m, capsize=3)
    ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def cell_jobs(cfg: Table18Config, out: Path) -> list[dict]:
    """The unfinished cells' jobs: one per playbook seed (every task's cell), one per baseline cell."""
    jobs = []
    for seed in cfg.seeds:
        if "playbook_bc" in cfg.methods and not all(cell_path(out, "playbook_bc", t, seed).exists() for t in cfg.tasks):
            jobs.append(dict(method="playbook_bc", seed=seed))
        for method in cfg.methods:
            if method in METHODS:
                jobs += [dict(method=method, task=t, seed=seed) for t in cfg.tasks
                         if not cell_path(out, method, t, seed).exists()]
    return jobs


def run_job(cfg: Table18Config, out: Path, job: dict, match_params: int, threads: Optional[int] = None) -> dict:
    """One job of :func:`cell_jobs`; returns its cells' success rates."""
    if threads:
        torch.set_num_threads(threads)
    if job["method"] == "playbook_bc":
        run_playbook_cells(cfg, out, job["seed"])
        tasks = cfg.tasks
    else:
        run_baseline_cell(cfg, out, job["method"], job["task"], job["seed"], match_params)
        tasks = (job["task"],)
    return {f"{t}/success_once": read_json(cell_path(out, job["method"], t, job["seed"]))["success_once"]
            for t in tasks}


def main(argv: Optional[Sequence[str]] = None) -> None:
    cfg = cli(Table18Config, argv=argv, description=__doc__.split("\n\n")[0])
    if cfg.quick:
        cfg = quick(cfg)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    for t in cfg.tasks:
        if not (Path(cfg.data_dir) / f"{t}.h5").exists():
            raise SystemExit(f"{Path(cfg.data_dir) / f'{t}.h5'} is missing: python -m torchrl_playbook.data.collect "
                             f"--task {t} --episodes 1000 --out {Path(cfg.data_dir) / f'{t}.h5'}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    match = folder_match_params(out) or playbook_param_count(cfg)
    jobs = [] if cfg.report_only else cell_jobs(cfg, out)
    errors: list[str] = []
    try:
        if jobs:
            guard_cells(cfg, out, match)
        if cfg.ray and jobs:

            # absolute paths, resolved here: Tune starts trials in their own working directories
            root = out.resolve()
            worker_cfg = dataclasses.replace(cfg, progress=False, data_dir=str(Path(cfg.data_dir).resolve()),
                                             out=str(root))
            errors = run_on_tune(jobs, lambda job: run_job(worker_cfg, root, job, match, cfg.cpus_per_trial),
                                 root / "ray", address=cfg.address, cpus=cfg.cpus, cpus_per_trial=cfg.cpus_per_trial,
                                 gpus_per_trial=cfg.gpus_per_trial)
        else:
            for job in jobs:
                run_job(cfg, out, job, match)
    except (ConfigMismatchError, TrajectoryFileError, UnreadableFileError) as e:  # bad input: one line, status 2
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    table = write_outputs(cfg, out)
    print(table)
    print(f"\nplaybook parameters (baselines matched to it): {match}; wall time {time.time() - start:.0f} s")
    exit_if_failed(errors)


