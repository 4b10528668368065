"""The paper's Table 2 on PlayTable-v1: sub-task chains of k = 2 and 3, Playbook's goal-conditioned selectors
against raw-action goal-conditioned baselines, mean ± std over training seeds.

    python benchmarks/play_table.py                                   # 3 seeds, 100 scenarios per k
    python benchmarks/play_table.py --seeds 0 --threads 1 --methods psi_greedy gcbc gc_bc
    python benchmarks/play_table.py --report-only                     # the table from finished cells

Per seed, Playbook's columns come from one ``recipes/maniskill_plan.py`` run (``OUT/runs/seed{k}``); the
baselines (GCBC, GC-IQL, GC-CQL: TorchRL's ``BCLoss``, ``IQLLoss``, ``CQLLoss`` on [state, goal] with relabelled
goals, reward 1 at the goal) train on the same data with their parameters matched to the playbook's, as in
Table 18, and run on the same scenarios (``OUT/scenarios``) with the same step budget. TT+IQL (``tt_iql``) plans
raw actions with a trajectory transformer trained on the same data and scores them by GC-IQL's value (its own
GC-IQL, trained as the ``gc_iql`` column's). Writes ``OUT/table2.md`` and ``OUT/table2.png``: after training, over
every finished cell of the folder (a call with ``--seeds 2 --methods gc_cql`` adds its cells to the table); with
``--report-only``, over the ``--methods`` and ``--seeds`` given.
``--plan.scenarios.workers N`` evaluates every column's scenarios in N processes (give each one thread with
``--threads 1`` on few cores). A finished cell resumes; under a changed config only with ``--plan.force``, which
recomputes what the change makes stale (more chain lengths or scenarios: only the evaluations missing).
"""
from __future__ import annotations

import dataclasses
import logging
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from torchrl_playbook.baselines import RECORDED_BEFORE, BaselineConfig, unread_fields
from torchrl_playbook.checks import FieldError, run_checks
from torchrl_playbook.config import PlanConfig, RunConfig, TTTrainConfig, cli, replace
from torchrl_playbook.io import read_json, write_json, write_text
from torchrl_playbook.pipeline import (
    BaselinePolicy, TTIQLPolicy, build_playbook, load_data, open_run, train_gc_baseline, train_trajectory_model,
)
from torchrl_playbook.pipeline.plan import KEEPS_EVALUATIONS, check_goal_reward
from torchrl_playbook.pipeline.run import remove_matching
from torchrl_playbook.planning import chain_metrics, chain_table, evaluate_scenarios, make_scenarios
from torchrl_playbook.planning.scenarios import evaluation_seed

logger = logging.getLogger(__name__)
PLAYBOOK_METHODS = ("psi_greedy", "psi_policy", "psi_bcq", "gcbc", "beam", "mcts")
BASELINES = {"gc_bc": "bc", "gc_iql": "iql", "gc_cql": "cql", "tt_iql": "iql"}
LABELS = dict(psi_greedy="Playbook (Psi-greedy)", psi_policy="Playbook (Psi's policy)", psi_bcq="Playbook (Psi-BCQ)",
              gcbc="Playbook+GCBC", beam="Playbook (beam)", mcts="Playbook (MCTS)", gc_bc="GCBC", gc_iql="GC-IQL",
              gc_cql="GC-CQL", tt_iql="TT+IQL")


@dataclass
class Table2Config:
    """Table 2 on PlayTable-v1."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds"""
    methods: tuple[str, ...] = PLAYBOOK_METHODS + tuple(BASELINES)
    """columns: psi_greedy, psi_policy, psi_bcq, gcbc, beam, mcts (Playbook), gc_bc, gc_iql, gc_cql, tt_iql (raw actions)"""
    out: str = "results/play_table"
    """output folder"""
    threads: int | None = None
    """torch threads"""
    report_only: bool = False
    """train and evaluate nothing: the table from finished cells"""
    first: int | None = None
    """report on the first this many scenarios of each chain length only (to compare with runs on fewer)"""
    plan: PlanConfig = field(default_factory=PlanConfig)
    baseline: BaselineConfig = field(default_factory=lambda: BaselineConfig(iql_temperature=0.5, obs_clip=None))
    """GC-IQL's (and TT+IQL's value's) settings; IQL's temperature 0.5, what this table's figures ran at: the default
    3 was chosen on Table 18's tasks, not for goal-conditioned play"""
    tt: TTTrainConfig = field(default_factory=TTTrainConfig)

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        unknown = [m for m in self.methods if m not in LABELS]
        if unknown:
            raise FieldError(self, "methods", f"unknown {unknown}; known: {', '.join(LABELS)}")
        if any(m in BASELINES for m in self.methods):
            check_goal_reward(self.baseline)  # before any training


