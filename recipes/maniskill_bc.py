"""Playbook+BC on ManiSkill3 (Appendix K): train a playbook on demonstrations, convert them into state-play
data, train play BC per task and evaluate in ManiSkill on the CPU.

    python recipes/maniskill_bc.py                      # shipped PushCube-v1 + LiftPegUpright-v1 data
    python recipes/maniskill_bc.py --preset paper       # Table 18 settings (3e5 steps; long)
    python recipes/maniskill_bc.py --preset wide        # the older tables' sizes: primitives 64 wide, 32 IB negatives
    python recipes/maniskill_bc.py --playbook.steps 2000 --eval.episodes 20 --logger.backend wandb
    python recipes/maniskill_bc.py --data.files my_task.h5 --run-dir runs/mine   # your own demonstrations

Everything lands in the run folder (see ``torchrl_playbook.pipeline.run``); started again with the same
``--run-dir`` it resumes every stage, and refuses a changed config unless ``--force``.
"""
from __future__ import annotations

import time

from torchrl_playbook.config import PLAYBOOK_BC_PRESETS, PlaybookBCConfig
from torchrl_playbook.evaluation import evaluate_task, results_table
from torchrl_playbook.io import write_text
from torchrl_playbook.pipeline import (
    convert, load_data, open_run, playbook_bc_policy, remove_stale_outputs, save_playbook_bc, train_play_bc,
    train_playbook,
)
from torchrl_playbook.pipeline.run import run_recipe, wall_time


def main(cfg: PlaybookBCConfig) -> dict:
    start = time.time()
    run = open_run(cfg, "playbook_bc", cfg.seed, cfg.run, cfg.logger, on_force=remove_stale_outputs)
    with run.stage("load"):
        demos = load_data(cfg.data, run, cfg.playbook.horizon)
    run.record_config()
    with run.stage("playbook"):
        playbook = train_playbook(cfg.playbook, demos, run)
    with run.stage("convert"):
        state_play = convert(playbook, demos, run, cfg.play_bc.window_stride)
    with run.stage("play_bc"):
        selectors = train_play_bc(cfg.play_bc, state_play, playbook, run)
    save_playbook_bc(run.dir / "checkpoints" / "playbook_bc.pt", cfg, playbook, selectors, demos.tasks)

    rows = []
    with run.stage("eval"):
        for task_id, task in enumerate(demos.tasks):
            def policy(env, bc=selectors[task], task_id=task_id):
                return playbook_bc_policy(playbook, bc, task_id, env.action_spec)

            cached = (run.dir / "eval" / f"{task}.json").exists()
            rows.append(evaluate_task(policy, task, demos.obs_dim, cfg.eval, run.dir / "eval", run.progress,
                                      demos=demos))
            if not cached:  # logged once, when evaluated
                run.log(f"eval/{task}/success_once", rows[-1]["success_once"])
                run.log(f"eval/{task}/success_at_end", rows[-1]["success_at_end"])
    table = results_table(rows)
    write_text(table + "\n", run.dir / "results.md")
    run.write_timings(time.time() - start)
    return dict(rows=rows, table=table, timings=run.timings, total_timings=run.total_timings, run_dir=str(run.dir))


def _describe(out: dict) -> str:
    parts = dict(playbook_s="playbook", play_bc_s="play BC", eval_s="evaluation")
    return f"\nPlaybook+BC, run folder {out['run_dir']}\n\n{out['table']}\n\n{wall_time(out['total_timings'], parts)}"


if __name__ == "__main__":
    run_recipe(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, main, __doc__, _describe)
