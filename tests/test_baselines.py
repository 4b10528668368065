"""BC, CQL and IQL from TorchRL on our buffers; the shared evaluation; the Table-18 writer and its resume."""
import csv
import dataclasses
import json
import logging

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_playbook.baselines import BaselineConfig, make_baseline
from torchrl_playbook.checks import FieldError
from torchrl_playbook.data import load_demonstrations
from torchrl_playbook.training import OfflineTrainer, seed_everything

from torchrl_playbook.benchmarking import table18
from torchrl_playbook.io import ConfigMismatchError

from conftest import ROOT

SPEC = Bounded(-torch.ones(7), torch.ones(7), (7,))


@pytest.fixture(scope="module")
def demos(push_demos, tmp_path_factory):
    return load_demonstrations(push_demos, scratch_dir=tmp_path_factory.mktemp("rb"))


@pytest.mark.parametrize("method", ["bc", "cql", "iql"])
def test_baseline_loss_decreases(method, demos):
    seed_everything(0)
    b = make_baseline(method, BaselineConfig(hidden=64, depth=2), demos, SPEC)
    batch = demos.step_buffer(128).sample()
    loss_fn = b.loss_fn()
    keys = [k for k in loss_fn(batch.clone()).keys() if k.startswith("loss_")]
    first = {k: float(v) for k, v in loss_fn(batch.clone()).items() if k in keys}
    trainer = OfflineTrainer(method, b.loss, loss_fn, torch.optim.Adam(b.loss.parameters(), 1e-3),
                             lambda: batch.clone(), 150, hooks=(b.hook(),), progress=False)
    trainer.run()
    last = {k: float(v) for k, v in loss_fn(batch.clone()).items() if k in keys}
    main = {"bc": "loss_bc", "cql": "loss_qvalue", "iql": "loss_qvalue"}[method]
    assert last[main] < first[main]
    if method == "bc":
        assert set(keys) == {"loss_bc"}
    if method == "cql":
        assert "loss_actor_bc" not in keys and "loss_alpha_prime" in keys  # one actor loss; the Lagrange weight


def test_a_success_step_ends_the_td_targets_with_the_sparse_reward_only(demos):
    """The files' terminated is ManiSkill's success. With the dense reward (positive at every step) the TD targets
    bootstrap past it: a terminal success would be worth less than not finishing. With the sparse reward, or
    ``success_ends=True``, success ends them; a goal-relabelled batch keeps the goal's termination."""
    from torchrl_playbook.pipeline.plan import check_goal_reward

    batch = demos.step_buffer(demos.num_steps).sample()
    terminated = batch.get(("next", "terminated"))
    assert terminated.any() and torch.equal(terminated, batch.get(("next", "success")))

    def prepared(task_reward=True, **kw):
        b = make_baseline("iql", BaselineConfig(hidden=32, depth=2, **kw), demos, SPEC)
        return b, b.prepare(batch.clone(), task_reward)

    assert not prepared()[1].get(("next", "terminated")).any()
    for kw in (dict(success_ends=True), dict(reward="sparse")):
        assert torch.equal(prepared(**kw)[1].get(("next", "terminated")), terminated)
    assert torch.equal(prepared(task_reward=False)[1].get(("next", "terminated")), terminated)
    assert prepared(reward="sparse", success_ends=False)[1].get(("next", "terminated")).sum() == 0
    # the loss reads it: the same networks give another Q loss once success bootstraps
    seed_everything(0)
    b, _ = prepared()
    losses = []
    for ends in (None, True):
        b.cfg = BaselineConfig(hidden=32, depth=2, success_ends=ends)
        losses.append(float(b.loss_fn()(batch.clone())["loss_qvalue"]))
    assert losses[0] != losses[1]
    with pytest.raises(FieldError, match="success_ends does not apply"):
        check_goal_reward(BaselineConfig(success_ends=False))


@pytest.mark.parametrize("method", ["cql", "iql"])
def test_goal_conditioned_baselines_learn_the_goals_termination(tmp_path, demos, monkeypatch, method):
    """A goal-conditioned baseline's batches reach its loss with the relabelling's termination (the goal reached at
    the next state), not the task's success nor the dense reward's none."""
    from torchrl_playbook.baselines.common import Baseline
    from torchrl_playbook.pipeline import Run
    from torchrl_playbook.pipeline.plan import train_gc_baseline

    seen, prepare = [], Baseline.prepare

    def spy(self, batch, task_reward=True):
        out = prepare(self, batch, task_reward)
        seen.append((out.get(("next", "terminated")).reshape(-1), out.get("goal_steps").reshape(-1)))
        return out

    monkeypatch.setattr(Baseline, "prepare", spy)
    train_gc_baseline(method, BaselineConfig(hidden=16, depth=1, steps=3, batch_size=256), demos,
                      Run(tmp_path, progress=False), goal_p=0.5)
    terminated, eta = (torch.cat(x) for x in zip(*seen))
    assert terminated.any() and torch.equal(terminated, eta == 1)