def run_seed(cfg: Table2Config, seed: int, plan_main) -> None:
    out = Path(cfg.out)
    selectors = tuple(m for m in cfg.methods if m in PLAYBOOK_METHODS)
    plan = replace(cfg.plan, dict(seed=seed, scenarios=dict(cache_dir=str(out / "scenarios"))))
    plan = dataclasses.replace(plan, run=RunConfig(run_dir=str(out / "runs" / f"seed{seed}"), threads=cfg.threads,
                                                   progress=cfg.plan.run.progress, force=cfg.plan.run.force))
    if selectors:
        plan_main(dataclasses.replace(plan, selectors=selectors))
    baselines = [m for m in cfg.methods if m in BASELINES]
    if not baselines:
        return
    sc = plan.scenarios
    sets = {k: make_scenarios(k, sc.scenarios, path=out / "scenarios" / f"k{k}_n{sc.scenarios}.pt")
            for k in sc.chains}
    for m in baselines:
        described = dict(plan=dataclasses.asdict(plan), baseline=dataclasses.asdict(cfg.baseline), method=m)
        if m == "tt_iql":
            described["tt"] = dataclasses.asdict(cfg.tt)
        run = open_run(described, m,
                       seed, RunConfig(run_dir=str(out / "runs" / f"seed{seed}_{m}"), threads=cfg.threads,
                                       progress=plan.run.progress, force=plan.run.force),
                       on_force=remove_stale_cell_outputs, hint="pass --plan.force to resume under the new config",
                       ignore=unread_fields(BASELINES[m]),  # a default changed for another method stales nothing
                       # records made before these fields: the goal-conditioned baselines refuse any other value
                       defaults={"baseline": dict(RECORDED_BEFORE, success_ends=None)})
        demos = load_data(plan.data, run, plan.playbook.horizon)
        run.record_config()
        playbook = build_playbook(plan.playbook, demos)
        match = sum(p.numel() for p in playbook.parameters() if p.requires_grad)
        baseline = train_gc_baseline(BASELINES[m], cfg.baseline, demos, run, match_params=match)
        if m == "tt_iql":
            model = train_trajectory_model(cfg.tt, demos, run)
            make_policy = TTIQLPolicy(model, baseline, cfg.tt.plan)
        else:
            make_policy = BaselinePolicy(baseline, demos)
        for k, scenarios in sets.items():
            evaluate_scenarios(make_policy, scenarios,
                               sc.budget_per_subtask, out=run.dir / "eval" / f"{m}_k{k}.json",
                               obs_pad_to=demos.obs_dim, progress=plan.run.progress, name=m,
                               seed=evaluation_seed(seed, m, k), workers=sc.workers, threads=cfg.threads)


PLAYBOOK_ONLY = ("plan.selectors", "plan.psi", "plan.gcbc", "plan.delta", "plan.beam", "plan.mcts", "plan.bcq_threshold",
                 "plan.replan_every", "plan.logger")
"""recorded fields of a raw-action cell that only the Playbook columns read"""


def remove_stale_cell_outputs(run_dir, changed: list[str], old: dict, new: dict) -> list:
    """What ``--plan.force`` does to a raw-action cell's folder (``runs/seed{k}_{method}``): the chain lengths,
    the scenarios' folder and their number, and the Playbook columns' settings stale nothing (an evaluation is kept
    per chain length and extended to more scenarios); TT+IQL's planner settings (``tt.plan.*``) and the other
    scenario settings the evaluations; a field of the trajectory transformer (``tt.*``) its checkpoint too; any
    other (data, seed, playbook sizes, ``baseline.*``) every checkpoint. ``old``, ``new``: flattened records."""
    unread = tuple(f"plan.{f}" for f in KEEPS_EVALUATIONS) + PLAYBOOK_ONLY
    changed = [f for f in changed if not any(f == u or f.startswith(u + ".") for u in unread)]
    if not changed:
        return []
    if all(f.startswith(("tt.plan.", "plan.scenarios.")) for f in changed):
        patterns = ["eval"]
    elif all(f.startswith(("tt.", "plan.scenarios.")) for f in changed):
        patterns = ["checkpoints/tt.pt", "eval"]
    else:
        patterns = ["checkpoints", "eval"]
    removed = remove_matching(run_dir, patterns)
    if removed:
        logging.getLogger(__name__).warning("removed what the changed config makes stale: %s",
                                            ", ".join(map(str, removed)))
    return removed


def _summaries(cfg: Table2Config, m: str, k: int) -> list[dict]:
    """The finished evaluations of method ``m`` on chains of ``k``, one per seed (a planners-only run, such as
    ``recipes/maniskill_plan.py --selectors beam mcts --run-dir OUT/runs/seed0_planners``, or one selector's,
    ``OUT/runs/seed0_beam``, counts too)."""
    out = []
    for seed in cfg.seeds:
        names = ([f"seed{seed}", f"seed{seed}_planners", f"seed{seed}_{m}"] if m in PLAYBOOK_METHODS
                 else [f"seed{seed}_{m}"])
        for name in names:
            f = Path(cfg.out) / "runs" / name / "eval" / f"{m}_k{k}.json"
            if f.exists():
                s = read_json(f)
                if cfg.first is not None:
                    if len(s["results"]) < cfg.first:
                        break
                    s = dict(s, **chain_metrics(s["results"][: cfg.first], k))
                out.append(s)
                break
    return out


