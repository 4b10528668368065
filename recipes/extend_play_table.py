"""Continual play learning on PlayTable-v1 (sec. 4 and 6.3, App. E and H): a base playbook on play data of some
sub-tasks, then one step per new set of play data, each step extending the playbook (everything trained so far
frozen) and adding its own planning set {Delta_i, Psi_i}; MCTS over every planning set so far chooses the plays.

    python recipes/extend_play_table.py                     # base: push_a, pull_b, stack_c; step 1: + press_button
    python recipes/extend_play_table.py --steps push_a,pull_b push_a,pull_b,stack_c push_a,pull_b,stack_c,press_button
    python recipes/extend_play_table.py --preset smoke      # minutes, end to end
    python recipes/extend_play_table.py --preset anchored   # the kept old windows held on their plays (docs/continual.md)

Data: step i's play data (``{data_dir}/PlayTable-v1_{a+b+...}.h5``) is play over its sub-tasks only
(``python -m torchrl_playbook.data.collect --task PlayTable-v1 --subtasks ...``, ManiSkill seeds from 10**6 i),
collected here when missing. As in the paper, the base data is the largest and each step's is a fraction of it;
every step trains on its own data plus the first ``keep_old`` share of each earlier step's episodes.

Planning set i is Psi and Delta trained on step i's data converted by the playbook of step i (over every play that
exists then; the plays of earlier steps are frozen, so the earlier sets stay valid). After every step the
sub-task chain scenarios are evaluated with MCTS over all sets so far (``mcts``) and, from step 1 on, over the
newest set alone (``mcts_newest``: what mixing the sets adds); ``--mcts.critic last`` or ``gain`` values the
leaves otherwise, ``--mcts.normalize`` normalizes the values in the search and ``--mcts.goal-support`` searches a
set only toward goals in its data's state range (the evaluations are named by all three, so every variant's stay
in one folder); ``--evaluate last`` evaluates the final model only (Table 4).
``results.md``: Table 3's layout (rows: init, step 1..; columns: the sub-tasks, success on the 1-chains; a
sub-task in no data learned so far is marked) and the average length of every chain length, then Figure 6's
question (the share of old and new plays MCTS acts with, per goal sub-task); ``results.png`` draws both.
Resumes every stage in the same ``--run-dir``.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np

from torchrl_playbook.checks import FieldError, positive, run_checks
from torchrl_playbook.config import (
    ANCHORED_EXTENSION, DataConfig, DeltaTrainConfig, ExtensionConfig, LoggerConfig, PlaybookTrainConfig, PsiTrainConfig, RunConfig,
    ScenarioConfig, _Flat,
)
from torchrl_playbook.data import TrajectoryFileError, read_metadata
from torchrl_playbook.envs.play_table import SUBTASKS, step_file, step_subtasks
from torchrl_playbook.io import write_json, write_text
from torchrl_playbook.pipeline import SelectorPolicy, convert, load_data, open_run, train_playbook, train_psi
from torchrl_playbook.pipeline.extend import kept_episodes, train_extension
from torchrl_playbook.pipeline.plan import KEEPS_EVALUATIONS, train_delta
from torchrl_playbook.pipeline.run import remove_matching, run_recipe, wall_time
from torchrl_playbook.planning import PsiGreedy, continual_chain_table, evaluate_scenarios, make_scenarios
from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet, search_suffix
from torchrl_playbook.planning.scenarios import evaluation_seed, subtask_success

TASK = "PlayTable-v1"
STEP_SEED = 10**6
"""step i's play data starts at ManiSkill seed i * STEP_SEED"""


