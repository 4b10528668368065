"""The diagnostics and report scripts of benchmarks/: multi-modality of a demonstration file, plays against strategies,
Table 3 over continual-learning runs."""
import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from torchrl_playbook.data.trajectories import write_episode

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import multimodality  # noqa: E402
import plays_vs_strategies  # noqa: E402
import state_outliers  # noqa: E402


def _fork_file(path, n=40, T=12, seed=0, outlier=0.0):
    """Two strategies from the same start states: 'up' moves +x, 'down' moves -x, so states split after step 0.
    ``outlier``: episode 0's last next state holds it in dimension 2, zero in every other state."""
    rng = np.random.default_rng(seed)
    meta = []
    with h5py.File(path, "w") as h5:
        for i in range(n):
            strategy = "up" if i % 2 else "down"
            sign = 1.0 if strategy == "up" else -1.0
            obs = np.zeros((T + 1, 3), np.float32)
            actions = np.zeros((T, 7), np.float32)
            actions[:, 0] = sign
            actions[:, 1:3] = rng.normal(scale=0.01, size=(T, 2))
            obs[1:, 0] = np.cumsum(actions[:, 0])
            obs[T, 2] = outlier if i == 0 else 0.0
            z = np.zeros(T, bool)
            write_episode(h5, i, dict(obs=obs, actions=actions, rewards=np.zeros(T, np.float32), terminated=z,
                                      truncated=np.eye(1, T, T - 1, dtype=bool)[0], success=z))
            meta.append(dict(episode_id=i, strategy=strategy))
    path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": "PushCube-v1"}, "episodes": meta}))
    return path


def test_multimodality_finds_the_fork(tmp_path):
    rows = {r["steps"]: r for r in multimodality.analyse(str(_fork_file(tmp_path / "f.h5")), 200, 5, 0)}
    # step 0: identical start states, opposite actions
    assert rows["0"]["mixed"] > 0.3 and rows["0"]["gap"] > 10 and rows["0"]["avg_err"] > 5
    # afterwards the state names the strategy
    assert rows["3-7"]["mixed"] == 0.0 and rows["3-7"]["avg_err"] == pytest.approx(1.0)


def test_state_outliers_measures_states_and_next_states_by_the_files_statistics(tmp_path, capsys):
    import torch

    obs, nxt = torch.zeros(4, 2), torch.zeros(4, 2)
    obs[1, 0], nxt[3, 1] = 12.0, -30.0
    fig = state_outliers.outlier_figures(obs, nxt, torch.zeros(2), torch.tensor([1.0, 2.0]), clip=10.0)
    assert fig["dim_max"].tolist() == [12.0, 15.0] and fig["beyond"] == 0.5  # transitions 1 and 3
    # a next state far out where every state is constant: the loader's scale 1 there, so |z| is the value itself
    path = _fork_file(tmp_path / "f.h5", outlier=1000.0)
    state_outliers.main([str(path)])
    out = capsys.readouterr().out
    assert "480 transitions, max |z| 1000.0" in out and "beyond 10: 0.21% of transitions" in out, out
    assert "furthest: dim 2: 1000.0 (scale 1.0e+00)" in out, out
    with pytest.raises(SystemExit, match="nothing.h5: no such file"):
        state_outliers.main([str(tmp_path / "nothing.h5")])


def test_multimodality_needs_strategies(tmp_path):
    path = _fork_file(tmp_path / "f.h5")
    path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": "PushCube-v1"}, "episodes": []}))
    with pytest.raises(SystemExit, match="no 'strategy'"):
        multimodality.analyse(str(path), 10, 3, 0)


def test_nmi():
    x = np.array([0, 0, 1, 1, 2, 2])
    assert plays_vs_strategies.nmi(x, np.array(list("aabbcc"))) == pytest.approx(1.0)
    assert plays_vs_strategies.nmi(np.array([0, 1, 0, 1]), np.array(list("aabb"))) == pytest.approx(0.0)
    assert 0 < plays_vs_strategies.nmi(np.array([0, 0, 0, 1]), np.array(list("aabb"))) < 1