def _table_contents(table: str) -> dict[int, dict[str, int]]:
    """{k: {column label: training seeds}} of a Table-2 markdown file (its footers: "N training seed(s)" for
    every column, or "training seeds: A 4, B 3"): how a table written before ``table2.json`` is read."""
    out, k = {}, None
    for line in table.splitlines():
        if m := re.match(r"\| k = (\d+) \|(.*)\|$", line):
            k = int(m.group(1))
            out[k] = {c.strip(): 0 for c in m.group(2).split("|")}
        elif k is not None and (m := re.search(r"(\d+) training seed", line)):
            out[k] = dict.fromkeys(out[k], int(m.group(1)))
        elif k is not None and "training seeds: " in line:
            for part in line.split("training seeds: ", 1)[1].split(", "):
                label, _, n = part.rpartition(" ")
                if label in out[k] and n.isdigit():
                    out[k][label] = int(n)
    return out


def covers(new: dict[int, dict[str, int]], old: dict[int, dict[str, int]]) -> bool:
    """Whether a table of contents ``new`` ({k: {column label: training seeds}}) holds every chain length and
    column of ``old``, each on as many seeds."""
    return all(k in new and all(label in new[k] and n <= new[k][label] for label, n in cols.items())
               for k, cols in old.items())


def _recorded_contents(md: Path) -> Optional[dict[int, dict[str, int]]]:
    """What the table at ``md`` holds: its ``.json`` record, or its markdown read for a table written before."""
    if md.with_suffix(".json").exists():
        return {int(k): v for k, v in read_json(md.with_suffix(".json"), "delete it with its table").items()}
    return _table_contents(md.read_text()) if md.exists() else None


def report(cfg: Table2Config, scenarios: int | None = None) -> str:
    """Table 2 of ``cfg``'s methods and seeds (``OUT/table2.md``, ``.png``); with ``scenarios``, only the cells
    evaluated on that many scenarios (one condition per table)."""
    out = Path(cfg.out)
    tables, bars, contents = [], {}, {}
    for k in cfg.plan.scenarios.chains:
        cols = {LABELS[m]: v for m in cfg.methods
                if (v := [s for s in _summaries(cfg, m, k) if scenarios is None or s["scenarios"] == scenarios])}
        if cols:
            tables.append(chain_table(cols, k))
            bars[k] = {name: [s["avg_length"] for s in v] for name, v in cols.items()}
            contents[k] = {name: len(v) for name, v in cols.items()}
    table = "\n\n".join(tables)
    out.mkdir(parents=True, exist_ok=True)
    suffix = f"_first{cfg.first}" if cfg.first else ""
    old = out / f"table2{suffix}.md"
    recorded = _recorded_contents(old)
    if recorded is not None and not covers(contents, recorded):
        suffix += ".partial"  # e.g. a checkout without the other columns' run folders: the fuller table stays
        logger.warning("%s holds columns or seeds this table lacks; it is kept, this one goes to table2%s.md", old,
                       suffix)
    write_text(table + "\n", out / f"table2{suffix}.md")
    write_json(contents, out / f"table2{suffix}.json")
    if not bars:
        return table
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, len(bars), figsize=(4.5 * len(bars), 3.5), squeeze=False)
        for ax, (k, cols) in zip(axes[0], bars.items()):
            names = list(cols)
            ax.bar(range(len(names)), [np.mean(v) for v in cols.values()], yerr=[np.std(v) for v in cols.values()],
                   capsize=3)
            ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
            ax.set_title(f"chains of {k}: average length"), ax.set_ylim(0, k)
        fig.tight_layout()
        fig.savefig(out / f"table2{suffix}.png", dpi=120)
    except ImportError:
        pass
    return table


def main(argv=None) -> None:
    cfg = cli(Table2Config, argv=argv, description=__doc__)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    if not cfg.report_only:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
        from maniskill_plan import main as plan_main

        for seed in cfg.seeds:
            run_seed(cfg, seed, plan_main)
        print(folder_report(cfg))
    else:
        print(report(cfg))


def folder_report(cfg: Table2Config) -> str:
    """:func:`report` over every finished cell of ``OUT`` on the folder's full number of scenarios (the largest
    any cell has): every method, every training seed with a run folder (``runs/seed{k}`` or
    ``runs/seed{k}_{suffix}``), not only those of ``cfg``. Cells on fewer scenarios (e.g. TT+IQL's first 20) stay
    out, so one table holds one condition: ``--report-only --first N`` tables them."""
    seeds = {int(m.group(1)) for d in (Path(cfg.out) / "runs").glob("seed*") if (m := re.match(r"seed(\d+)", d.name))}
    cfg = dataclasses.replace(cfg, methods=tuple(LABELS), seeds=tuple(sorted(seeds)), first=None)
    counts = [s["scenarios"] for m in cfg.methods for k in cfg.plan.scenarios.chains for s in _summaries(cfg, m, k)]
    return report(cfg, scenarios=max(counts, default=None))


if __name__ == "__main__":
    main()