@dataclass
class ExtendPlanConfig:
    """Continual play learning on PlayTable-v1 with MCTS over every step's planning set."""

    steps: tuple[str, ...] = ("push_a,pull_b,stack_c", "push_a,pull_b,stack_c,press_button")
    """each step's play data, as the comma-separated sub-tasks its episodes do; the first trains the base playbook
    and every later one adds at least one sub-task"""
    episodes: tuple[int, ...] = (400, 100)
    """play episodes per step (collected when the file is missing)"""
    data_dir: str = "demos/play_table_continual"
    """folder of the steps' play data"""
    playbook: PlaybookTrainConfig = field(default_factory=PlaybookTrainConfig)
    extension: ExtensionConfig = field(default_factory=lambda: ExtensionConfig(steps=15000))
    """a step's training; 15,000 steps, not the ManiSkill tasks' 5,000: at 5,000 a step's plays did not redo its
    new sub-task even given the recorded plays (press_button 2 of 29 episodes, 13 of 29 at 15,000; results/README.md)"""
    psi: PsiTrainConfig = field(default_factory=PsiTrainConfig)
    delta: DeltaTrainConfig = field(default_factory=DeltaTrainConfig)
    mcts: MCTSConfig = field(default_factory=MCTSConfig)
    scenarios: ScenarioConfig = field(default_factory=lambda: ScenarioConfig(chains=(1, 2)))
    evaluate: Literal["every", "last"] = "every"
    """which evaluations run: after ``every`` step, MCTS over every set so far and from step 1 on over the newest
    set alone; or after the ``last`` step only, over every set (the final model, as the paper's Table 4). Those
    already in the run folder are read either way"""
    replan_every: Optional[int] = None
    """steps a chosen play is held before MCTS chooses again (default: the playbook's window H)"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    run: Annotated[RunConfig, _Flat] = field(default_factory=RunConfig)
    seed: int = 0
    """training seed"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if self.extension.distill_steps:
            raise FieldError(self, "extension.distill_steps", "is not run here (a planning set reads the summed "
                             "embedding's conversion): recipes/extend_playbook.py only")
        if self.delta.extra_files:
            raise FieldError(self, "delta.extra_files", "each step's Delta trains on that step's data: "
                             "recipes/maniskill_plan.py only")
        if len(self.steps) < 2:
            raise FieldError(self, "steps", f"must name two or more steps (the base and an extension), got {self.steps}")
        if len(self.episodes) != len(self.steps):
            raise FieldError(self, "episodes", f"must give one count per step ({len(self.steps)}), got {self.episodes}")
        if any(n < 1 for n in self.episodes):
            raise FieldError(self, "episodes", f"every count must be positive, got {self.episodes}")
        seen: set[str] = set()
        for i, step in enumerate(self.steps):
            names = step_subtasks(step)
            unknown = [s for s in names if s not in SUBTASKS]
            if unknown or not names or len(set(names)) != len(names):
                raise FieldError(self, "steps", f"step {i} ({step!r}) must name different sub-tasks of "
                                 f"{', '.join(SUBTASKS)}")
            if i and not set(names) - seen:
                raise FieldError(self, "steps", f"step {i} ({step!r}) adds no sub-task to the earlier steps'")
            seen |= set(names)
        positive(self, "replan_every", optional=True)


PRESETS = {
    "default": dict(),
    "anchored": dict(extension=ANCHORED_EXTENSION),
    "smoke": dict(episodes=(12, 6), data_dir="demos/play_table_continual_smoke", playbook=dict(steps=40, batch_size=32, reseed_every=20),
                  extension=dict(steps=30, batch_size=32, new_plays=2, new_primitives=1, keep_old=0.2),
                  psi=dict(steps=30, batch_size=32), delta=dict(steps=10, batch_size=4, model=dict(transitions=2)),
                  mcts=dict(iterations=3, depth=2), scenarios=dict(chains=(1,), scenarios=2, budget_per_subtask=10)),
}


def ensure_step_data(cfg: ExtendPlanConfig, i: int) -> Path:
    """Step ``i``'s play data: collected when missing; an existing file must hold play over the same sub-tasks and
    at least the episodes asked for."""
    from torchrl_playbook.data.collect import collect

    path, names = step_file(cfg.data_dir, cfg.steps[i]), step_subtasks(cfg.steps[i])
    if not path.exists():
        collect(TASK, cfg.episodes[i], path, seed=i * STEP_SEED, exact=True, subtasks=tuple(names))
    generator = read_metadata(path).get("generator", {})
    if sorted(generator.get("subtasks") or SUBTASKS) != sorted(names) or generator.get("episodes", 0) < cfg.episodes[i]:
        raise TrajectoryFileError(f"{path}: holds {generator.get('episodes')} episodes of play over "
                                  f"{generator.get('subtasks') or list(SUBTASKS)}, not {cfg.episodes[i]} over {names}; "
                                  "move it away to collect it again")
    return path