@pytest.mark.parametrize("deterministic", [False, True])
def test_cql_backup_holds_the_entropy_term_only_when_stochastic(demos, deterministic):
    """The stochastic backup subtracts alpha log pi(a'|s') from the TD targets, so the TD loss moves with alpha;
    the deterministic one learns the reward's value alone, whatever alpha is."""
    b = make_baseline("cql", BaselineConfig(hidden=32, depth=2, cql_deterministic_backup=deterministic), demos, SPEC)
    batch = demos.step_buffer(64).sample()

    def td_loss(log_alpha):
        with torch.no_grad():
            b.loss.log_alpha.fill_(log_alpha)
        torch.manual_seed(1)
        return float(b.loss(b.prepare(batch.clone()))["loss_qvalue"])

    assert (td_loss(0.0) == td_loss(3.0)) == deterministic


def test_cql_actor_clones_behaviour_first_then_follows_q(demos):
    """TorchRL's recipe trains CQL's actor by BC for its first steps (policy_eval_start); the switch step is
    checkpointed with the loss, so a resumed run switches at the same step."""
    b = make_baseline("cql", BaselineConfig(hidden=32, depth=2, steps=10, cql_bc_fraction=0.3), demos, SPEC)
    assert b.bc_steps == 3
    batch, fn, hook = demos.step_buffer(64).sample(), b.loss_fn(), b.hook()

    def actor_losses():
        torch.manual_seed(1)
        used = float(fn(batch.clone())["loss_actor"])
        torch.manual_seed(1)
        both = b.loss(b.prepare(batch.clone()))
        return used, float(both["loss_actor_bc"]), float(both["loss_actor"])

    for step in range(b.bc_steps):
        used, bc, q = actor_losses()
        assert used == bc != q, step
        hook(step + 1, batch, None)
    used, bc, q = actor_losses()
    assert used == q != bc
    state = b.loss.state_dict()
    assert int(state["steps_done"]) == 3
    resumed = make_baseline("cql", BaselineConfig(hidden=32, depth=2, steps=10, cql_bc_fraction=0.3), demos, SPEC)
    resumed.loss.load_state_dict(state)
    assert int(resumed.loss.steps_done) == 3


def test_param_matching(demos):
    target = 200_000
    for method in ("bc", "cql", "iql"):
        b = make_baseline(method, BaselineConfig(), demos, SPEC, match_params=target)
        assert abs(b.num_params() - target) / target < 0.02  # the width is searched for the nearest count


def test_baseline_runs_in_shared_evaluation(demos):
    from torchrl_playbook.envs import ManiSkillEnv
    from torchrl_playbook.evaluation import evaluate

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    b = make_baseline("iql", BaselineConfig(hidden=32, depth=2), demos, SPEC)
    env = ManiSkillEnv("PushCube-v1", max_episode_steps=5, reconfiguration_freq=1)  # fresh scenes: no carry-over
    try:
        result = evaluate(b.actor, env, 2, seed=3, progress=False)
        again = evaluate(b.actor, env, 2, seed=3, progress=False)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(5, b.actor)
            acted = b.actor(rollout.select("observation").clone())["action"]
    finally:
        env.close()
    assert result.episodes == 2 and result.episode_seeds == [10**9 + 300_000, 10**9 + 300_001]
    assert again.returns == result.returns  # deterministic actions from the same reset seeds: the same episodes
    # the env stepped with the actor's actions, inside the spec's bounds
    torch.testing.assert_close(rollout["action"], acted, rtol=1e-5, atol=1e-6)  # one forward over 5 steps: last bits
    assert (rollout["action"].abs() <= 1).all()


def _csv(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "task", "seed", "episode", "episode_seed", "success_once", "success_at_end"])
        w.writerows(rows)


def test_table_writer_rows(tmp_path):
    rows = []
    for seed, rate in [(0, 0.5), (1, 1.0)]:
        for i in range(4):
            rows.append(["bc", "PushCube-v1", seed, i, i, int(i < 4 * rate), 0])
    rows += [["playbook_bc", "PushCube-v1", 0, i, i, 1, 1] for i in range(4)]
    _csv(tmp_path / "e.csv", rows)
    table = table18.table_from_csv(tmp_path / "e.csv", methods=("bc", "playbook_bc"), tasks=("PushCube-v1",))
    lines = table.splitlines()
    assert len(lines) == 3
    assert lines[2].startswith("| PushCube-v1 | 0.75 ± 0.25 (n=2) | 0.67 ± 0.06 | 1.00 ± 0.00 (n=1) | 0.76 ± 0.04 |")


