"""The stages recipes and benchmarks compose, each with one home: the run folder (:mod:`.run`), Playbook+BC
(:mod:`.playbook_bc`) and the offline baselines (:mod:`.baselines`). Evaluation is
:func:`torchrl_playbook.evaluation.evaluate_task`."""
from torchrl_playbook.pipeline.baselines import baseline_policy, train_baseline
from torchrl_playbook.pipeline.playbook_bc import (
    build_playbook, convert, load_data, load_playbook_bc, playbook_bc_policy, remove_stale_outputs, save_playbook_bc,
    train_play_bc, train_playbook,
)
from torchrl_playbook.pipeline.plan import (
    BaselinePolicy, GoalValue, SelectorPolicy, TTIQLPolicy, load_plan_folder, selector_policy, train_delta,
    train_gc_baseline, train_gcbc, train_psi, train_trajectory_model, tt_iql_policy,
)
from torchrl_playbook.pipeline.run import Run, make_logger, open_run

__all__ = [
    "BaselinePolicy", "GoalValue", "Run", "SelectorPolicy", "TTIQLPolicy", "baseline_policy", "build_playbook",
    "convert", "load_data", "load_plan_folder", "load_playbook_bc", "make_logger", "open_run", "playbook_bc_policy",
    "remove_stale_outputs", "save_playbook_bc", "selector_policy", "train_baseline", "train_delta",
    "train_gc_baseline", "train_gcbc", "train_play_bc", "train_playbook", "train_psi", "train_trajectory_model",
    "tt_iql_policy",
]