def remove_stale_outputs(run_dir: Path, changed: list[str], old: dict, new: dict) -> list[Path]:
    """What ``--force`` removes: everything for a changed base (playbook, data, seed, threads), the extensions and
    every planning set after the base for a changed extension, that planning-set part for changed Psi or Delta
    settings, and the evaluations always, unless only the chain lengths, the scenarios' folder or number or
    ``evaluate`` changed (an evaluation is kept per chain length, and extended or cut to the number asked for)."""
    # evaluations are named by the search (search_suffix) and ``evaluate`` only skips some: a change stales none
    changed = [f for f in changed if f not in (*KEEPS_EVALUATIONS, "mcts.critic", "mcts.normalize", "mcts.goal_support",
                                         "evaluate")]
    if not changed:
        return []
    heads = {f.split(".")[0] for f in changed}
    patterns = ["eval"]
    if heads & {"playbook", "steps", "episodes", "data_dir", "seed", "run"}:
        patterns.append("checkpoints")
    if "extension" in heads:
        patterns += ["checkpoints/step*.pt", "checkpoints/step*_explained.json", "checkpoints/psi_step[1-9]*.pt",
                     "checkpoints/delta_step[1-9]*.pt"]
    patterns += [f"checkpoints/{h}_step*.pt" for h in ("psi", "delta") if h in heads]
    return remove_matching(run_dir, patterns)


def main(cfg: ExtendPlanConfig) -> dict:
    start = time.time()
    run = open_run(cfg, "extend_plan", cfg.seed, cfg.run, cfg.logger, on_force=remove_stale_outputs)
    with run.stage("data"):
        files = [ensure_step_data(cfg, i) for i in range(len(cfg.steps))]
    H = cfg.playbook.horizon
    data = lambda f, n=None: DataConfig(files=(str(f),), max_episodes_per_file=n)  # noqa: E731
    with run.stage("load"):
        # the episodes asked for, though the file may hold more (ensure_step_data accepts a fuller file)
        demos = [load_data(data(f, cfg.episodes[i]), run, H, buffer=f"demos_step{i}") for i, f in enumerate(files)]
    run.record_config()
    cache = Path(cfg.scenarios.cache_dir or run.dir / "scenarios")
    with run.stage("scenarios"):
        chains = {k: make_scenarios(k, cfg.scenarios.scenarios, path=cache / f"k{k}_n{cfg.scenarios.scenarios}.pt",
                                    progress=run.progress) for k in cfg.scenarios.chains}
    with run.stage("playbook"):
        playbook = train_playbook(cfg.playbook, demos[0], run)
    sets, rows, plays = [], [], []
    for i in range(len(cfg.steps)):
        if i:
            kept = [load_data(data(f, kept_episodes(cfg.extension.keep_old, d.num_episodes)), run, H,
                              buffer=f"kept_step{j}_at{i}") for j, (f, d) in enumerate(zip(files[:i], demos[:i]))]
            with run.stage(f"extend_{i}"):
                train_extension(cfg.extension, playbook, demos[i], kept, run, f"step{i}", cfg.playbook.loss)
        plays.append(playbook.plays.num_plays)
        with run.stage(f"planning_set_{i}"):
            state_play = convert(playbook, demos[i], run, name=f"state_play_step{i}")
            psi = train_psi(cfg.psi, state_play, playbook, run, name=f"psi_step{i}")
            delta = train_delta(cfg.delta, state_play, run, playbook, name=f"delta_step{i}")
        low, high = state_play.state_range()
        sets.append(PlanningSet(delta, PsiGreedy(psi).q_values, state_low=low, state_high=high))
        planners = {"mcts": MCTSPlanner(list(sets), cfg.mcts)}
        if i:
            planners["mcts_newest"] = MCTSPlanner([sets[-1]], cfg.mcts)
        row = {}
        with run.stage(f"eval_{i}"):
            for name, planner in planners.items():
                for k, scenarios in chains.items():
                    judged = search_suffix(cfg.mcts, len(planner.sets))
                    # the goal support draws as the search without it: a goal every set supports replays exactly
                    draws = search_suffix(dataclasses.replace(cfg.mcts, goal_support=None), len(planner.sets))
                    out = run.dir / "eval" / f"step{i}_{name}{judged}_k{k}.json"
                    cached = out.exists()
                    if not cached and cfg.evaluate == "last" and (i < len(cfg.steps) - 1 or name != "mcts"):
                        continue
                    row[name, k] = evaluate_scenarios(
                        SelectorPolicy(playbook, planner, cfg.replan_every), scenarios,
                        cfg.scenarios.budget_per_subtask, out=out, obs_pad_to=demos[0].obs_dim,
                        progress=run.progress, name=f"step {i} {name}",
                        seed=evaluation_seed(cfg.seed, f"step{i}_{name}{draws}", k), workers=cfg.scenarios.workers,
                        threads=cfg.run.threads)
                    if not cached:
                        run.log(f"eval/step{i}/{name}/k{k}/avg_length", row[name, k]["avg_length"])
        rows.append(row)
    table = continual_chain_table(cfg.steps, [{(j, n, k): s for j, row in enumerate(rows)
                                                  for (n, k), s in row.items()}])
    notes = ([f"MCTS over several sets values its leaves by `--mcts.critic {cfg.mcts.critic}`"]
             if cfg.mcts.critic != "own" else []) + (
        ["every MCTS search min-max normalizes its values (`--mcts.normalize`)"] if cfg.mcts.normalize else []) + (
        [f"MCTS over several sets searches a set only toward goals in its data's state range "
         f"(`--mcts.goal-support {cfg.mcts.goal_support:g}`)"] if cfg.mcts.goal_support is not None else [])
    if notes:
        table += "\n\n" + "; ".join(notes) + "."
    usage = play_origins(rows[-1].get(("mcts", 1)), plays) if 1 in chains else {}
    if usage:
        table += "\n\n" + usage_table(usage, len(plays))
    write_text(table + "\n", run.dir / "results.md")
    if 1 in chains:
        plot(rows, usage, run.dir / "results.png")
    write_json(dict(steps=list(cfg.steps), plays_per_step=plays, usage=usage,
                    rows=[{f"{n}_k{k}": s for (n, k), s in row.items()} for row in rows]),
               run.dir / "results.json", indent=1)
    run.write_timings(time.time() - start)
    return dict(rows=rows, table=table, run_dir=str(run.dir), timings=run.timings, total_timings=run.total_timings)