def test_resume_skips_finished_cells(tmp_path, monkeypatch):
    cfg = table18.Table18Config(tasks=("PushCube-v1",), methods=("bc",), seeds=(0,), out=str(tmp_path))
    done = dict(task="PushCube-v1", episodes=1, success_once_per_episode=[True], success_at_end_per_episode=[True],
                episode_seeds=[0], method="bc", train_seed=0)
    table18.write_cell(table18.cell_path(tmp_path, "bc", "PushCube-v1", 0), done)
    written = json.loads(table18.cell_path(tmp_path, "bc", "PushCube-v1", 0).read_text())
    assert written == dict(done, threads=torch.get_num_threads())

    def boom(*a, **k):
        raise AssertionError("a finished cell was recomputed")

    monkeypatch.setattr(table18, "load_data", boom)
    table18.run_baseline_cell(cfg, tmp_path, "bc", "PushCube-v1", 0, match_params=1000)
    assert "1.00 ± 0.00" in table18.write_outputs(cfg, tmp_path)
    assert json.loads(table18.cell_path(tmp_path, "bc", "PushCube-v1", 0).read_text()) == written


def test_outputs_keep_the_cells_of_other_runs(tmp_path):
    """A run of one method on one task (``--methods cql --tasks LiftPegUpright-v1``) adds to the folder's table:
    cells that other runs finished keep their rows and columns, in the paper's method order."""
    def cell(method, task, outcomes):
        table18.write_cell(table18.cell_path(tmp_path, method, task, 0), dict(
            task=task, episodes=len(outcomes), success_once_per_episode=outcomes, method=method, train_seed=0,
            success_at_end_per_episode=outcomes, episode_seeds=list(range(len(outcomes)))))

    cell("bc", "PushCube-v1", [True, False])
    cell("playbook_bc", "PushCube-v1", [True, True])
    cell("cql", "LiftPegUpright-v1", [False, False, False, True])
    cfg = table18.Table18Config(tasks=("LiftPegUpright-v1",), methods=("cql",), seeds=(0,), out=str(tmp_path))
    lines = table18.write_outputs(cfg, tmp_path).splitlines()
    assert lines[0].startswith("| Task | bc (ours) | bc (paper) | cql (ours) | cql (paper) | playbook_bc (ours)")
    assert lines[2].startswith("| LiftPegUpright-v1 | – | 0.30 ± 0.12 | 0.25 ± 0.00 (n=1) |")
    assert lines[3].startswith("| PushCube-v1 | 0.50 ± 0.00 (n=1) | 0.67 ± 0.06 | – | 0.57 ± 0.13 | 1.00 ± 0.00")
    with open(tmp_path / "episodes.csv") as f:
        assert len(list(csv.DictReader(f))) == 8


