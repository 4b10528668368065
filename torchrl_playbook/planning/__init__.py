"""Goal-conditioned play selection on ``PlayTable-v1``: the sub-task chain scenarios and the selectors."""
from torchrl_playbook.planning.scenarios import (
    Scenario, ScenarioSet, SetGoal, chain_metrics, chain_table, continual_chain_table, evaluate_scenarios, make_scenario,
    make_scenarios, run_scenario, scenario_env,
)
from torchrl_playbook.planning.selectors import PsiBCQ, PsiGreedy, PsiPolicy, SampledPlay

__all__ = ["PsiBCQ", "PsiGreedy", "PsiPolicy", "SampledPlay", "Scenario", "ScenarioSet", "SetGoal", "chain_metrics", "chain_table", "continual_chain_table",
           "evaluate_scenarios", "make_scenario", "make_scenarios", "run_scenario", "scenario_env"]