def test_continual_table_averages_each_step_over_runs(tmp_path):
    """benchmarks/continual_table.py: Table 3 from run folders, mean ± std per (step, task), "—" before a task
    is learned, fine-tuning's step rows, the joint reference."""
    from continual_table import Table3Config, report

    tasks = ["A-v1", "B-v1"]

    def run(name, per_step, joint=False):
        d = tmp_path / name
        (d / "eval").mkdir(parents=True)
        (d / "config.json").write_text(json.dumps(dict(tasks=tasks)))
        for step, cells in per_step.items():
            where = d / "eval" if joint else d / "eval" / f"step{step}"
            where.mkdir(exist_ok=True)
            for t, v in cells.items():
                (where / f"{t}.json").write_text(json.dumps(dict(success_once=v)))
        return str(d)

    ext = [run("e0", {0: {"A-v1": 0.8}, 1: {"A-v1": 0.8, "B-v1": 0.5}}),
           run("e1", {0: {"A-v1": 0.6}, 1: {"A-v1": 0.6, "B-v1": 0.7}})]
    ft = [run("f0", {0: {"A-v1": 0.8}, 1: {"A-v1": 0.1, "B-v1": 0.9}})]
    joint = [run("j0", {0: {"A-v1": 0.4, "B-v1": 0.3}}, joint=True)]
    table = report(Table3Config(extension=tuple(ext), finetune=tuple(ft), joint=tuple(joint),
                                out=str(tmp_path / "t3")))
    rows = table.splitlines()
    assert rows[2] == "| init | 0.70 ± 0.10 | — |"
    assert rows[3] == "| step 1 (+B-v1), extended | 0.70 ± 0.10 | 0.60 ± 0.10 |"
    assert rows[4] == "| step 1 (+B-v1), fine-tuned | 0.10 | 0.90 |"
    assert rows[5] == "| joint (all at once) | 0.40 | 0.30 |"
    assert (tmp_path / "t3.md").read_text().startswith(rows[0])
    # a run that has not reached step 1: that row's cells say how many runs they average
    ext.append(run("e2", {0: {"A-v1": 0.7}}))
    rows = report(Table3Config(extension=tuple(ext), out=str(tmp_path / "t3"))).splitlines()
    assert rows[2] == "| init | 0.70 ± 0.08 | — |" and rows[3].endswith("| 0.70 ± 0.10 (n=2) | 0.60 ± 0.10 (n=2) |")


