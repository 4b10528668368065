"""PlayTable-v1, its play expert, play data and the sub-task chain scenarios, on ManiSkill's CPU simulator."""
import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_playbook.data.experts import PlayTableExpert
from torchrl_playbook.envs import ManiSkillEnv
from torchrl_playbook.envs.play_table import SUBTASKS
from torchrl_playbook.planning import chain_metrics, make_scenario, run_scenario, scenario_env
from torchrl_playbook.planning.scenarios import SCENARIO_SEED_BASE


@pytest.fixture(scope="module")
def env():
    e = ManiSkillEnv("PlayTable-v1", max_episode_steps=400, reconfiguration_freq=1)
    yield e
    e.close()


def _run_expert(env, seed, plan, steps=300, goal=None):
    env.set_seed(seed)
    td = env.reset()
    u = env.unwrapped
    if goal is not None:
        u.goal_mask[:] = goal
    expert = PlayTableExpert(u, np.random.default_rng(seed), plan=plan)
    for _ in range(steps):
        if expert.finished():
            break
        td["action"] = torch.from_numpy(expert.act())[None]
        td = env.step(td)["next"].clone()
    return expert, u.conditions()[0], u.evaluate()


@pytest.mark.parametrize("name", SUBTASKS)
def test_each_subtask_check_fires_for_the_expert(env, name):
    for seed in (0, 1):
        expert, now, info = _run_expert(env, seed, [name])
        assert expert.completed == [name]
        assert now.tolist() == [s == name for s in SUBTASKS]  # its own condition only
        assert bool(info[name]) and bool(info[f"{name}_now"])


def test_no_subtask_fires_for_a_random_policy(env):
    torch.manual_seed(0)
    env.set_seed(5)
    rollout = env.rollout(60, break_when_any_done=False)
    assert rollout.batch_size == (1, 60)
    info = env.unwrapped.evaluate()
    assert not any(bool(info[name]) for name in SUBTASKS)  # latched: never held in 60 random steps


def test_goal_success_and_latching(env):
    # push A into its region, then stack C on it: with the goal {push_a, stack_c} the episode succeeds
    goal = torch.tensor([True, False, True, False])
    expert, now, info = _run_expert(env, 3, ["push_a", "stack_c"], goal=goal)
    assert now[0] and now[2] and bool(info["success"])
    expert, now, info = _run_expert(env, 3, ["push_a"], goal=goal)
    assert now[0] and not bool(info["success"])
    # the lamp stays lit once pressed, and the latched flag with it; a state set afterwards restarts the flags
    u = env.unwrapped
    env.set_seed(4)
    env.reset()
    start = u.get_state().clone()
    expert, now, info = _run_expert(env, 4, ["press_button"])
    assert bool(info["press_button"]) and bool(u.lamp_lit[0])
    u.set_state(start)
    assert not bool(u.lamp_lit[0]) and not bool(u.evaluate()["press_button"])


def test_play_episodes_record_subtask_flags(tmp_path):
    from torchrl_playbook.data.collect import collect
    from torchrl_playbook.data.trajectories import read_metadata

    out = tmp_path / "PlayTable-v1.h5"
    collect("PlayTable-v1", 2, out, workers=1, seed=7)
    meta = read_metadata(out)
    with h5py.File(out) as f:
        for ep in meta["episodes"]:
            flags = f[f"traj_{ep['episode_id']}/subtasks"][()]
            T = f[f"traj_{ep['episode_id']}/actions"].shape[0]
            assert flags.shape == (T, len(SUBTASKS))
            plan = ep["strategy"].split(">")
            assert ep["completed"] == plan and 2 <= len(plan) <= 4
            # every planned sub-task held at some step, none that was not planned ever did
            ever = flags.any(0)
            assert all(ever[SUBTASKS.index(s)] for s in plan)
            assert not any(ever[i] for i, s in enumerate(SUBTASKS) if s not in plan)


def test_play_limited_to_some_subtasks_does_only_those(tmp_path, env):
    """``--subtasks``: plans draw from the given sub-tasks only (2 or more of them, or the one); with all of them
    the draw is the one the shipped data was made with."""
    from torchrl_playbook.data.collect import CollectConfig, collect
    from torchrl_playbook.data.trajectories import read_metadata

    u = env.unwrapped
    sizes = set()
    for seed in range(20):
        plan = PlayTableExpert(u, np.random.default_rng(seed), subtasks=("push_a", "stack_c", "pull_b")).todo
        assert set(plan) <= {"push_a", "stack_c", "pull_b"} and len(set(plan)) == len(plan) >= 2
        sizes.add(len(plan))
    assert sizes == {2, 3}
    shipped = read_metadata(Path(__file__).resolve().parents[1] / "datasets" / "PlayTable-v1.h5")["episodes"][:5]
    for ep in shipped:  # the default draw is still the one the shipped play data was made with
        assert PlayTableExpert(u, np.random.default_rng(ep["episode_seed"])).strategy == ep["strategy"]
    out = tmp_path / "button.h5"
    collect("PlayTable-v1", 2, out, workers=1, seed=11, subtasks=("press_button",))
    meta = read_metadata(out)
    assert meta["generator"]["subtasks"] == ["press_button"]
    with h5py.File(out) as f:
        for ep in meta["episodes"]:
            assert ep["strategy"] == "press_button" and ep["completed"] == ["press_button"]
            ever = f[f"traj_{ep['episode_id']}/subtasks"][()].any(0)
            assert ever[SUBTASKS.index("press_button")] and ever.sum() == 1
    with pytest.raises(ValueError, match="subtasks"):
        CollectConfig(task="PushCube-v1", out="x.h5", subtasks=("press_button",))
    with pytest.raises(ValueError, match="subtasks"):
        CollectConfig(task="PlayTable-v1", out="x.h5", subtasks=("press_button", "open_drawer"))


