"""Goal-conditioned play selection on PlayTable-v1 (sec. 5.1, 6.2): train a playbook on play data, convert it,
train Psi (TorchRL's DiscreteIQLLoss over plays), Playbook+GCBC and (for the planners, beam search and MCTS) Delta,
and evaluate the selectors on sub-task chains.

    python recipes/maniskill_plan.py                        # shipped datasets/PlayTable-v1.h5, chains of 2 and 3
    python recipes/maniskill_plan.py --preset smoke         # a minute, end to end
    python recipes/maniskill_plan.py --selectors psi_greedy --scenarios.chains 1 2 3 --scenarios.scenarios 200
    python recipes/maniskill_plan.py --selectors psi_greedy gcbc beam mcts   # and the planners with Delta
    python recipes/maniskill_plan.py --selectors psi_policy beam --beam.value v   # IQL's own policy; V as value
    python recipes/maniskill_plan.py --selectors psi_bcq --psi.conservative 0.01  # Q among supported plays; CQL term
    python recipes/maniskill_plan.py --selectors beam --delta.tie-head --delta.extra-files more_play.h5  # Delta on more

Everything lands in the run folder (``torchrl_playbook.pipeline.run``): started again with the same ``--run-dir``
it resumes every stage and refuses a changed config unless ``--force``. Scenarios are described in
``torchrl_playbook.planning.scenarios``; ``results.md`` holds the Table-2 layout of this seed.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from torchrl_playbook.config import PLAN_PRESETS, PlanConfig
from torchrl_playbook.io import write_text
from torchrl_playbook.pipeline import (
    SelectorPolicy, convert, load_data, open_run, train_gcbc, train_playbook, train_psi,
)
from torchrl_playbook.pipeline.plan import remove_stale_plan_outputs, train_delta
from torchrl_playbook.pipeline.run import run_recipe, wall_time
from torchrl_playbook.planning.beam import BeamSearchPlanner
from torchrl_playbook.planning.mcts import MCTSPlanner, PlanningSet
from torchrl_playbook.planning import (
    PsiBCQ, PsiGreedy, PsiPolicy, SampledPlay, chain_table, evaluate_scenarios, make_scenarios,
)
from torchrl_playbook.planning.scenarios import evaluation_seed

logger = logging.getLogger("maniskill_plan")


def main(cfg: PlanConfig) -> dict:
    start = time.time()
    run = open_run(cfg, "plan", cfg.seed, cfg.run, cfg.logger, on_force=remove_stale_plan_outputs)
    planners = {"beam", "mcts"} & set(cfg.selectors)
    with run.stage("load"):
        demos = load_data(cfg.data, run, cfg.playbook.horizon)
        delta_demos = None
        if planners and cfg.delta.extra_files:  # read now: a bad file fails before any training
            files = tuple(cfg.data.files) + tuple(cfg.delta.extra_files)  # lists when the config came from JSON
            delta_demos = load_data(dataclasses.replace(cfg.data, files=files), run, cfg.playbook.horizon,
                                    buffer="delta_demos")
            if delta_demos.tasks != demos.tasks or delta_demos.obs_dim != demos.obs_dim:
                raise ValueError(f"--delta.extra-files {list(cfg.delta.extra_files)}: tasks {delta_demos.tasks} "
                                 f"with {delta_demos.obs_dim}-D states together, --data.files' alone "
                                 f"{demos.tasks} with {demos.obs_dim}-D")
        elif cfg.delta.extra_files:
            logger.warning("--delta.extra-files unused: no planner (beam, mcts) among the selectors")
    run.record_config()
    with run.stage("playbook"):
        playbook = train_playbook(cfg.playbook, demos, run)
    with run.stage("convert"):
        state_play = convert(playbook, demos, run)
    selectors = {}
    if {"psi_greedy", "psi_policy", "psi_bcq", "beam", "mcts"} & set(cfg.selectors):
        with run.stage("psi"):
            psi = train_psi(cfg.psi, state_play, playbook, run)
        greedy = PsiGreedy(psi)
        if "psi_greedy" in cfg.selectors:
            selectors["psi_greedy"] = greedy
        if "psi_policy" in cfg.selectors:
            selectors["psi_policy"] = PsiPolicy(psi)
        if "psi_bcq" in cfg.selectors:
            selectors["psi_bcq"] = PsiBCQ(psi, cfg.bcq_threshold)
    guided = ("beam" in planners and cfg.beam.proposal == "policy") or ("mcts" in planners and cfg.mcts.prior == "policy")
    gcbc = None
    if {"gcbc", "gcbc_sample"} & set(cfg.selectors) or guided:
        with run.stage("gcbc"):
            gcbc = train_gcbc(cfg.gcbc, state_play, playbook, run)
        if "gcbc" in cfg.selectors:
            selectors["gcbc"] = gcbc
        if "gcbc_sample" in cfg.selectors:
            selectors["gcbc_sample"] = SampledPlay(gcbc)
    if planners:
        with run.stage("delta"):
            delta_data = state_play if delta_demos is None else convert(playbook, delta_demos, run,
                                                                        name="delta_state_play")
            delta = train_delta(cfg.delta, delta_data, run, playbook)
        policy = None if gcbc is None else gcbc.goal_logits
        if "beam" in cfg.selectors:
            selectors["beam"] = BeamSearchPlanner(delta, greedy.q_values, cfg.beam, policy=policy,
                                                  state_value=psi.distance_value)
        if "mcts" in cfg.selectors:
            selectors["mcts"] = MCTSPlanner([PlanningSet(delta, greedy.q_values, policy=policy,
                                                         state_value=psi.distance_value)], cfg.mcts)
    cache = Path(cfg.scenarios.cache_dir or run.dir / "scenarios")
    with run.stage("scenarios"):
        sets = {k: make_scenarios(k, cfg.scenarios.scenarios, path=cache / f"k{k}_n{cfg.scenarios.scenarios}.pt",
                                  progress=run.progress) for k in cfg.scenarios.chains}
    summaries = {}
    with run.stage("eval"):
        for name, selector in selectors.items():
            for k, scenarios in sets.items():
                out = run.dir / "eval" / f"{name}_k{k}.json"
                cached = out.exists()
                summaries[name, k] = evaluate_scenarios(
                    SelectorPolicy(playbook, selector, cfg.replan_every), scenarios, cfg.scenarios.budget_per_subtask,
                    out=out, obs_pad_to=demos.obs_dim, progress=run.progress, name=name,
                    seed=evaluation_seed(cfg.seed, name, k), workers=cfg.scenarios.workers, threads=cfg.run.threads)
                if not cached:
                    run.log(f"eval/{name}/k{k}/avg_length", summaries[name, k]["avg_length"])
    table = "\n\n".join(chain_table({name: [summaries[name, k]] for name in selectors}, k) for k in sets)
    write_text(table + "\n", run.dir / "results.md")
    run.write_timings(time.time() - start)
    return dict(summaries=summaries, table=table, timings=run.timings, total_timings=run.total_timings, run_dir=str(run.dir))


def _describe(out: dict) -> str:
    return (f"\nPlaybook goal-conditioned selection, run folder {out['run_dir']}\n\n{out['table']}\n\n"
            + wall_time(out["total_timings"]))


if __name__ == "__main__":
    run_recipe(PlanConfig, PLAN_PRESETS, main, __doc__, _describe)