def test_continual_table_on_the_play_table_reads_subtasks_and_the_joint_reference(tmp_path):
    """benchmarks/continual_table.py --play-table: success per goal sub-task of the 1-chains, the 2-chains' average
    length, mean ± std over runs, italics before a sub-task is in any step's data, the joint MCTS reference."""
    from continual_table import Table3Config, report

    def summary(done, k=1):
        results = [dict(subtasks=[s], done={s: d}) for s, d in done]
        return dict(results=results, avg_length=sum(d for _, d in done) / len(done))

    runs = []
    for seed, push in ((0, True), (1, False)):
        d = tmp_path / f"pt{seed}"
        (d / "eval").mkdir(parents=True)
        (d / "config.json").write_text(json.dumps(dict(steps=["push_a,pull_b", "push_a,press_button"])))
        for name, step in (("mcts", 0), ("mcts", 1), ("mcts_newest", 1)):
            (d / "eval" / f"step{step}_{name}_k1.json").write_text(json.dumps(
                summary([("push_a", push), ("press_button", step == 1)])))
            (d / "eval" / f"step{step}_{name}_k2.json").write_text(json.dumps(dict(results=[], avg_length=0.5 + step)))
        runs.append(str(d))
    joint = tmp_path / "joint"
    (joint / "eval").mkdir(parents=True)
    (joint / "eval" / "mcts_k1.json").write_text(json.dumps(summary([("push_a", True), ("press_button", False)])))
    table = report(Table3Config(play_table=tuple(runs), joint=(str(joint),), out=str(tmp_path / "pt")))
    rows = table.splitlines()
    assert rows[0] == "| after | planning sets | push_a | pull_b | stack_c | press_button | k = 2 avg length |"
    assert rows[2] == "| init | all so far | 0.50 ± 0.50 | — | *—* | *0.00 ± 0.00* | 0.50 ± 0.00 |"
    assert rows[3] == "| step 1 (+press_button) | all so far | 0.50 ± 0.50 | — | *—* | 1.00 ± 0.00 | 1.50 ± 0.00 |"
    assert rows[4].startswith("| step 1 (+press_button) | the newest alone |")
    assert rows[5] == "| joint (all data at once) | one | 1.00 | — | — | 0.00 | — |"
    # another search's evaluations in the same folders are read only when asked for, each under its planner
    for d in runs:
        for name, step in (("mcts_norm", 0), ("mcts_lastpsi_norm", 1), ("mcts_newest_norm", 1), ("mcts_lastpsi", 1)):
            (Path(d) / "eval" / f"step{step}_{name}_k1.json").write_text(json.dumps(summary([("push_a", True)])))
    (joint / "eval" / "mcts_norm_k1.json").write_text(json.dumps(summary([("push_a", False)])))
    assert report(Table3Config(play_table=tuple(runs), joint=(str(joint),), out=str(tmp_path / "pt"))) == table
    rows = report(Table3Config(play_table=tuple(runs), joint=(str(joint),), out=str(tmp_path / "pt"),
                               critic="last", normalize=True)).splitlines()
    assert [r.split(" | ")[:3] for r in rows[2:6]] == [
        ["| init", "all so far", "1.00 ± 0.00"], ["| step 1 (+press_button)", "all so far", "1.00 ± 0.00"],
        ["| step 1 (+press_button)", "the newest alone", "1.00 ± 0.00"], ["| joint (all data at once)", "one", "0.00"]]