def test_run_folder_refuses_another_config(tmp_path):
    """A run folder records its config once its data has loaded and refuses to resume under another one, naming
    the flags that differ (threads included: they change results); --force removes what the change makes stale
    and records the new config."""
    from torchrl_playbook.config import PlaybookBCConfig, RunConfig, replace
    from torchrl_playbook.io import config_differences
    from torchrl_playbook.pipeline import open_run, remove_stale_outputs
    from torchrl_playbook.pipeline.run import NOT_RESULTS

    run_dir = tmp_path / "run"

    def run(changes=None, force=False, progress=True, record=True):
        cfg = replace(PlaybookBCConfig(run=RunConfig(run_dir=str(run_dir), force=force, progress=progress)),
                      changes or {})
        opened = open_run(cfg, "playbook_bc", 0, cfg.run, on_force=remove_stale_outputs)
        if record:
            opened.record_config()
        return opened

    run(record=False)
    assert not (run_dir / "config.json").exists()  # nothing recorded before the data loaded
    run({"playbook": {"model": {"horizon": 5}}}, record=True)  # so another config may still start here
    run({"playbook": {"model": {"horizon": 5}}}, progress=False)  # how a run is shown is not its config
    run({"playbook": {"model": {"horizon": 5}}, "run": {"compile": True}})  # nor whether its loss is compiled
    # at any depth (a benchmark records a recipe's config under its own key), and absent from older records
    old, new = {"plan": {"run": {"threads": 1}}}, {"plan": {"run": {"threads": 1, "compile": True}}}
    assert config_differences(old, new, NOT_RESULTS) == []
    assert config_differences(old, {"plan": {"run": {"threads": 2}}}, NOT_RESULTS) == ["plan.run.threads"]
    # a field the code gained after the folder was recorded: unchanged at its default, a change otherwise
    recorded = json.loads((run_dir / "config.json").read_text())
    del recorded["playbook"]["loss"]["c1"]
    (run_dir / "config.json").write_text(json.dumps(recorded))
    run({"playbook": {"model": {"horizon": 5}}})
    with pytest.raises(ConfigMismatchError, match=r"--playbook.c1: '<absent>' -> 2.0"):
        run({"playbook": {"model": {"horizon": 5}, "loss": {"c1": 2.0}}})
    assert config_differences({"a": 1}, {"a": 1, "b": 0}, defaults={"a": 5, "b": 0}) == []
    assert config_differences({"a": 1}, {"a": 1, "b": 3}, defaults={"a": 5, "b": 0}) == ["b"]
    # compared in canonical form (a file named two ways is one file); a field one side lacks differs from any value
    canonical = lambda k, v: v.strip("./") if k == "f" else v  # noqa: E731
    assert config_differences({"f": "./x"}, {"f": "x"}, canonical=canonical) == []
    assert config_differences({"f": "./x"}, {"f": "y"}, canonical=canonical) == ["f"]
    assert config_differences({}, {"f": None}) == ["f"] and config_differences({"f": "<absent>"}, {}) == ["f"]
    with pytest.raises(ConfigMismatchError, match=r"\(--playbook.horizon: 5 -> 10\); start a new --run-dir"):
        run()
    with pytest.raises(ConfigMismatchError, match=r"--threads: None -> 1"):
        run({"playbook": {"model": {"horizon": 5}}, "run": {"threads": 1}})
    for name in ("checkpoints/playbook.pt", "checkpoints/play_bc_PushCube-v1.pt", "eval/PushCube-v1.json"):
        (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
        (run_dir / name).write_text("x")
    run({"playbook": {"model": {"horizon": 5}}, "eval": {"episodes": 7}}, force=True)  # eval only: eval goes
    assert (run_dir / "checkpoints" / "play_bc_PushCube-v1.pt").exists() and not (run_dir / "eval").exists()
    assert json.loads((run_dir / "config.json").read_text())["eval"]["episodes"] == 7
    run({"playbook": {"model": {"horizon": 5}, "steps": 20_000}, "eval": {"episodes": 7}}, force=True)
    assert (run_dir / "checkpoints" / "playbook.pt").exists()  # a longer training goes on from its checkpoint
    assert not (run_dir / "checkpoints" / "play_bc_PushCube-v1.pt").exists()
    run({"playbook": {"model": {"horizon": 6}, "steps": 20_000}, "eval": {"episodes": 7}}, force=True)
    assert not (run_dir / "checkpoints" / "playbook.pt").exists()  # another model: trained anew
    # longer, where re-seeding stops at half the steps: the cut-off moves with them, so the playbook is retrained
    half = {"model": {"horizon": 6}, "reseed_until": 0.5}
    run({"playbook": dict(half, steps=20_000), "eval": {"episodes": 7}}, force=True)
    (run_dir / "checkpoints" / "playbook.pt").write_text("x")
    run({"playbook": dict(half, steps=30_000), "eval": {"episodes": 7}}, force=True)
    assert not (run_dir / "checkpoints" / "playbook.pt").exists()


def test_run_folder_compares_data_files_as_the_files_they_name(tmp_path, monkeypatch):
    """A folder recorded with relative data paths resumes under the same files given absolute (as Ray Tune's
    trials get them), and the reverse; other files are refused, naming the flag."""
    from torchrl_playbook.config import ROOT, DataConfig, PlaybookBCConfig, RunConfig
    from torchrl_playbook.pipeline import open_run

    monkeypatch.chdir(tmp_path)  # relative paths not found here are taken from the repository root
    run_dir = tmp_path / "run"

    def run(files):
        cfg = PlaybookBCConfig(data=DataConfig(files=files), run=RunConfig(run_dir=str(run_dir)))
        open_run(cfg, "playbook_bc", 0, cfg.run).record_config()

    relative = ("datasets/PushCube-v1.h5",)
    run(relative)
    run((str(ROOT / relative[0]),))
    run(relative)
    with pytest.raises(ConfigMismatchError, match=r"--data.files: \['datasets/PushCube-v1.h5'\] -> "):
        run(("datasets/LiftPegUpright-v1.h5",))
    absolute_dir = tmp_path / "run_abs"
    run_dir = absolute_dir
    run((str(ROOT / relative[0]),))
    run(relative)


def test_table18_refuses_cells_under_another_config(tmp_path, caplog):
    """A folder's cells share one config: a later run with other playbook sizes or another matched width is
    refused naming the field; cells older than the record are let through with a warning."""
    cfg = table18.Table18Config(out=str(tmp_path))
    table18.guard_cells(cfg, tmp_path, 490_547)
    table18.guard_cells(cfg, tmp_path, 490_547)  # the same config: accepted
    wide = dataclasses.replace(cfg, playbook=dataclasses.replace(
        cfg.playbook, model=dataclasses.replace(cfg.playbook.model, primitive_hidden=64)))
    with pytest.raises(ConfigMismatchError, match="primitive_hidden"):
        table18.guard_cells(wide, tmp_path, 490_547)
    with pytest.raises(ConfigMismatchError, match="match_params"):
        table18.guard_cells(cfg, tmp_path, 565_811)
    legacy = tmp_path / "legacy"
    table18.write_cell(table18.cell_path(legacy, "bc", "PushCube-v1", 0), dict(success_once=0.5))
    with caplog.at_level(logging.WARNING):
        table18.guard_cells(wide, legacy, 565_811)
    assert "predate" in caplog.text and not (legacy / "cells_config.json").exists()


def test_a_baseline_field_only_another_method_reads_does_not_refuse_a_folder(tmp_path, monkeypatch):
    """A changed CQL default must not refuse a folder's BC or IQL cells: the folder and each run compare only the
    baseline fields of the methods they hold (records made before that held every field); CQL's are still
    compared for CQL, and the folder's record is not rewritten."""
    old = table18.Table18Config(out=str(tmp_path), baseline=BaselineConfig(cql_lagrange_thresh=5.0))
    table18.guard_cells(old, tmp_path, 1000)
    new = dataclasses.replace(old, methods=("bc", "iql", "playbook_bc"), baseline=BaselineConfig(cql_lagrange_thresh=0.0))
    table18.guard_cells(new, tmp_path, 1000)
    with pytest.raises(ConfigMismatchError, match=r"baseline.cql_lagrange_thresh: 5.0 -> 0.0"):
        table18.guard_cells(dataclasses.replace(new, methods=("cql",)), tmp_path, 1000)
    assert json.loads((tmp_path / "cells_config.json").read_text())["baseline"]["cql_lagrange_thresh"] == 5.0
    # an unfinished run folder whose record holds every field (as made before the records were trimmed)
    monkeypatch.setattr(table18, "load_data", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    for method in ("bc", "cql"):
        run_dir = tmp_path / "runs" / f"{method}__PushCube-v1__0"
        run_dir.mkdir(parents=True)
        (run_dir / "config.json").write_text(json.dumps(dict(
            method=method, task="PushCube-v1", seed=0, baseline=dataclasses.asdict(old.baseline),
            max_episodes_per_file=None, match_params=1000, files=["datasets/PushCube-v1.h5"])))
    with pytest.raises(KeyboardInterrupt):  # resumes (then stopped where it would load its data)
        table18.run_baseline_cell(new, tmp_path, "bc", "PushCube-v1", 0, match_params=1000)
    with pytest.raises(ConfigMismatchError, match="baseline.cql_lagrange_thresh: 5.0 -> 0.0"):
        table18.run_baseline_cell(new, tmp_path, "cql", "PushCube-v1", 0, match_params=1000)
    with pytest.raises(ConfigMismatchError, match="baseline.steps"):
        table18.run_baseline_cell(dataclasses.replace(new, baseline=dataclasses.replace(new.baseline, steps=5)),
                                  tmp_path, "bc", "PushCube-v1", 0, match_params=1000)


@pytest.mark.parametrize("method", ["bc", "cql", "iql"])
def test_a_baseline_reads_no_config_field_beyond_its_reads(method, demos, tmp_path):
    """``reads`` decides what a run compares on resume, so a field a method does read must be in it: changing any
    other field leaves its training bit-exact (and the learning rate, which every method reads, does not)."""
    from torchrl_playbook.pipeline import Run
    from torchrl_playbook.pipeline.baselines import train_baseline

    other = dict(steps=4, batch_size=16, lr=1e-3, depth=2, hidden=24, gamma=0.9, tau=0.1, reward="sparse",
                 success_ends=True, iql_expectile=0.9, iql_temperature=1.0, cql_alpha=2.0, cql_lagrange_thresh=1.0,
                 cql_bc_fraction=0.9, cql_deterministic_backup=not BaselineConfig.cql_deterministic_backup, obs_clip=0.5)
    assert set(other) == {f.name for f in dataclasses.fields(BaselineConfig)}  # a new field needs a value here
    base = BaselineConfig(steps=3, batch_size=8, hidden=16, depth=1)
    reads = table18.METHODS[method].reads

    def trained(cfg, name):
        seed_everything(0)
        baseline, _ = train_baseline(method, cfg, demos, Run(tmp_path / name, progress=False))
        return torch.cat([p.detach().flatten() for p in baseline.loss.parameters()])

    reference = trained(base, "base")
    for field, value in other.items():
        if field not in reads:
            assert torch.equal(trained(dataclasses.replace(base, **{field: value}), field), reference), field
    changed = dataclasses.replace(base, lr=1e-2)
    assert not torch.equal(trained(changed, "lr"), reference)


@pytest.mark.slow
def test_quick_table18_end_to_end(tmp_path, monkeypatch):
    """`table18.py --quick` (shrunk further: one task, a few dozen steps, 2 episodes) trains and evaluates all four methods on the
    shipped data in real ManiSkill, writes every output, and a second run recomputes nothing."""
    argv = ["--quick", "--tasks", "PushCube-v1", "--episodes", "2", "--max-episodes-per-file", "60",
            "--baseline.steps", "30", "--playbook.steps", "60", "--play-bc.steps", "60",
            "--data-dir", str(ROOT / "datasets"), "--out", str(tmp_path), "--no-progress"]
    table18.main(argv)
    for method in table18.ALL_METHODS:
        cell = json.loads(table18.cell_path(tmp_path, method, "PushCube-v1", 0).read_text())
        assert cell["episodes"] == 2 and len(cell["success_once_per_episode"]) == 2
        assert cell["episode_seeds"] == [10**9, 10**9 + 1]  # the shared evaluation's held-out episodes
        assert cell["seen_initial_states"] == 0
        if method != "playbook_bc":
            assert cell["params"] > 0 and cell["train_s"] > 0
    lines = (tmp_path / "table18.md").read_text().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| PushCube-v1 |") and lines[2].count("(n=1)") == 4
    with open(tmp_path / "episodes.csv") as f:
        assert len(list(csv.DictReader(f))) == 4 * 2
    assert (tmp_path / "table18.png").stat().st_size > 0

    def boom(*a, **k):
        raise AssertionError("a finished cell was recomputed")

    monkeypatch.setattr(table18, "train_playbook", boom)
    monkeypatch.setattr(table18, "train_baseline", boom)
    table18.main(argv)
    table18.cell_path(tmp_path, "bc", "PushCube-v1", 0).unlink()
    with pytest.raises(SystemExit) as e:  # the missing cell under other playbook sizes would mix two models
        table18.main(argv + ["--playbook.primitive-hidden", "16"])
    assert e.value.code == 2
    table18.main(argv + ["--report-only"])  # the missing cell is left out, not recomputed
    row = (tmp_path / "table18.md").read_text().splitlines()[2]
    assert row.count("(n=1)") == 3 and row.startswith("| PushCube-v1 | – |")


def test_the_td_baselines_refuse_files_without_the_normalized_dense_reward(tmp_path):
    """CQL and IQL learn from the files' rewards as ManiSkill's normalized dense reward: a file recorded under another
    reward mode, or without rewards (the loader puts success in their place), is refused before training, naming
    the file; with the sparse reward (success) or for BC, which reads no reward, it trains."""
    import h5py
    import numpy as np

    from torchrl_playbook.data import TrajectoryFileError
    from torchrl_playbook.pipeline import Run
    from torchrl_playbook.pipeline.baselines import train_baseline
    from test_data import _episode, _write

    dense = _write(tmp_path / "dense.h5", [_episode(12, seed=i) for i in range(3)])
    meta = json.loads(dense.with_suffix(".json").read_text())
    meta["env_info"]["env_kwargs"] = {"reward_mode": "dense"}
    dense.with_suffix(".json").write_text(json.dumps(meta))
    bare = _write(tmp_path / "bare.h5", [_episode(12, seed=i) for i in range(3)])
    with h5py.File(bare, "a") as f:  # a file of another writer, with no rewards
        for name in list(f):
            del f[name]["rewards"]
    cfg = BaselineConfig(steps=2, batch_size=8, hidden=16, depth=1)
    for path, message in ((dense, "dense.json: env_info.env_kwargs.reward_mode is 'dense'"),
                          (bare, "bare.h5: traj_0 has no rewards")):
        demos = load_demonstrations(path, scratch_dir=tmp_path / f"rb_{path.stem}")
        assert demos.without_rewards == ({bare: [0, 1, 2]} if path == bare else {})
        for method in ("cql", "iql"):
            with pytest.raises(TrajectoryFileError, match=message):
                train_baseline(method, cfg, demos, Run(tmp_path / f"{method}_{path.stem}", progress=False))
            train_baseline(method, dataclasses.replace(cfg, reward="sparse"), demos,
                           Run(tmp_path / f"{method}_{path.stem}_sparse", progress=False))
        train_baseline("bc", cfg, demos, Run(tmp_path / f"bc_{path.stem}", progress=False))
    assert np.isfinite(float(load_demonstrations(bare, scratch_dir=tmp_path / "x").storage[:]["next", "reward"].sum()))


def test_table18_cells_of_other_data_or_another_playbook_task_set_do_not_join_a_folder(tmp_path, monkeypatch):
    """New cells must learn from the folder's data (cells_config.json names its data folder; a baseline's run folder
    its file) and a new seed's playbook from the other seeds' tasks; folders recorded before these fields read as
    the default data folder's and resume."""
    cfg = table18.Table18Config(tasks=("PushCube-v1",), methods=("bc",), seeds=(0,), out=str(tmp_path))
    record = table18.cells_config(cfg, 1000)
    assert record["data_dir"] == "datasets"
    del record["data_dir"]  # a folder recorded before the field
    (tmp_path / "cells_config.json").write_text(json.dumps(record))
    table18.guard_cells(cfg, tmp_path, 1000)
    table18.guard_cells(dataclasses.replace(cfg, data_dir=str(ROOT / "datasets")), tmp_path, 1000)  # the same folder
    lacking = json.loads(json.dumps(record))
    del lacking["baseline"]["success_ends"]  # reads as True, as such records ran: not the default None, so it differs
    (tmp_path / "lacking").mkdir()
    (tmp_path / "lacking" / "cells_config.json").write_text(json.dumps(lacking))
    with pytest.raises(ConfigMismatchError, match="baseline.success_ends: '<absent>' -> None"):  # a field IQL reads
        table18.guard_cells(dataclasses.replace(cfg, methods=("iql",)), tmp_path / "lacking", 1000)
    other = tmp_path / "other_data"
    (other / "PushCube-v1.h5").parent.mkdir()
    (other / "PushCube-v1.h5").write_bytes(b"")  # another file (not opened: the guards refuse first)
    with pytest.raises(ConfigMismatchError, match="data_dir: '<absent>' -> '.*other_data'"):
        table18.guard_cells(dataclasses.replace(cfg, data_dir=str(other)), tmp_path, 1000)
    # a baseline's unfinished run folder, recorded before it named its file: resumes on the default data only
    monkeypatch.setattr(table18, "load_data", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):  # opened, recorded nothing yet
        table18.run_baseline_cell(cfg, tmp_path, "bc", "PushCube-v1", 0, match_params=1000)
    run_dir = tmp_path / "runs" / "bc__PushCube-v1__0"
    (run_dir / "config.json").write_text(json.dumps(dict(
        method="bc", task="PushCube-v1", seed=0, baseline=dataclasses.asdict(cfg.baseline), max_episodes_per_file=None,
        match_params=1000)))
    for data_dir in ("datasets", str(ROOT / "datasets")):  # the default data, named either way, resumes
        with pytest.raises(KeyboardInterrupt):
            table18.run_baseline_cell(dataclasses.replace(cfg, data_dir=data_dir), tmp_path, "bc", "PushCube-v1", 0,
                                      match_params=1000)
    with pytest.raises(ConfigMismatchError, match="files: '<absent>' -> \\['.*other_data/PushCube-v1.h5'\\]"):
        table18.run_baseline_cell(dataclasses.replace(cfg, data_dir=str(other)), tmp_path, "bc", "PushCube-v1", 0,
                                  match_params=1000)
    # a playbook seed learning from other tasks than the folder's playbooks did is refused before training
    table18.write_cell(table18.cell_path(tmp_path, "playbook_bc", "PushCube-v1", 0), dict(
        task="PushCube-v1", episodes=1, success_once_per_episode=[True], success_at_end_per_episode=[True],
        episode_seeds=[0], method="playbook_bc", train_seed=0, playbook_tasks=["PushCube-v1", "LiftPegUpright-v1"]))
    with pytest.raises(ConfigMismatchError, match="seed 0 learned from \\['PushCube-v1', 'LiftPegUpright-v1'\\]"):
        table18.run_playbook_cells(cfg, tmp_path, 1)


def test_critic_check_returns_hold_the_last_reward_past_the_episode_and_q_is_the_smaller_critic(demos):
    """benchmarks/critic_check.py: the discounted return of each step runs to its episode's end, then the last reward
    for ever (the TD targets bootstrap past a success); Q is the smaller of CQL's two critics, as the TD target's."""
    import sys

    from conftest import ROOT as root
    sys.path.insert(0, str(root / "benchmarks"))
    from critic_check import bootstrap_value, discounted_returns, next_action_deficit, q_min, td_target

    reward = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    episode = torch.tensor([0, 0, 0, 1, 1])
    g = 0.5
    tail_0, tail_1 = 3.0 / (1 - g), 5.0 / (1 - g)  # the value after each episode's last step
    expected = [1 + g * 2 + g * g * 3 + g ** 3 * tail_0, 2 + g * 3 + g * g * tail_0, 3 + g * tail_0,
                4 + g * 5 + g * g * tail_1, 5 + g * tail_1]
    assert torch.allclose(discounted_returns(reward, episode, g), torch.tensor(expected))
    assert torch.allclose(discounted_returns(torch.ones(4), torch.zeros(4), 0.9), torch.full((4,), 10.0))
    b = make_baseline("cql", BaselineConfig(hidden=16, depth=1), demos, SPEC)
    batch = demos.step_buffer(32).sample()
    with torch.no_grad():
        b.loss.qvalue_network_params[1].apply_(lambda p: p.add_(0.3))  # the two critics differ
        q = q_min(b.loss, batch["observation"], batch["action"])
        each = []
        for i in range(2):
            with b.loss.qvalue_network_params[i].to_module(b.loss.qvalue_network):
                each.append(b.loss.qvalue_network(batch.select("observation", "action").clone())["state_action_value"])
    each = torch.cat(each, -1)
    assert not torch.equal(each[:, 0], each[:, 1]) and torch.equal(q, each.min(-1).values)
    for method in ("cql", "iql"):  # the target bootstraps where the step goes on, and is the reward where it ends
        b = make_baseline(method, BaselineConfig(hidden=16, depth=1), demos, SPEC)
        ends = batch.clone()
        ends["next", "terminated"] = torch.ones_like(ends["next", "terminated"])
        with torch.no_grad():
            assert torch.equal(td_target(b, ends), ends["next", "reward"].reshape(-1))
            assert not torch.equal(td_target(b, b.prepare(batch.clone())), batch["next", "reward"].reshape(-1))
    # the target as TorchRL's CQLLoss forms it (target critics, one draw from the actor, the entropy term unless
    # the backup is deterministic), with target critics and alpha apart from their initial values
    for deterministic in (False, True):
        b = make_baseline("cql", BaselineConfig(hidden=16, depth=1, cql_deterministic_backup=deterministic), demos,
                          SPEC)
        rows = b.prepare(batch.clone())
        with torch.no_grad():
            b.loss.target_qvalue_network_params.apply_(lambda p: p.add_(0.2))
            b.loss.log_alpha.fill_(0.7)
            torch.manual_seed(3)
            ours = td_target(b, rows)
            torch.manual_seed(3)
            theirs = b.loss._get_value_v(rows.clone(), b.loss._alpha, b.loss.actor_network_params,
                                         b.loss.target_qvalue_network_params)
            torch.manual_seed(3)
            online = b.loss._get_value_v(rows.clone(), b.loss._alpha, b.loss.actor_network_params,
                                         b.loss.qvalue_network_params)
        assert torch.allclose(ours, theirs.reshape(-1), atol=1e-5) and not torch.allclose(ours, online.reshape(-1))
    # the deficit pairs each next state with the action the data took there, within an episode only
    rows = demos.storage[:12].clone()
    episode = torch.tensor([0] * 5 + [1] * 4 + [2] * 3)
    rows["action"] = torch.rand_like(rows["action"]) * 2 - 1
    b = make_baseline("iql", BaselineConfig(hidden=16, depth=1), demos, SPEC)  # deterministic bootstrap
    with torch.no_grad():
        deficit = next_action_deficit(b, rows, episode)
        keep = [t for t in range(11) if episode[t + 1] == episode[t]]
        nxt = rows["next", "observation"][keep]
        expected = q_min(b.loss, nxt, rows["action"][[t + 1 for t in keep]], target=True) - bootstrap_value(b, nxt)
        wrong = q_min(b.loss, nxt, rows["action"][keep], target=True) - bootstrap_value(b, nxt)
    assert len(deficit) == 9 and torch.allclose(deficit, expected) and not torch.allclose(deficit, wrong)


def test_obs_clip_bounds_every_network_input_and_the_rebuilt_actor_keeps_it(demos):
    """With ``obs_clip`` a state beyond the clip acts and is valued as the state at the clip, in the critics, the
    value net and the actor rebuilt for an env; without it they differ."""
    from torchrl_playbook.pipeline import baseline_policy
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    obs = demos.obs_loc + 50 * demos.obs_scale  # 50 scales out in every dimension
    at_clip = demos.obs_loc + 3 * demos.obs_scale
    action = torch.zeros(1, 7)
    for clip in (3.0, None):
        b = make_baseline("iql", BaselineConfig(hidden=16, depth=1, obs_clip=clip), demos, SPEC)
        actor = baseline_policy(b, demos, SPEC)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            far, near = [(b.loss.value_network(TensorDict(observation=o[None], batch_size=[1]))["state_value"],
                          actor(TensorDict(observation=o[None], batch_size=[1]))["action"],
                          b.loss.qvalue_network(TensorDict(observation=o[None], action=action, batch_size=[1]))[
                              "state_action_value"]) for o in (obs, at_clip)]
        same = [torch.allclose(x, y) for x, y in zip(far, near)]
        assert same == [clip is not None] * 3, clip


def test_a_run_record_rebuilds_the_config_it_trained_under():
    """reevaluate.py and critic_check.py rebuild a run's networks from its record: a field the record lacks reads
    as runs made before the field ran (unclipped, the stochastic backup), not as today's default."""
    from torchrl_playbook.baselines import RECORDED_BEFORE, recorded_config

    old = recorded_config({"steps": 5, "iql_temperature": 0.5, "unknown_field": 1})
    assert old.obs_clip is None and old.cql_deterministic_backup is False and old.steps == 5
    assert BaselineConfig().obs_clip == 10.0  # today's default differs, so the record decides
    assert recorded_config(None, hidden=7) == BaselineConfig(**RECORDED_BEFORE, hidden=7)
    assert recorded_config({"obs_clip": 10.0}).obs_clip == 10.0
