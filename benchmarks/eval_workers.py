"""Wall time of a sub-task chain evaluation in one process against several (``--scenarios.workers``), from a
trained ``recipes/maniskill_plan.py`` folder: the same scenarios, the same trained models, only the number of
processes changed; also whether every outcome and play is the same.

    python benchmarks/eval_workers.py --run-dir results/play_table/runs/seed0_pb30k_tiedextra --scenarios 8
    python benchmarks/eval_workers.py --run-dir RUN --selector mcts --workers 1 2 4 --scenarios 16

Each row is one ``maniskill_plan`` run in a scratch folder holding copies of the folder's checkpoints (they resume
as trained: nothing trains) and its recorded config, with ``--selectors`` the one timed, the first ``--scenarios``
3-chains and ``--threads`` torch threads per process. Prints a table of the evaluation stage's wall time, and
whether the outcomes equal the first row's and those the folder recorded (``eval/{selector}_k{chain}.json``; the
latter only where the folder evaluated at ``--threads``, with the current code and its per-scenario seeding). In
the one-process rows it also times the policy's calls inside each episode (the selector's planning and the
composite's action) against the episode's whole wall time: planning's share of an episode.
"""
from __future__ import annotations

import dataclasses
import logging
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from torchrl_playbook.checks import FieldError, positive, run_checks
from torchrl_playbook.config import PlanConfig, RunConfig, cli, replace
from torchrl_playbook.io import read_json


@dataclass
class WorkersConfig:
    """What to time."""

    run_dir: str = "results/play_table/runs/seed0"
    """a maniskill_plan run folder whose playbook, Psi and the selector's other models are trained"""
    selector: str = "beam"
    """the selector evaluated (one of maniskill_plan's ``--selectors``)"""
    chain: int = 3
    """chain length k"""
    scenarios: int = 8
    """the first this many scenarios"""
    workers: tuple[int, ...] = (1, 2)
    """process counts timed, in turn"""
    threads: int = 1
    """torch threads of each process"""
    scratch: Optional[str] = None
    """where the runs' folders go (default: a temporary folder, removed after)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "scenarios", "threads")
        if not 1 <= self.chain <= 4:
            raise FieldError(self, "chain", f"must be in 1..4, got {self.chain}")
        if not self.workers or min(self.workers) < 1:
            raise FieldError(self, "workers", f"each must be >= 1, got {self.workers}")


@contextmanager
def timed_episodes(totals: dict):
    """Within it, every in-process scenario episode adds its wall seconds to ``totals["episode_s"]`` and those of
    its policy calls to ``totals["policy_s"]`` (spawned evaluation workers run the untimed episode)."""
    from torchrl_playbook.planning import scenarios

    original = scenarios.run_scenario

    def run(policy, env, scenario, budget_per_subtask):
        def timed(td):
            t = time.perf_counter()
            out = policy(td)
            totals["policy_s"] += time.perf_counter() - t
            return out

        t = time.perf_counter()
        out = original(timed, env, scenario, budget_per_subtask)
        totals["episode_s"] += time.perf_counter() - t
        return out

    scenarios.run_scenario = run
    try:
        yield totals
    finally:
        scenarios.run_scenario = original


def main(argv=None) -> None:
    cfg = cli(WorkersConfig, argv=argv, description=__doc__)
    for name in ("config.json", "checkpoints/playbook.pt"):
        if not (Path(cfg.run_dir) / name).exists():
            raise SystemExit(f"--run-dir {cfg.run_dir}: no {name} (not a trained maniskill_plan run folder)")
    logging.basicConfig(level=logging.WARNING)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    from maniskill_plan import main as plan_main

    recorded = read_json(Path(cfg.run_dir) / "config.json")
    scratch = Path(cfg.scratch or tempfile.mkdtemp(prefix="eval_workers_"))
    rows, outcomes = [], []
    try:
        for workers in cfg.workers:
            folder = scratch / f"workers{workers}"
            shutil.rmtree(folder, ignore_errors=True)
            shutil.copytree(Path(cfg.run_dir) / "checkpoints", folder / "checkpoints")
            plan = replace(PlanConfig(), {k: v for k, v in recorded.items() if k not in ("run", "logger")})
            plan = replace(plan, dict(selectors=(cfg.selector,), scenarios=dict(
                chains=(cfg.chain,), scenarios=cfg.scenarios, workers=workers, cache_dir=str(scratch / "scenarios"))))
            plan = dataclasses.replace(plan, run=RunConfig(run_dir=str(folder), threads=cfg.threads, progress=False))
            with timed_episodes(dict(policy_s=0.0, episode_s=0.0)) as totals:
                out = plan_main(plan)
            outcomes.append(out["summaries"][cfg.selector, cfg.chain]["results"])
            share = totals["policy_s"] / totals["episode_s"] if workers == 1 and totals["episode_s"] else None
            rows.append((workers, out["timings"]["eval_s"], share))
    finally:
        if cfg.scratch is None:
            shutil.rmtree(scratch, ignore_errors=True)
    saved = Path(cfg.run_dir) / "eval" / f"{cfg.selector}_k{cfg.chain}.json"
    recorded = Path(cfg.run_dir) / "config.json"
    threads = read_json(recorded).get("run", {}).get("threads") if recorded.exists() else None
    # the folder's outcomes are comparable only where it evaluated at --threads (sums regroup with the threads)
    recorded_results = read_json(saved)["results"][: cfg.scenarios] if saved.exists() and threads == cfg.threads \
        else None

    def same(results):
        return "—" if recorded_results is None else ("yes" if results == recorded_results else "NO")

    base = rows[0][1]
    print(f"{cfg.selector}, {cfg.scenarios} {cfg.chain}-chains of {cfg.run_dir}, {cfg.threads} thread(s) per process\n")
    print("| processes | evaluation s | s per scenario | x the first row's speed | policy's share of an episode | "
          "outcomes as the first row's | as the folder's own evaluation |")
    print("|---|---|---|---|---|---|---|")
    for (workers, seconds, share), results in zip(rows, outcomes):
        print(f"| {workers} | {seconds:.0f} | {seconds / cfg.scenarios:.1f} | {base / seconds:.2f} | "
              f"{'—' if share is None else f'{share:.1%}'} | {'yes' if results == outcomes[0] else 'NO'} | "
              f"{same(results)} |")


if __name__ == "__main__":
    main()