def test_play_table_folder_report_holds_every_finished_cell(tmp_path):
    """benchmarks/play_table.py: after a call that trains one method on one seed, the folder's Table 2 holds
    every method and seed finished there, not only that call's (a GC-CQL seed does not replace the table)."""
    from play_table import Table2Config, folder_report

    from torchrl_playbook.config import PlanConfig, ScenarioConfig

    def cell(run, method, k, length, scenarios=4):
        d = tmp_path / "runs" / run / "eval"
        d.mkdir(parents=True, exist_ok=True)
        rows = {f"at_least_{i}": length / k for i in range(1, k + 1)}
        (d / f"{method}_k{k}.json").write_text(json.dumps(dict(rows, avg_length=length, scenarios=scenarios,
                                                               results=[])))

    for seed, length in ((0, 1.0), (1, 0.5)):
        cell(f"seed{seed}", "psi_greedy", 3, length)
    cell("seed0_gc_cql", "gc_cql", 3, 0.2)
    cell("seed3_gc_cql", "gc_cql", 3, 0.4)  # a seed outside the default three
    cell("seed0_tt_iql", "tt_iql", 3, 0.9, scenarios=2)  # on fewer scenarios: another condition, not this table
    # the call that just finished evaluated 2 scenarios: the folder's table is still the full condition's
    cfg = Table2Config(out=str(tmp_path), seeds=(0,), methods=("tt_iql",),
                       plan=PlanConfig(scenarios=ScenarioConfig(chains=(3,), scenarios=2)))
    rows = folder_report(cfg).splitlines()
    assert rows[0] == "| k = 3 | Playbook (Psi-greedy) | GC-CQL |"
    assert rows[-3] == "| average length | 0.750 ± 0.250 | 0.300 ± 0.100 |"
    assert (tmp_path / "table2.md").read_text().startswith(rows[0])
    # a folder with fewer cells (a checkout without GC-CQL's run folders, or fewer seeds) keeps the fuller table
    full = (tmp_path / "table2.md").read_text()
    for run in ("seed0_gc_cql", "seed3_gc_cql"):
        (tmp_path / "runs" / run / "eval" / "gc_cql_k3.json").unlink()
    folder_report(cfg)
    assert (tmp_path / "table2.md").read_text() == full
    assert (tmp_path / "table2.partial.md").read_text().startswith("| k = 3 | Playbook (Psi-greedy) |\n")
    (tmp_path / "runs" / "seed1" / "eval" / "psi_greedy_k3.json").unlink()
    for ext in ("md", "json"):
        (tmp_path / f"table2.{ext}").write_text((tmp_path / f"table2.partial.{ext}").read_text())
    assert json.loads((tmp_path / "table2.json").read_text()) == {"3": {"Playbook (Psi-greedy)": 2}}
    folder_report(cfg)  # the same columns, one seed fewer: kept too
    assert "2 training seed(s)" in (tmp_path / "table2.md").read_text()
    # what a table holds is read from its .json record; a table written before the records, from its markdown
    from play_table import _table_contents, covers
    old = _table_contents("| k = 3 | A | B |\n\n100 scenarios per seed, 3 training seed(s)")
    assert old == {3: {"A": 3, "B": 3}}
    assert covers(_table_contents("| k = 3 | A | B |\n\n100 scenarios per seed, training seeds: A 4, B 3"), old)
    assert not covers({3: {"A": 4, "B": 2}}, old)
    (tmp_path / "table2.json").unlink()
    (tmp_path / "runs" / "seed0" / "eval" / "psi_greedy_k3.json").unlink()
    cell("seed0", "psi_greedy", 2, 1.0)
    folder_report(Table2Config(out=str(tmp_path), seeds=(0,), methods=("tt_iql",),
                               plan=PlanConfig(scenarios=ScenarioConfig(chains=(2,), scenarios=2))))
    assert "2 training seed(s)" in (tmp_path / "table2.md").read_text()  # k = 3 kept: the markdown's column


def test_play_table_force_keeps_a_cell_where_only_its_evaluations_or_the_playbook_columns_change(tmp_path):
    """benchmarks/play_table.py --plan.force on a raw-action cell: more chain lengths or scenarios, or a Playbook
    column's setting, remove nothing; TT+IQL's planner its evaluations; its transformer its checkpoint too; the
    baseline's settings every checkpoint."""
    from play_table import remove_stale_cell_outputs

    def folder():
        d = tmp_path / "cell"
        for f in ("checkpoints/gc_iql.pt", "checkpoints/tt.pt", "eval/tt_iql_k3.json"):
            (d / f).parent.mkdir(parents=True, exist_ok=True)
            (d / f).write_text("x")
        return d

    def left(changed):
        d = folder()
        remove_stale_cell_outputs(d, changed, {}, {})
        return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())

    everything = ["checkpoints/gc_iql.pt", "checkpoints/tt.pt", "eval/tt_iql_k3.json"]
    assert left(["plan.scenarios.chains", "plan.scenarios.scenarios", "plan.psi.steps", "plan.selectors"]) == everything
    assert left(["tt.plan.width"]) == everything[:2]
    assert left(["plan.scenarios.budget_per_subtask"]) == everything[:2]
    assert left(["tt.model.layers", "plan.scenarios.chains"]) == everything[:1]
    assert left(["baseline.steps"]) == []
    assert left(["plan.seed"]) == []


def test_play_table_passes_force_and_threads_to_the_playbook_columns_run(tmp_path):
    """benchmarks/play_table.py rebuilds each seed's run config (its folder, threads): ``--plan.force`` survives."""
    import dataclasses

    from play_table import Table2Config, run_seed

    from torchrl_playbook.config import PlanConfig, RunConfig

    for force in (False, True):
        seen = []
        cfg = Table2Config(out=str(tmp_path), seeds=(0,), methods=("psi_greedy",), threads=1,
                           plan=dataclasses.replace(PlanConfig(), run=RunConfig(force=force)))
        run_seed(cfg, 3, seen.append)
        assert [(p.run.force, p.run.threads, p.seed, p.run.run_dir) for p in seen] == [
            (force, 1, 3, str(tmp_path / "runs" / "seed3"))]