def play_origins(summary: dict | None, plays_per_step: list[int]) -> dict[str, list[float]]:
    """Figure 6's question on the 1-chains: per goal sub-task, the share of acting steps whose play was added at
    each step (the base's plays first); empty when the evaluation recorded no plays."""
    if not summary:
        return {}
    edges = [0, *plays_per_step]
    counts: dict[str, np.ndarray] = {}
    for r in summary["results"]:
        for s in r["subtasks"]:
            c = counts.setdefault(s, np.zeros(len(plays_per_step)))
            for p in r.get("plays", []):
                c[int(np.searchsorted(edges, p, side="right")) - 1] += 1
    return {s: (c / c.sum()).tolist() for s, c in counts.items() if c.sum()}


def usage_table(usage: dict[str, list[float]], steps: int) -> str:
    head = ["goal sub-task"] + ["base plays"] + [f"step {i} plays" for i in range(1, steps)]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for s in SUBTASKS:
        if s in usage:
            lines.append(f"| {s} | " + " | ".join(f"{v:.2f}" for v in usage[s]) + " |")
    return "\n".join(lines) + "\n\nshare of the acting steps on the 1-chains after the last step, MCTS over every set"


def plot(rows, usage: dict, path: Path) -> None:
    """Table 3 as bars (success per goal sub-task on the 1-chains after each step, MCTS over every set) beside
    Figure 6 (the share of each step's plays in the acting steps after the last step)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    x = np.arange(len(SUBTASKS))
    width = 0.8 / len(rows)
    for i, row in enumerate(rows):
        if ("mcts", 1) not in row:  # not evaluated (--evaluate last)
            continue
        per = subtask_success(row["mcts", 1])
        a.bar(x + i * width, [per.get(s, (0.0, 0))[0] for s in SUBTASKS], width,
              label="init" if i == 0 else f"step {i}")
    a.set_xticks(x + 0.4 - width / 2, SUBTASKS, fontsize=8), a.set_ylim(0, 1), a.set_ylabel("success (1-chains)")
    a.legend(fontsize=7), a.set_title("after each step, MCTS over every set", fontsize=9)
    names = [s for s in SUBTASKS if s in usage]
    bottom = np.zeros(len(names))
    for origin in range(len(next(iter(usage.values()), []))):
        share = np.array([usage[s][origin] for s in names])
        b.bar(range(len(names)), share, bottom=bottom, label="base plays" if origin == 0 else f"step {origin} plays")
        bottom += share
    b.set_xticks(range(len(names)), names, fontsize=8), b.set_ylabel("share of acting steps")
    b.set_title("plays acted with, after the last step", fontsize=9)
    if names:
        b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    run_recipe(ExtendPlanConfig, PRESETS, main, __doc__, lambda out: f"\nContinual play learning on {TASK}, run "
               f"folder {out['run_dir']}\n\n{out['table']}\n\n{wall_time(out['total_timings'], {})}")