class _ExpertPolicy(TensorDictModuleBase):
    """The scripted expert as a policy (it reads the simulator, so it can only stand in to test the plumbing)."""

    in_keys, out_keys = ["observation", "goal"], ["action"]

    def __init__(self, env, plan):
        super().__init__()
        self.env, self.plan, self.expert = env, plan, None

    def forward(self, td):
        if self.expert is None:
            self.expert = PlayTableExpert(self.env.unwrapped, np.random.default_rng(0), plan=self.plan)
        td["action"] = torch.from_numpy(self.expert.act())[None]
        return td


def test_scenario_is_reproduced_from_its_seed_and_evaluated():
    env = scenario_env()
    try:
        seed = SCENARIO_SEED_BASE + 2 * 10**6
        a, b = make_scenario(env, seed, 2), make_scenario(env, seed, 2)
        assert a is not None and a.subtasks == b.subtasks and len(a.subtasks) == 2
        assert torch.equal(a.goal, b.goal)
        if "push_a" in a.subtasks and "stack_c" in a.subtasks:
            assert a.subtasks.index("push_a") < a.subtasks.index("stack_c")
        # the expert run from the scenario's initial state reaches the goal; standing still reaches nothing
        done = run_scenario(_ExpertPolicy(env, a.subtasks), env, a, budget_per_subtask=80)
        assert done["reached"] and all(done["done"].values()) and done["steps"] <= a.expert_steps + 1

        class Still(TensorDictModuleBase):
            in_keys, out_keys = ["observation"], ["action"]

            def forward(self, td):
                td["action"] = torch.zeros(1, 7)
                return td

        still = run_scenario(Still(), env, a, budget_per_subtask=5)
        assert not still["reached"] and still["steps"] == 10 and not any(still["done"].values())
        m = chain_metrics([done, still], 2)
        assert m == dict(at_least_1=0.5, at_least_2=0.5, avg_length=1.0, scenarios=2)
    finally:
        env.close()