def test_eval_workers_times_the_policy_inside_each_real_episode():
    """benchmarks/eval_workers.py's share of an episode spent in the policy: a policy that sleeps 20 ms per call on
    a real PlayTable-v1 scenario (4 steps) accounts for at least 80 ms of an episode that lasts longer still; the
    evaluation's own function is back in place afterwards."""
    import time

    import torch
    from eval_workers import timed_episodes
    from tensordict.nn import TensorDictModuleBase

    from torchrl_playbook.planning import evaluate_scenarios, make_scenarios, scenarios

    class Slow(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["action"]

        def forward(self, td):
            time.sleep(0.02)
            td["action"] = torch.zeros(1, 7)
            return td

    original = scenarios.run_scenario
    with timed_episodes(dict(policy_s=0.0, episode_s=0.0)) as totals:
        summary = evaluate_scenarios(lambda env: Slow(), make_scenarios(1, 1, progress=False), budget_per_subtask=4,
                                     progress=False)
    assert summary["results"][0]["steps"] == 4
    assert 0.08 <= totals["policy_s"] < totals["episode_s"]
    assert scenarios.run_scenario is original


def test_play_assignment_measures_each_play_on_the_primitives_it_could_weigh():
    """``own_support``: base plays on the first M primitives, a later unisolated block on the primitives up to its
    own, an isolated block on its own primitives only."""
    import torch

    import play_assignment
    from torchrl_playbook.modules.plays import PlaySet

    ps = PlaySet(3, 4)
    ps.grow(2, 2)                 # plays 3-4 over 6 primitives
    ps.grow(1, 3, isolated=True)  # play 5 over primitives 6-8 only
    own = play_assignment.own_support(ps)
    expected = torch.zeros(6, 9)
    expected[:3, :4] = 1
    expected[3:5, :6] = 1
    expected[5, 6:] = 1
    assert torch.equal(own, expected)


def test_play_runs_counts_repeats_and_the_longest_run_per_episode(tmp_path, capsys):
    """benchmarks/play_runs.py: choices every ``every`` steps; a repeat is a choice equal to the one before."""
    import play_runs

    assert play_runs.runs([1, 1, 2, 2, 2, 2, 1, 1], every=2) == ([False, True, False], 2)
    assert play_runs.runs([3] * 6, every=2) == ([True, True], 3)
    f = tmp_path / "gcbc_k2.json"
    f.write_text(json.dumps({"results": [{"plays": [0, 0, 0, 0, 1, 1]}, {"plays": [0, 0, 1, 1, 2, 2]}]}))
    play_runs.main(["--evals", str(f), "--every", "2", "--long", "3"])
    out = capsys.readouterr().out
    assert "2 episodes" in out and "again in 0.250 of choices" in out and "median 2" in out
    assert "runs of >= 3: 0.00" in out


def test_play_table_refuses_a_sparse_reward_for_its_goal_conditioned_baselines():
    """The goal-conditioned baselines learn from the relabelling's goal reward; ``--baseline.reward sparse`` would
    overwrite it with the task's success, so it is refused before any work (playbook-only methods are not)."""
    from play_table import Table2Config
    from torchrl_playbook.baselines import BaselineConfig
    from torchrl_playbook.checks import FieldError

    with pytest.raises(FieldError, match="BaselineConfig.reward is 'sparse'"):
        Table2Config(methods=("psi_greedy", "gc_iql"), baseline=BaselineConfig(reward="sparse"))
    Table2Config(methods=("psi_greedy",), baseline=BaselineConfig(reward="sparse"))