def test_a_killed_scenario_evaluation_resumes_exactly(tmp_path):
    """A policy that samples from torch's RNG (as the planners do through Delta) is killed in the third of three
    scenarios; started again, the evaluation skips the two it finished and ends with every outcome, and the
    actions, of an uninterrupted run."""
    from torchrl_playbook.planning import evaluate_scenarios, make_scenarios

    scenarios = make_scenarios(1, 3, progress=False)

    class Random(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["action"]

        def __init__(self, die_at=None):
            super().__init__()
            self.calls, self.die_at, self.actions = 0, die_at, []

        def forward(self, td):
            self.calls += 1
            if self.calls == self.die_at:
                raise KeyboardInterrupt
            td["action"] = torch.rand(1, 7) * 2 - 1
            self.actions.append(td["action"].clone())
            return td

    def evaluate(policy, out):
        return evaluate_scenarios(lambda env: policy, scenarios, budget_per_subtask=4, out=out, progress=False)

    torch.manual_seed(0)
    whole = Random()
    expected = evaluate(whole, tmp_path / "whole.json")
    torch.manual_seed(0)
    out = tmp_path / "killed.json"
    with pytest.raises(KeyboardInterrupt):
        evaluate(Random(die_at=2 * 4 + 2), out)  # two scenarios of 4 steps, then one step into the third
    partial = Path(str(out) + ".partial.pt")
    assert not out.exists() and len(torch.load(partial, weights_only=True)["results"]) == 2
    torch.manual_seed(123)  # what the restored RNG state must undo
    rest = Random()
    resumed = evaluate(rest, out)
    assert resumed == expected and not partial.exists()
    assert len(rest.actions) == 4 and all(torch.equal(a, b) for a, b in zip(rest.actions, whole.actions[8:]))
    # a partial file of another budget is refused, naming it
    other = tmp_path / "other.json"
    torch.save(dict(k=1, budget_per_subtask=9, seeds=[], results=[], rng=None), str(other) + ".partial.pt")
    with pytest.raises(ValueError, match="other.json.partial.pt"):
        evaluate(Random(), other)
    # with an evaluation seed the draws do not depend on what ran before in the process
    from torchrl_playbook.planning.scenarios import evaluation_seed

    def seeded(out, seed):
        policy = Random()
        evaluate_scenarios(lambda env: policy, scenarios, budget_per_subtask=4, out=out, progress=False, seed=seed)
        return torch.cat(policy.actions)

    torch.manual_seed(0)
    first = seeded(tmp_path / "s1.json", evaluation_seed(0, "beam", 1))
    torch.manual_seed(1)
    torch.rand(5)
    assert torch.equal(seeded(tmp_path / "s2.json", evaluation_seed(0, "beam", 1)), first) and len(first) == 12
    assert not torch.equal(seeded(tmp_path / "s3.json", evaluation_seed(0, "mcts", 1)), first)


def test_a_scenario_evaluation_extends_to_more_scenarios_and_cuts_to_fewer(tmp_path):
    """An evaluation of the first 2 scenarios asked for 3 runs only the third, which draws what a 3-scenario
    evaluation draws there; asked for 1 it gives the first's summary; a file of other scenarios is refused."""
    from torchrl_playbook.io import read_json
    from torchrl_playbook.planning import evaluate_scenarios, make_scenarios
    from torchrl_playbook.planning.scenarios import evaluation_seed

    three = make_scenarios(1, 3, progress=False)
    two, one = (dataclasses.replace(three, scenarios=three.scenarios[:n]) for n in (2, 1))

    class Random(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["action"]

        def __init__(self):
            super().__init__()
            self.actions = []

        def forward(self, td):
            td["action"] = torch.rand(1, 7) * 2 - 1
            self.actions.append(td["action"].clone())
            return td

    def evaluate(scenarios, out, seed=evaluation_seed(0, "beam", 1)):
        policy = Random()
        summary = evaluate_scenarios(lambda env: policy, scenarios, budget_per_subtask=4, out=out, progress=False,
                                     name="beam", seed=seed)
        return summary, policy.actions

    whole, whole_actions = evaluate(three, tmp_path / "whole.json")
    out = tmp_path / "grown.json"
    first, _ = evaluate(two, out)
    assert first["scenarios"] == 2
    grown, actions = evaluate(three, out)
    assert grown == whole and len(actions) == 4 and all(torch.equal(a, b) for a, b in zip(actions, whole_actions[8:]))
    assert read_json(out)["scenarios"] == 3
    cut, actions = evaluate(one, out)
    assert actions == [] and cut["results"] == whole["results"][:1] and cut["scenarios"] == 1
    assert read_json(out)["scenarios"] == 3  # cutting reads, never rewrites
    other = dataclasses.replace(three, scenarios=three.scenarios[1:])
    with pytest.raises(ValueError, match="grown.json: an evaluation of other scenarios"):
        evaluate(other, out)
    # an extension killed after its last scenario but before its JSON: the partial file becomes the JSON
    from torchrl_playbook.training.trainer import rng_state
    out = tmp_path / "killed.json"
    evaluate(two, out)
    partial = Path(str(out) + ".partial.pt")
    seeds = [s.seed for s in three.scenarios]
    torch.save(dict(k=1, budget_per_subtask=4, seeds=seeds, results=whole["results"], rng=rng_state()), partial)
    summary, actions = evaluate(three, out)
    assert actions == [] and summary == whole and read_json(out) == whole and not partial.exists()
    # a longer evaluation under way (partial of 3, JSON of 1): asked for 2, it is read and left as it is
    out = tmp_path / "under_way.json"
    evaluate(one, out)
    partial = Path(str(out) + ".partial.pt")
    torch.save(dict(k=1, budget_per_subtask=4, seeds=seeds, results=whole["results"], rng=rng_state()), partial)
    summary, actions = evaluate(two, out)
    assert actions == [] and summary["results"] == whole["results"][:2] and partial.exists()
    assert read_json(out)["scenarios"] == 1


@pytest.mark.slow
def test_plan_recipe_smoke_and_resume(tmp_path):
    """recipes/maniskill_plan.py end to end on the shipped play data (smoke sizes), then resumed unchanged."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(root / "recipes" / "maniskill_plan.py"), "--preset", "smoke", "--run-dir", str(run_dir),
           "--no-progress", "--threads", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("psi_greedy", "gcbc"):
        summary = json.loads((run_dir / "eval" / f"{name}_k1.json").read_text())
        assert summary["scenarios"] == 2 and len(summary["results"]) == 2
        assert all(r["steps"] <= 10 for r in summary["results"])  # budget 10 per sub-task, k = 1
    for ckpt in ("playbook", "psi", "gcbc"):
        assert (run_dir / "checkpoints" / f"{ckpt}.pt").exists()
    assert "| ≥ 1 of 1 done |" in out.stdout
    # the folder read back (as the benchmarks read it): its playbook, and the state-play data its selectors saw
    from torchrl_playbook.pipeline import load_plan_folder
    from torchrl_playbook.training.trainer import load_checkpoint

    config, playbook, state_play = load_plan_folder(run_dir, tmp_path / "scratch")
    assert config == json.loads((run_dir / "config.json").read_text()) and not playbook.training
    saved = load_checkpoint(run_dir / "checkpoints" / "playbook.pt")["module"]
    assert all(torch.equal(v, saved[k]) for k, v in playbook.state_dict().items())
    recorded = json.loads((run_dir / "play_usage.json").read_text())
    assert {t: state_play.play_histogram(i).tolist() for i, t in enumerate(recorded)} == recorded
    with pytest.raises(FileNotFoundError, match="not a maniskill_plan run folder"):
        load_plan_folder(tmp_path / "scratch", tmp_path / "scratch2")
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "resumed" in again.stderr
    table = lambda s: [line for line in s.splitlines() if line.startswith("| ")]  # noqa: E731
    assert table(again.stdout) == table(out.stdout)


@pytest.mark.slow
def test_plan_recipe_runs_the_planners_guided_and_over_latents(tmp_path):
    """recipes/maniskill_plan.py with beam search and MCTS guided by Playbook+GCBC, scoring by Psi's V, Delta over
    the state VAE's latents trained on padded short episodes too, Psi's own policy and Psi-BCQ on a Psi with CQL's
    term (smoke sizes), each evaluated in two worker processes: GCBC is trained for the planners although not
    evaluated itself."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import h5py

    root = Path(__file__).resolve().parents[1]
    run_dir = tmp_path / "run"
    # more play data for Delta: the shipped file's first 10 episodes, a file of their own
    extra = tmp_path / "more_play.h5"
    meta = json.loads((root / "datasets" / "PlayTable-v1.json").read_text())
    meta["episodes"] = meta["episodes"][:10]
    (tmp_path / "more_play.json").write_text(json.dumps(meta))
    with h5py.File(root / "datasets" / "PlayTable-v1.h5") as src, h5py.File(extra, "w") as dst:
        for e in meta["episodes"]:
            src.copy(f"traj_{e['episode_id']}", dst)
    cmd = [sys.executable, str(root / "recipes" / "maniskill_plan.py"), "--preset", "smoke", "--run-dir", str(run_dir),
           "--no-progress", "--threads", "1", "--selectors", "beam", "mcts", "psi_policy", "psi_bcq", "--beam.proposal",
           "policy", "--mcts.prior", "policy", "--delta.tokens", "latent", "--beam.value", "v", "--mcts.value", "v",
           "--psi.conservative", "0.01", "--delta.pad-short", "--delta.tie-head", "--scenarios.workers", "2",
           "--delta.extra-files", str(extra)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads((run_dir / "config.json").read_text())["delta"]["pad_short"] is True
    # Delta's data: --data.files and the extra file; the selectors' state-play data is --data.files' alone
    usage = sum(json.loads((run_dir / "play_usage.json").read_text())["PlayTable-v1"])
    assert usage < sum(json.loads((run_dir / "delta_state_play_usage.json").read_text())["PlayTable-v1"])
    for name in ("beam", "mcts", "psi_policy", "psi_bcq"):
        assert json.loads((run_dir / "eval" / f"{name}_k1.json").read_text())["scenarios"] == 2
    assert not (run_dir / "eval" / "gcbc_k1.json").exists() and (run_dir / "checkpoints" / "gcbc.pt").exists()
    delta = torch.load(run_dir / "checkpoints" / "delta.pt", weights_only=False)["module"]
    assert any(k.startswith("codec.vae.") for k in delta)  # the latent codec is part of Delta
    assert "gpt.head_ids" in delta and "gpt.head" not in delta  # tied heads
    # Delta's discretizer was fitted on more than the selectors' data (as train_delta fits it: the window states
    # and, with pad_short, the ending states, on their latents)
    from torchrl_playbook.pipeline import load_plan_folder
    from torchrl_playbook.planning.delta import LatentCodec, QuantileDiscretizer

    config, playbook, state_play = load_plan_folder(run_dir, tmp_path / "scratch")
    stored = state_play.storage[: state_play.num_windows]
    states = torch.cat([stored["observation"], stored["next", "observation"][stored["next", "done"].reshape(-1)]])
    with torch.no_grad():
        latents = LatentCodec(playbook.normalizer, playbook.state_vae).encode(states.float())
    own = QuantileDiscretizer(latents, config["delta"]["model"]["bins"]).inner
    assert own.shape == delta["discretizer.inner"].shape and not torch.allclose(own, delta["discretizer.inner"])
    # a missing extra file is refused at the start, before any training
    bad_cmd = [str(tmp_path / "bad") if c == str(run_dir) else c for c in cmd[:-1]] + ["no_such_play.h5"]
    bad = subprocess.run(bad_cmd, capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "no_such_play.h5" in bad.stderr
    assert not (tmp_path / "bad" / "checkpoints" / "playbook.pt").exists()
    assert (run_dir / "metrics" / "plan" / "scalars" / "psi" / "loss_conservative.csv").exists()


@pytest.mark.slow
def test_extend_play_table_recipe_smoke_and_resume(tmp_path, capsys):
    """recipes/extend_play_table.py end to end (smoke sizes): the steps' play data collected, a base playbook, one
    extension, a planning set per step, MCTS over both and over the newest alone; resumed unchanged; its grown
    playbook replaying step 1's episodes (benchmarks/play_replay.py --step)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_playbook.data.trajectories import read_metadata

    root = Path(__file__).resolve().parents[1]
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(root / "recipes" / "extend_play_table.py"), "--preset", "smoke", "--run-dir",
           str(run_dir), "--data-dir", str(tmp_path / "data"), "--no-progress", "--threads", "1",
           "--steps", "push_a,pull_b", "push_a,press_button"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    meta = read_metadata(tmp_path / "data" / "PlayTable-v1_push_a+press_button.h5")
    assert meta["generator"]["seed"] == 10**6 and len(meta["episodes"]) == 6
    assert all(set(e["strategy"].split(">")) <= {"push_a", "press_button"} for e in meta["episodes"])
    results = json.loads((run_dir / "results.json").read_text())
    assert results["plays_per_step"] == [32, 34]
    assert set(results["rows"][0]) == {"mcts_k1"} and set(results["rows"][1]) == {"mcts_k1", "mcts_newest_k1"}
    final = results["rows"][1]["mcts_k1"]["results"]
    assert all(len(r["plays"]) == r["steps"] and all(0 <= p < 34 for p in r["plays"]) for r in final)
    assert results["usage"] and all(abs(sum(v) - 1) < 1e-6 for v in results["usage"].values())
    assert (run_dir / "results.png").stat().st_size > 0
    for i in (0, 1):
        for name in ("psi", "delta"):
            assert (run_dir / "checkpoints" / f"{name}_step{i}.pt").exists()
    # stack_c is in no step's data: italic in every row; press_button only before step 1
    rows = [line for line in out.stdout.splitlines() if line.startswith("| init") or line.startswith("| step 1")]
    assert len(rows) == 3 and all(line.split(" | ")[4].startswith("*") for line in rows)
    assert rows[0].split(" | ")[5].startswith("*") and not rows[1].split(" | ")[5].startswith("*")
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and "resumed" in again.stderr
    table = lambda s: [line for line in s.splitlines() if line.startswith("| ")]  # noqa: E731
    assert table(again.stdout) == table(out.stdout)
    sys.path.insert(0, str(root / "benchmarks"))
    import play_replay

    from torchrl_playbook.envs.play_table import SUBTASKS

    play_replay.main(["--run-dir", str(run_dir), "--step", "1", "--file", "1", "--episodes", "3"])
    rows = {r[0]: (int(r[1]), int(r[2])) for r in (line.strip("| ").split(" | ") for line in
                                                   capsys.readouterr().out.splitlines()) if r[0] in SUBTASKS}
    step1 = tmp_path / "data" / "PlayTable-v1_push_a+press_button.h5"
    with h5py.File(step1) as f:  # the counts are of step 1's file, the one asked for
        did = sum(f[f"traj_{e['episode_id']}/subtasks"][()].any(0) for e in read_metadata(step1)["episodes"][:3])
    assert [rows[s][0] for s in SUBTASKS] == np.asarray(did, int).tolist()
    assert all(done <= n for n, done in rows.values())
    with pytest.raises(SystemExit, match="extension run"):  # which playbook acts must be said
        play_replay.main(["--run-dir", str(run_dir), "--file", "1"])
    # each planning set's Psi rating every goal sub-task of the run's scenarios (benchmarks/set_values.py)
    import set_values

    set_values.main(["--run-dir", str(run_dir), "--episodes", "2"])
    goals = {sc["subtasks"][0] for sc in torch.load(run_dir / "scenarios" / "k1_n2.pt", weights_only=True)["scenarios"]}
    rows = [line.strip("| ").split(" | ") for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and line.split(" | ")[0][2:] in SUBTASKS]
    assert {r[0] for r in rows} == goals and all(len(r) == 3 for r in rows)  # one column per step's Psi
    assert all(np.isfinite(float(x)) for r in rows for x in r[1:])
    # which step's plays each step's play data is put on by the grown playbook (benchmarks/play_assignment.py)
    import play_assignment

    play_assignment.main(play_assignment.AssignmentConfig(run_dir=str(run_dir), step=1, windows=40))
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split(" | ") for line in lines if line.startswith("| step ")]
    assert [r[0] for r in rows] == ["| step 0 data (push_a+pull_b)", "| step 1 data (push_a+press_button)"]
    for row in rows:  # four distances, each splitting the windows between the base plays and step 1's
        for cell in row[1:5]:
            assert len(cell.split(" / ")) == 2 and abs(sum(float(x) for x in cell.split(" / ")) - 1) < 0.01, row
    # each step's row split by the sub-task its windows are doing: that step's sub-tasks, shares summing to 1
    blocks = "\n".join(lines).split("| step ")[1:]
    for block, names in zip(blocks, ({"push_a", "pull_b"}, {"push_a", "press_button"})):
        parts = [line.split(" | ")[0][len("| ... of which "):] for line in block.splitlines() if "of which" in line]
        doing = {p.split(" (")[0]: float(p.split(" (")[1].rstrip(")")) for p in parts}
        assert set(doing) <= names | {"none left"} and abs(sum(doing.values()) - 1) < 0.02, block
    # where MCTS's first play comes from, per critic (benchmarks/set_choice.py)
    import set_choice

    set_choice.main(["--run-dir", str(run_dir), "--starts", "1", "--goals", "1"])
    rows = [line.strip("| ").split(" | ") for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and line.split(" | ")[0][2:] in SUBTASKS]
    assert sorted((r[0], r[1]) for r in rows) == sorted((t, c) for t in goals for c in set_choice.CRITICS)
    assert all(0 <= float(r[3]) <= float(r[2]) <= 1 and 0 <= float(r[4]) <= 1 for r in rows)
    # another critic: only the evaluation over both sets is added, under its own name; the others are kept
    kept = {p.name: p.stat().st_mtime_ns for p in (run_dir / "eval").glob("*.json")}
    last = subprocess.run(cmd + ["--mcts.critic", "last", "--force"], capture_output=True, text=True, timeout=900)
    assert last.returncode == 0, last.stderr[-3000:]
    assert {p.name: p.stat().st_mtime_ns for p in (run_dir / "eval").glob("*.json")} == {
        **kept, "step1_mcts_lastpsi_k1.json": (run_dir / "eval" / "step1_mcts_lastpsi_k1.json").stat().st_mtime_ns}
    assert "--mcts.critic last" in (run_dir / "results.md").read_text()
    # the 2-chains on the final model only (--evaluate last): one evaluation added, the table gains its column
    kept = {p.name: p.stat().st_mtime_ns for p in (run_dir / "eval").glob("*.json")}
    final = subprocess.run(cmd + ["--evaluate", "last", "--scenarios.chains", "1", "2", "--force"],
                           capture_output=True, text=True, timeout=900)
    assert final.returncode == 0, final.stderr[-3000:]
    assert {p.name: p.stat().st_mtime_ns for p in (run_dir / "eval").glob("*.json")} == {
        **kept, "step1_mcts_k2.json": (run_dir / "eval" / "step1_mcts_k2.json").stat().st_mtime_ns}
    rows = [line.split(" | ")[-1] for line in final.stdout.splitlines() if line.startswith(("| init", "| step 1"))]
    k2 = json.loads((run_dir / "eval" / "step1_mcts_k2.json").read_text())["avg_length"]
    assert rows == ["— |", f"{k2:.2f} |", "— |"], final.stdout
    (run_dir / "checkpoints" / "delta_step1.pt").unlink()
    with pytest.raises(FileNotFoundError, match="delta_step1.pt"):
        set_choice.main(["--run-dir", str(run_dir)])
    # the step's own windows the base explains given the kept rows' treatment (--extension.anchor-explained): the
    # step retrained from the same base; play_assignment gives the share flagged, of step 1's windows only
    explained = subprocess.run(cmd + ["--extension.anchor-explained", "0.5", "--extension.kept-on-old-plays",
                                      "--evaluate", "last", "--force"], capture_output=True, text=True, timeout=900)
    assert explained.returncode == 0, explained.stderr[-3000:]
    figures = json.loads((run_dir / "checkpoints" / "step1_explained.json").read_text())
    assert 0 < figures["share"] < 1 and figures["windows"] > 0 and figures["quantile"] == 0.5
    play_assignment.main(play_assignment.AssignmentConfig(run_dir=str(run_dir), step=1, windows=40))
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line.startswith("| step ")]
    assert rows[0][-1] == "– |" and 0 <= float(rows[1][-1].rstrip(" |")) <= 1


def test_extend_play_table_force_removes_what_a_change_makes_stale(tmp_path):
    """``--force`` on recipes/extend_play_table.py: a changed Delta removes the Delta checkpoints and the evaluations,
    a changed extension every step's growth and the planning sets after the base, a changed base everything."""
    import importlib.util
    import shutil
    import sys

    spec = importlib.util.spec_from_file_location(
        "extend_play_table", Path(__file__).resolve().parents[1] / "recipes" / "extend_play_table.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe  # its dataclasses look their module up
    spec.loader.exec_module(recipe)
    names = ["playbook", "step1", "psi_step0", "delta_step0", "psi_step1", "delta_step1"]

    def folder():
        d = tmp_path / "run"
        if d.exists():
            shutil.rmtree(d)
        (d / "checkpoints").mkdir(parents=True)
        (d / "eval").mkdir()
        for n in names:
            (d / "checkpoints" / f"{n}.pt").write_text("x")
        return d

    left = lambda d: sorted(p.stem for p in (d / "checkpoints").glob("*.pt")) if (d / "checkpoints").exists() else []  # noqa: E731
    d = folder()
    recipe.remove_stale_outputs(d, ["delta.steps"], {}, {})
    assert left(d) == sorted(["playbook", "step1", "psi_step0", "psi_step1"]) and not (d / "eval").exists()
    d = folder()
    recipe.remove_stale_outputs(d, ["extension.steps"], {}, {})
    assert left(d) == sorted(["playbook", "psi_step0", "delta_step0"])
    d = folder()
    recipe.remove_stale_outputs(d, ["mcts.iterations"], {}, {})
    assert left(d) == sorted(names) and not (d / "eval").exists()
    d = folder()
    recipe.remove_stale_outputs(d, ["playbook.steps"], {}, {})
    assert left(d) == []
    d = folder()
    assert recipe.remove_stale_outputs(d, ["scenarios.chains"], {}, {}) == [] and (d / "eval").exists()


def test_plan_recipe_force_removes_only_what_a_change_makes_stale(tmp_path):
    from torchrl_playbook.pipeline.plan import SELECTOR_INPUTS, remove_stale_plan_outputs

    def folder():
        (tmp_path / "checkpoints").mkdir(exist_ok=True)
        (tmp_path / "eval").mkdir(exist_ok=True)
        for n in ("playbook", "psi", "gcbc", "delta"):
            (tmp_path / "checkpoints" / f"{n}.pt").write_text("x")
        for name in SELECTOR_INPUTS:
            (tmp_path / "eval" / f"{name}_k3.json").write_text("{}")
        (tmp_path / "eval" / "mcts_k2.json.partial.pt").write_text("x")
        return tmp_path

    def left(forced, old=None, new=None):
        remove_stale_plan_outputs(folder(), forced, old or {}, new or {})
        ckpts = sorted(p.stem for p in (tmp_path / "checkpoints").glob("*.pt"))
        evals = sorted(p.name.split("_k")[0] for p in (tmp_path / "eval").glob("*")) if (tmp_path / "eval").exists() else []
        return ckpts, evals

    every = ["delta", "gcbc", "playbook", "psi"]
    assert left(["scenarios.chains"]) == (every, sorted([*SELECTOR_INPUTS, "mcts"]))  # kept per chain length
    assert left(["scenarios.scenarios"]) == (every, sorted([*SELECTOR_INPUTS, "mcts"]))  # extended or cut
    assert left(["scenarios.budget_per_subtask"]) == (every, [])
    assert left(["playbook.steps"]) == ([], [])
    assert left(["psi.steps"]) == (["delta", "gcbc", "playbook"], ["gcbc", "gcbc_sample"])
    assert left(["delta.steps"]) == (["gcbc", "playbook", "psi"],
                                     ["gcbc", "gcbc_sample", "psi_bcq", "psi_greedy", "psi_policy"])
    assert left(["bcq_threshold"]) == (every, ["beam", "gcbc", "gcbc_sample", "mcts", "mcts", "psi_greedy", "psi_policy"])
    assert left(["mcts.iterations"]) == (every, ["beam", "gcbc", "gcbc_sample", "psi_bcq", "psi_greedy", "psi_policy"])
    guided = ["beam", "mcts", "psi_bcq", "psi_greedy", "psi_policy"]
    assert left(["gcbc.steps"]) == (["delta", "playbook", "psi"], sorted(guided + ["mcts"]))
    # beam search guided by GCBC (its proposal) reads it: a GCBC change stales it too
    assert left(["gcbc.steps"], {"beam.proposal": "delta"}, {"beam.proposal": "policy"}) == (
        ["delta", "playbook", "psi"], ["mcts", "mcts", "psi_bcq", "psi_greedy", "psi_policy"])


def test_a_plan_folder_recorded_before_beam_roots_is_stale_under_the_new_default(tmp_path):
    """Beam search gained ``roots`` (the search's starting copies) with a default that changes its plans; a folder
    recorded without the field ran with one root, so the new default is a change there (--force stales the beam
    evaluations only) and ``--beam.roots 1`` is not."""
    from torchrl_playbook.config import PlanConfig, RunConfig, replace
    from torchrl_playbook.io import ConfigMismatchError
    from torchrl_playbook.pipeline import open_run
    from torchrl_playbook.pipeline.plan import remove_stale_plan_outputs

    def run(changes=None, force=False):
        cfg = replace(PlanConfig(run=RunConfig(run_dir=str(tmp_path), force=force)), changes or {})
        opened = open_run(cfg, "plan", cfg.seed, cfg.run, on_force=remove_stale_plan_outputs)
        opened.record_config()

    run()
    recorded = json.loads((tmp_path / "config.json").read_text())
    del recorded["beam"]["roots"]
    (tmp_path / "config.json").write_text(json.dumps(recorded))
    (tmp_path / "eval").mkdir()
    for name in ("beam_k3.json", "gcbc_k3.json"):
        (tmp_path / "eval" / name).write_text("{}")
    run({"beam": {"roots": 1}})  # what the folder ran with
    with pytest.raises(ConfigMismatchError, match=r"--beam.roots: '<absent>' -> None"):
        run()
    run(force=True)
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["gcbc_k3.json"]
    assert json.loads((tmp_path / "config.json").read_text())["beam"]["roots"] is None


def test_scenarios_evaluated_in_two_worker_processes_equal_one_process(tmp_path):
    """Beam search guided by Playbook+GCBC (it draws from torch's RNG through Delta and the proposals) on 3
    scenarios: two spawned worker processes, each with its own env and a pickled copy of the playbook, Psi, Delta
    and GCBC, give every outcome and play of a one-process evaluation at the same thread count; another evaluation
    seed gives other plays, so the equality is not that of a policy that draws nothing. torch's generator is left
    as one process leaves it."""
    import pickle

    from torchrl_playbook.modules import Playbook, PlaybookConfig
    from torchrl_playbook.modules.policy import PlayBC
    from torchrl_playbook.objectives.psi import Psi, PsiConfig
    from torchrl_playbook.pipeline import SelectorPolicy
    from torchrl_playbook.planning import PsiGreedy, evaluate_scenarios, make_scenarios
    from torchrl_playbook.planning.beam import BeamConfig, BeamSearchPlanner
    from torchrl_playbook.planning.delta import Delta, DeltaConfig
    from torchrl_playbook.planning.scenarios import evaluation_seed

    torch.manual_seed(0)
    scenarios = make_scenarios(1, 3, progress=False)
    D, N = scenarios.scenarios[0].goal.shape[-1], 4
    pb = Playbook(PlaybookConfig(obs_dim=D, action_dim=7, horizon=2, num_plays=N, num_primitives=2)).eval()
    psi = Psi(D, N, PsiConfig(hidden=16, depth=1), normalizer=pb.normalizer).eval()
    copy = pickle.loads(pickle.dumps(psi))  # TorchRL's loss does not pickle: Psi rebuilds from its state
    x, g = torch.randn(5, D), torch.randn(5, D)
    assert torch.equal(copy.q_values(x, g), psi.q_values(x, g)) and not copy.training
    delta = Delta.fit(torch.randn(200, D), N, DeltaConfig(layers=1, heads=1, embed=16, bins=4, transitions=4)).eval()
    gcbc = PlayBC(D, N, goal_dim=D, hidden=16, normalizer=pb.normalizer).eval()
    beam = BeamSearchPlanner(delta, PsiGreedy(psi).q_values, BeamConfig(width=4, horizon=2, proposal="policy"),
                             policy=gcbc.goal_logits)
    make_policy = SelectorPolicy(pb, beam)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        def evaluate(name, seed, workers):
            torch.manual_seed(workers)  # what the evaluation's last scenario overwrites
            summary = evaluate_scenarios(make_policy, scenarios, budget_per_subtask=4, out=tmp_path / f"{name}.json",
                                         progress=False, seed=seed, workers=workers, threads=1)
            return summary, torch.get_rng_state()

        seed = evaluation_seed(0, "beam", 1)
        (one, one_rng), (two, two_rng) = evaluate("one", seed, 1), evaluate("two", seed, 2)
        other, _ = evaluate("other", evaluation_seed(1, "beam", 1), 1)
    finally:
        torch.set_num_threads(threads)
    assert two == one and len(one["results"]) == 3 and all(len(r["plays"]) == 4 for r in one["results"])
    assert torch.equal(two_rng, one_rng)  # what a run draws after its evaluation (extend_play_table's next step)
    assert [r["plays"] for r in other["results"]] != [r["plays"] for r in one["results"]]
    with pytest.raises(ValueError, match="workers > 1 needs an evaluation seed"):
        evaluate_scenarios(make_policy, scenarios, budget_per_subtask=4, progress=False, workers=2)
    # workers that cannot build their policy end the evaluation with an error, not an endless restart
    from concurrent.futures.process import BrokenProcessPool

    with pytest.raises(BrokenProcessPool):
        evaluate_scenarios(SelectorPolicy(None, None), scenarios, budget_per_subtask=4, progress=False, seed=seed,
                           workers=2, threads=1)


def test_raw_action_baselines_evaluate_in_worker_processes(tmp_path):
    """benchmarks/play_table.py's raw-action columns in evaluation workers: GC-IQL's value as a plain module
    (:class:`GoalValue`) gives the values of the parameters the loss trains; a GC baseline's ``make_policy`` acts
    as the trained actor, and TT+IQL's, after the ``torch.save`` / ``torch.load`` round trip the workers receive
    it through, as the original; TT+IQL's evaluation in two worker processes equals one process's. The baselines
    are untrained, their parameters moved in place as training moves them."""
    import io
    from types import SimpleNamespace

    from tensordict import TensorDict

    from torchrl_playbook.baselines import BaselineConfig, action_spec, make_baseline
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.pipeline import BaselinePolicy, GoalValue, TTIQLPolicy
    from torchrl_playbook.pipeline.plan import GoalConditionedActor, _goal_view
    from torchrl_playbook.planning import evaluate_scenarios, make_scenarios
    from torchrl_playbook.planning.delta import DeltaConfig
    from torchrl_playbook.planning.scenarios import evaluation_seed
    from torchrl_playbook.planning.trajectory import TrajectoryModel, TTPlanConfig

    def round_trip(obj):  # how evaluate_scenarios sends make_policy to its workers
        buffer = io.BytesIO()
        torch.save(obj, buffer)
        buffer.seek(0)
        return torch.load(buffer, weights_only=False)

    torch.manual_seed(0)
    root = Path(__file__).resolve().parents[1]
    demos = load_demonstrations(root / "datasets" / "PlayTable-v1.h5", scratch_dir=tmp_path / "rb")
    view, D, spec = _goal_view(demos), demos.obs_dim, action_spec(demos.action_dim)
    iql = make_baseline("iql", BaselineConfig(hidden=16, depth=1), view, spec)
    bc = make_baseline("bc", BaselineConfig(hidden=16, depth=1), view, spec)
    s, g = torch.randn(6, D), torch.randn(6, D)
    td = TensorDict(observation=torch.cat([s, g], -1), batch_size=[6])
    with iql.loss.value_network_params.to_module(iql.loss.value_network):
        before = iql.loss.value_network(td.clone()).get("state_value").squeeze(-1)
    with torch.no_grad():
        for p in iql.loss.value_network_params.values(True, True):
            p.add_(torch.randn_like(p))
        for p in bc.actor.parameters():
            p.add_(torch.randn_like(p))
    with iql.loss.value_network_params.to_module(iql.loss.value_network):
        trained = iql.loss.value_network(td.clone()).get("state_value").squeeze(-1)
    value = GoalValue(iql)
    assert torch.allclose(value(s, g), trained) and not torch.allclose(trained, before)
    assert torch.equal(round_trip(value)(s, g), value(s, g))

    env = SimpleNamespace(action_spec=spec)
    obs = TensorDict(observation=s[:1], goal=g[:1], batch_size=[1])
    make_policy = BaselinePolicy(bc, demos)
    acted = GoalConditionedActor(bc.actor.eval())(obs.clone())["action"]
    assert torch.equal(round_trip(make_policy)(env)(obs.clone())["action"], acted)
    assert torch.equal(make_policy(env)(obs.clone())["action"], acted)

    model = TrajectoryModel.fit(torch.randn(200, D), torch.rand(200, 7) * 2 - 1,
                                DeltaConfig(layers=1, heads=1, embed=16, bins=4, transitions=4)).eval()
    tt = TTIQLPolicy(model, iql, TTPlanConfig(width=4, expansion=2, horizon=3, replan_every=3))
    torch.manual_seed(1)
    planned = tt(env)(obs.clone())["action"]
    torch.manual_seed(1)
    assert torch.equal(round_trip(tt)(env)(obs.clone())["action"], planned)
    scenarios = make_scenarios(1, 2, progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seed = evaluation_seed(0, "tt_iql", 1)
        one, two = (evaluate_scenarios(tt, scenarios, budget_per_subtask=4, progress=False, seed=seed, workers=w,
                                       threads=1, obs_pad_to=D) for w in (1, 2))
    finally:
        torch.set_num_threads(threads)
    assert two == one and len(one["results"]) == 2


def test_the_play_table_extension_loads_the_episodes_asked_for_from_a_fuller_file(tmp_path, monkeypatch):
    """A step's file may hold more play than ``--episodes`` asks for (it is accepted); the recipe and the benchmarks
    reading its folder train on the first ``--episodes`` of it, as its config.json says (they used to load all)."""
    import importlib.util
    import sys

    from torchrl_playbook.config import RunConfig
    from torchrl_playbook.envs.play_table import step_file
    from torchrl_playbook.pipeline.extend import read_play_table_data

    root = Path(__file__).resolve().parents[1]
    steps = ("push_a,pull_b,stack_c", "push_a,pull_b,stack_c,press_button")
    meta = json.loads((root / "datasets" / "PlayTable-v1.json").read_text())  # 400 episodes over the four
    for step in steps:  # the shipped play, its record saying each step's sub-tasks
        path = step_file(tmp_path / "data", step)
        path.parent.mkdir(exist_ok=True)
        path.symlink_to(root / "datasets" / "PlayTable-v1.h5")
        generator = dict(meta["generator"], subtasks=step.split(","))
        path.with_suffix(".json").write_text(json.dumps(dict(meta, generator=generator)))
    spec = importlib.util.spec_from_file_location("extend_play_table", root / "recipes" / "extend_play_table.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe
    spec.loader.exec_module(recipe)
    loaded = []
    recipe_load = recipe.load_data
    monkeypatch.setattr(recipe, "load_data", lambda *a, **k: loaded.append(recipe_load(*a, **k)) or loaded[-1])
    monkeypatch.setattr(recipe, "make_scenarios", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    cfg = recipe.ExtendPlanConfig(steps=steps, episodes=(7, 3), data_dir=str(tmp_path / "data"),
                                  run=RunConfig(run_dir=str(tmp_path / "run"), progress=False))
    with pytest.raises(KeyboardInterrupt):  # stopped once the data is loaded and the config recorded
        recipe.main(cfg)
    assert [d.num_episodes for d in loaded] == [7, 3]
    _, _, demos = read_play_table_data(tmp_path / "run", tmp_path / "scratch")
    assert [d.num_episodes for d in demos] == [7, 3]


def test_the_normalized_reward_is_one_at_the_goal_and_the_gpu_simulator_is_refused():
    """ManiSkill's normalized dense reward reaches 1 at success whatever the goal's size (it was divided by the four
    sub-tasks); the GPU simulator, whose lamp path has not run, is refused by name."""
    import gymnasium as gym

    env = ManiSkillEnv("PlayTable-v1")
    try:
        base = env.unwrapped
        base.reset(seed=0, options={"goal": ["push_a", "pull_b"]})
        base.conditions = lambda: torch.ones(1, len(SUBTASKS), dtype=torch.bool)  # every sub-task holds
        reward = base.compute_normalized_dense_reward(None, None, base.evaluate())
        assert torch.allclose(reward, torch.ones(1)) and bool(base.evaluate()["success"])
    finally:
        env.close()
    with pytest.raises(NotImplementedError, match="CPU simulator only .*num_envs=2"):
        gym.make("PlayTable-v1", num_envs=2)


def test_a_recorded_play_strategy_replays_as_its_plan():
    """An episode's recorded strategy (``push_a>press_button``) given back to the play expert is its plan (it used to
    be ignored for a plan of the expert's own drawing)."""
    env = ManiSkillEnv("PlayTable-v1")
    try:
        for seed in range(3):
            own = PlayTableExpert(env.unwrapped, np.random.default_rng(seed))
            expert = PlayTableExpert(env.unwrapped, np.random.default_rng(seed), strategy="push_a>press_button")
            assert expert.todo == ["push_a", "press_button"] and expert.strategy == "push_a>press_button"
            # the seed's other draws are the ones its own episode made (a recording replays with its seed)
            assert (expert.noise, expert.sides, expert.sweep_speed) == (own.noise, own.sides, own.sweep_speed)
            drawn = PlayTableExpert(env.unwrapped, np.random.default_rng(seed), strategy="play")  # its listed name
            assert drawn.strategy == own.strategy
        with pytest.raises(ValueError, match="unknown PlayTable-v1 sub-tasks \\['lift'\\]"):
            PlayTableExpert(env.unwrapped, np.random.default_rng(0), strategy="push_a>lift")
    finally:
        env.close()
