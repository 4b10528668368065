"""Generator -> ManiSkill trajectory file -> TorchRL replay buffer, with real files on disk."""
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchrl_playbook.data import TrajectoryFileError, iter_episodes, load_demonstrations
from torchrl_playbook.data.trajectories import write_episode

from conftest import ROOT


def _write(path, episodes, env_id="PushCube-v1"):
    with h5py.File(path, "w") as h5:
        for i, ep in enumerate(episodes):
            write_episode(h5, i, ep)
    path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": env_id}, "episodes": []}))
    return path


def _episode(T, obs_dim=5, act_dim=7, seed=0):
    rng = np.random.default_rng(seed)
    success = np.zeros(T, bool)
    success[-2:] = True
    return dict(
        obs=rng.normal(size=(T + 1, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(T, act_dim)).astype(np.float32),
        rewards=rng.uniform(size=T).astype(np.float32),
        terminated=success.copy(),
        truncated=np.eye(1, T, T - 1, dtype=bool)[0],
        success=success,
    )


def test_generator_writes_maniskill_format(push_demos):
    meta = json.loads(push_demos.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == "PushCube-v1"
    assert meta["env_info"]["env_kwargs"]["control_mode"] == "pd_ee_delta_pose"
    assert len(meta["episodes"]) == 6
    with h5py.File(push_demos) as h5:
        assert sorted(h5.keys()) == [f"traj_{i}" for i in range(6)]
        for i, ep in enumerate(meta["episodes"]):
            g = h5[f"traj_{i}"]
            T = ep["elapsed_steps"]
            assert g["actions"].shape == (T, 7) and g["obs"].shape == (T + 1, 35)
            assert g["success"][()].any() == ep["info"]["success"]
            assert ep["strategy"] in ("over", "left", "right")
            assert (np.abs(g["actions"][()]) <= 1).all()


def test_generator_episode_replays_in_maniskill(push_demos):
    """The recorded seed and actions reproduce the recorded observations in a fresh ManiSkill env."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    meta = json.loads(push_demos.with_suffix(".json").read_text())
    ep = next(iter_episodes(push_demos))
    env = gym.make("PushCube-v1", obs_mode="state", control_mode="pd_ee_delta_pose", sim_backend="physx_cpu",
                   render_backend="cpu")
    obs, _ = env.reset(seed=meta["episodes"][0]["episode_seed"])
    np.testing.assert_allclose(obs[0].numpy(), ep.obs[0], atol=1e-5)
    for t in range(5):
        obs, *_ = env.step(torch.from_numpy(ep.actions[t])[None])
        np.testing.assert_allclose(obs[0].numpy(), ep.obs[t + 1], atol=1e-4)
    env.close()


def test_round_trip_values(push_demos, tmp_path):
    data = load_demonstrations(push_demos, scratch_dir=tmp_path / "rb")
    stored = data.storage[: data.num_steps]
    row = 0
    for k, ep in enumerate(iter_episodes(push_demos)):
        T = len(ep)
        sl = slice(row, row + T)
        assert torch.equal(stored["observation"][sl], torch.from_numpy(ep.obs[:-1]))
        assert torch.equal(stored["next", "observation"][sl], torch.from_numpy(ep.obs[1:]))
        assert torch.equal(stored["action"][sl], torch.from_numpy(ep.actions))
        assert torch.equal(stored["next", "reward"][sl, 0], torch.from_numpy(ep.rewards))
        assert torch.equal(stored["next", "success"][sl, 0], torch.from_numpy(ep.success))
        assert (stored["episode"][sl] == k).all() and stored["next", "done"][row + T - 1]
        row += T
    assert row == data.num_steps
    # the storage really is on disk, memory-mapped
    assert any(p.stat().st_size > 0 for p in (tmp_path / "rb").rglob("*.memmap"))


def test_windows_stay_inside_episodes(tmp_path):
    lengths = [12, 15, 10, 30]
    path = _write(tmp_path / "d.h5", [_episode(T, seed=i) for i, T in enumerate(lengths)])
    data = load_demonstrations(path, min_length=10)
    H = 10
    rb = data.window_buffer(H, batch_size=64)
    full = data.storage[: data.num_steps]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    for _ in range(20):
        w = rb.sample()
        assert w["action"].shape == (64, H, 7)
        for i in range(64):
            ep, t = int(w["episode"][i]), int(w["step_count"][i])
            assert t + H <= lengths[ep]
            row = starts[ep] + t
            assert torch.equal(w["observation"][i], full["observation"][row])
            assert torch.equal(w["action"][i], full["action"][row : row + H])
            # s_{t+H} is the observation H steps later, inside the same episode
            assert torch.equal(w["next", "observation"][i], full["next", "observation"][row + H - 1])
    # the 10-step episode (id 2) fits exactly one window, starting at 0
    seen = set()
    for _ in range(30):
        w = rb.sample()
        seen |= {int(t) for e, t in zip(w["episode"], w["step_count"]) if int(e) == 2}
    assert seen == {0}


def test_padding_tasks_and_stats(tmp_path):
    a = _write(tmp_path / "a.h5", [_episode(10, obs_dim=4, seed=1), _episode(11, obs_dim=4, seed=2)], "PushCube-v1")
    b = _write(tmp_path / "b.h5", [_episode(12, obs_dim=6, seed=3)], "LiftPegUpright-v1")
    data = load_demonstrations([a, b], obs_pad_to=8)
    assert data.tasks == ["PushCube-v1", "LiftPegUpright-v1"] and data.obs_dim == 8
    stored = data.storage[: data.num_steps]
    assert stored["task"].tolist() == [0] * 21 + [1] * 12
    assert (stored["observation"][:21, 4:] == 0).all() and (stored["observation"][21:, 6:] == 0).all()
    obs = stored["observation"].double()
    torch.testing.assert_close(data.obs_loc.double(), obs.mean(0), atol=1e-5, rtol=0)
    std = obs.std(0, unbiased=False)
    std[std < 1e-6] = 1.0
    torch.testing.assert_close(data.obs_scale.double(), std, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(data.action_loc.double(), stored["action"].double().mean(0), atol=1e-5, rtol=0)
    with pytest.raises(TrajectoryFileError, match="not among"):
        load_demonstrations([a, b], tasks=["PushCube-v1"])


@pytest.mark.parametrize(
    "case, match",
    [
        ("missing", "no such demonstration file"),
        ("corrupt", "not a readable HDF5"),
        ("no_actions", "missing key 'actions'"),
        ("action_dim", "dimension 6, but the run acts with 7"),
        ("nan", "NaN or inf"),
        ("short", "fewer than the window of 10"),
        ("obs_len", "expected \\[T\\+1"),
    ],
)
def test_bad_input_errors_name_file_and_key(tmp_path, case, match):
    path = tmp_path / f"{case}.h5"
    if case == "corrupt":
        path.write_bytes(b"\x89HDF\r\n\x1a\n" + os.urandom(256))
    elif case == "no_actions":
        with h5py.File(path, "w") as h5:
            h5.create_group("traj_0").create_dataset("obs", data=np.zeros((3, 4)))
    elif case == "action_dim":
        _write(path, [_episode(12, act_dim=6)])
    elif case == "nan":
        ep = _episode(12)
        ep["obs"][3, 1] = np.nan
        _write(path, [ep])
    elif case == "short":
        _write(path, [_episode(12), _episode(4, seed=1)])
    elif case == "obs_len":
        ep = _episode(12)
        ep["obs"] = ep["obs"][:-1]
        _write(path, [ep])
    with pytest.raises(TrajectoryFileError, match=match) as err:
        load_demonstrations(path, action_dim=7, min_length=10)
    assert str(path) in str(err.value)
    if case in ("no_actions", "nan", "short", "obs_len"):
        assert "traj_" in str(err.value)


def test_drop_short(tmp_path):
    path = _write(tmp_path / "s.h5", [_episode(12), _episode(4, seed=1), _episode(11, seed=2)])
    data = load_demonstrations(path, min_length=10, drop_short=True)
    assert data.num_episodes == 2 and data.num_steps == 23
    # each stored episode still names its source: traj_1 was dropped
    assert data.episode_sources.tolist() == [[0, 0], [0, 2]]


@pytest.mark.slow
def test_generator_resumes_after_kill(tmp_path):
    out = tmp_path / "push.h5"
    cmd = [sys.executable, "-m", "torchrl_playbook.data.collect", "--task", "PushCube-v1", "--episodes", "500",
           "--out", str(out), "--workers", "1", "--seed", "5"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    parts = tmp_path / "push.h5.parts"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(parts.glob("attempt_*.npz"))) < 3:
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = sorted(p.name for p in parts.glob("attempt_*.npz"))
    assert len(kept) >= 3 and not out.exists()
    before = {name: np.load(parts / name)["actions"] for name in kept[:3]}

    from torchrl_playbook.data.collect import collect

    stats = collect("PushCube-v1", 3, out, workers=1, seed=5)
    assert stats["resumed_attempts"] >= 3 and stats["episodes"] == 3
    eps = list(iter_episodes(out))
    for ep, name in zip(eps, kept[:3]):  # the merged file holds exactly what the killed run wrote
        np.testing.assert_array_equal(ep.actions, before[name])
    assert not parts.exists()


def test_exact_attempt_does_not_depend_on_earlier_episodes():
    """With the scene rebuilt, an attempt after another equals the same attempt in a fresh env.

    Without the rebuild this pair differs with mani-skill 3.0.1 on the CPU (seed 1000005 run after 1000000 takes
    another trajectory than in a fresh env), which is why ``collect(exact=True)`` exists.
    """
    from torchrl_playbook.data.collect import _make_env, run_episode

    fresh = _make_env("PushCube-v1", exact=True)
    try:
        alone = run_episode(fresh, "PushCube-v1", 1000005, 50, 5)
    finally:
        fresh.close()
    env = _make_env("PushCube-v1", exact=True)
    try:
        run_episode(env, "PushCube-v1", 1000000, 50, 5)
        after = run_episode(env, "PushCube-v1", 1000005, 50, 5)
    finally:
        env.close()
    for key in ("obs", "actions", "rewards", "success"):
        np.testing.assert_array_equal(after[key], alone[key], err_msg=key)


@pytest.mark.slow
def test_exact_file_does_not_depend_on_worker_count(tmp_path):
    """Seeds 1,000,006+: without ``exact`` the 5th episode differs between 1 and 2 workers (mani-skill 3.0.1)."""
    from torchrl_playbook.data.collect import collect

    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.h5"
        stats = collect("PushCube-v1", 6, out, workers=workers, seed=1000006, exact=True)
        assert stats["workers"] == workers
        assert json.loads(out.with_suffix(".json").read_text())["generator"]["exact"] is True
        outs.append(list(iter_episodes(out)))
    assert len(outs[0]) == len(outs[1]) == 6
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)


SHIPPED = ["PushCube-v1", "LiftPegUpright-v1"]  # the main job's files
EPISODES = {"PushCube-v1": 1000, "LiftPegUpright-v1": 1000, "PullCube-v1": 500, "PokeCube-v1": 500}


@pytest.mark.parametrize("task", list(EPISODES))
def test_shipped_data(task, tmp_path):
    path = ROOT / "datasets" / f"{task}.h5"
    meta = json.loads(path.with_suffix(".json").read_text())
    data = load_demonstrations(path, min_length=10, action_dim=7, scratch_dir=tmp_path)
    assert data.num_episodes == len(meta["episodes"]) == EPISODES[task] and meta["generator"]["exact"]
    recorded = np.mean([e["info"]["success"] for e in meta["episodes"]])
    assert data.success_rate() == pytest.approx(recorded, abs=1e-6)
    assert data.success_rate() >= 0.95
    gen = meta["generator"]
    assert gen["kept_success_rate"] == pytest.approx(recorded)
    strategies = {e["strategy"] for e in meta["episodes"]}
    assert len(strategies) >= 2 and strategies == set(gen["per_strategy"])


@pytest.mark.parametrize("task", ["PushCube-v1", "PullCube-v1", "LiftPegUpright-v1", "PokeCube-v1"])
def test_every_expert_strategy_solves_its_task(task):
    """Each scripted strategy reaches success on at least one of three fixed seeds (real ManiSkill, CPU)."""
    from torchrl_playbook.data.collect import _make_env, run_episode
    from torchrl_playbook.data.experts import EXPERTS

    env = _make_env(task)
    try:
        for strategy in EXPERTS[task].strategies:
            outcomes = []
            for seed in range(3):
                ep = run_episode(env, task, seed, max_steps=50, hold_steps=0, strategy=strategy)
                assert ep["meta"]["strategy"] == strategy
                outcomes.append(ep["meta"]["success"])
            assert any(outcomes), (task, strategy, outcomes)
    finally:
        env.close()


def test_episode_fields_and_held_out_evaluation(tmp_path):
    """Per-episode JSON fields follow the stored episodes across files; evaluation episodes that start where the
    data started are counted (none for the shipped data, whose ManiSkill seeds start at 0)."""
    from torchrl_playbook.evaluation import episode_seeds
    from torchrl_playbook.config import EvalConfig
    from torchrl_playbook.evaluation import seen_initial_states

    files = [ROOT / "datasets" / f"{t}.h5" for t in SHIPPED]
    data = load_demonstrations(files, scratch_dir=tmp_path, max_episodes_per_file=40)
    metas = [json.loads(f.with_suffix(".json").read_text())["episodes"] for f in files]
    steps = data.storage[: data.num_steps]
    strategies = data.episode_field("strategy")
    assert len(strategies) == data.num_episodes == 80
    for (f, traj), s in zip(data.episode_sources.tolist(), strategies):
        assert s == next(e["strategy"] for e in metas[f] if e["episode_id"] == traj)
    # a stored episode's strategy belongs to the task of its rows
    lift = data.task_id("LiftPegUpright-v1")
    lift_eps = set(steps["episode"][steps["task"] == lift].tolist())
    assert {strategies[i] for i in lift_eps} <= {"far_end", "near_end"}
    seeds = data.episode_seeds("PushCube-v1")
    assert seeds == {e["episode_seed"] for e in metas[0][:40]}
    with pytest.raises(KeyError, match="Nope-v1"):
        data.episode_seeds("Nope-v1")
    base = 10**9
    assert episode_seeds(4, seed=2) == [base + 200_000, base + 200_001, base + 200_002, base + 200_003]
    assert episode_seeds(3, seed=0, num_envs=2) == [base, base, base + 1, base + 1]
    with pytest.raises(ValueError, match="-1"):
        episode_seeds(3, seed=-1)
    for seed in range(3):
        assert seen_initial_states(data, "PushCube-v1", EvalConfig(episodes=100, seed=seed)) == 0
    # a file made from the evaluation's seeds is caught
    for meta in data.metadata:
        for e in meta["episodes"]:
            e["episode_seed"] += base
    assert seen_initial_states(data, "PushCube-v1", EvalConfig(episodes=10, seed=0)) == len(
        {s + base for s in seeds} & set(episode_seeds(10)))
    assert seen_initial_states(data, "PushCube-v1", EvalConfig(episodes=10, seed=0)) >= 9


@pytest.mark.parametrize("meta, match", [
    (None, r"\.json: missing; it names the task"),
    (dict(env_info=dict(env_kwargs=dict(control_mode="pd_ee_delta_pose"))), "env_info.env_id is missing"),
    (dict(env_info=dict(env_id="NoSuchTask-v9")), "env_info.env_id 'NoSuchTask-v9' is not a registered ManiSkill"),
    (dict(env_info=dict(env_id="PushCube-v1", env_kwargs=dict(control_mode="pd_joint_pos"))),
     "control_mode is 'pd_joint_pos', but the run acts in 'pd_ee_delta_pose'; convert the file with "
     "python -m mani_skill.trajectory.replay_trajectory"),
    (dict(env_info=dict(env_id="PushCube-v1", env_kwargs=dict(obs_mode="rgbd"))), "obs_mode is 'rgbd'"),
])
def test_pipeline_checks_file_metadata_before_reading_episodes(tmp_path, meta, match):
    from torchrl_playbook.config import DataConfig
    from torchrl_playbook.pipeline import Run, load_data

    path = _write(tmp_path / "d.h5", [_episode(12)])
    if meta is None:
        path.with_suffix(".json").unlink()
    else:
        path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(TrajectoryFileError, match=match):
        load_data(DataConfig(files=(str(path),)), Run(tmp_path / "run"), horizon=10)
    assert not (tmp_path / "run" / "buffers").exists()  # refused before any episode was stored
    if "pd_joint_pos" in str(meta):  # a user who means it says so
        demos = load_data(DataConfig(files=(str(path),), ignore_control_mode=True), Run(tmp_path / "run"), 10)
        assert demos.tasks == ["PushCube-v1"]


def test_window_longer_than_every_episode_says_so(tmp_path, caplog):
    path = _write(tmp_path / "s.h5", [_episode(12), _episode(8, seed=1)])
    with pytest.raises(TrajectoryFileError, match="all 2 are shorter than 60 steps \\(the longest has 12\\)"):
        load_demonstrations(path, min_length=60, drop_short=True)
    with caplog.at_level(logging.INFO, logger="torchrl_playbook.data.buffer"):
        load_demonstrations(path, min_length=10, drop_short=True)
    assert "1 episodes dropped, shorter than 10 steps" in caplog.text


@pytest.mark.slow
@pytest.mark.parametrize("task", list(EPISODES))
def test_shipped_data_replays_in_maniskill(task, tmp_path):
    """ManiSkill's own replay tool reproduces the recorded success of the shipped episodes (a sample: the first
    20), so a user converting them to another control or observation mode with it keeps them all."""
    import shutil

    for suffix in (".h5", ".json"):
        shutil.copy(ROOT / "datasets" / f"{task}{suffix}", tmp_path / f"{task}{suffix}")
    out = subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path",
                          str(tmp_path / f"{task}.h5"), "--count", "20"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Replayed 20 episodes, 20/20=100.00%" in out.stdout + out.stderr, (out.stdout + out.stderr)[-500:]


@pytest.mark.slow
def test_exact_collection_resumed_over_a_gap_equals_an_uninterrupted_one(tmp_path):
    """A run killed while attempt 0 was still running leaves attempt 1 (and 2) on disk; the resumed run runs
    attempt 0 first, so its file is the uninterrupted run's, where resuming after the last attempt would have
    skipped attempt 0 and shifted every episode."""
    from torchrl_playbook.data import collect as collect_module
    from torchrl_playbook.envs.maniskill import max_episode_steps

    seed, task = 1000006, "PushCube-v1"
    whole = tmp_path / "whole.h5"
    collect_module.collect(task, 3, whole, workers=1, seed=seed, exact=True)
    stamp = whole.stat().st_mtime_ns  # the same command again: the finished file is kept, nothing re-simulated
    assert collect_module.collect(task, 3, whole, workers=1, seed=seed, exact=True)["episodes"] == 3
    assert whole.stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="already holds another collection .*episodes=3"):
        collect_module.collect(task, 4, whole, workers=1, seed=seed, exact=True)
    resumed = tmp_path / "resumed.h5"
    parts = Path(str(resumed) + ".parts")
    parts.mkdir()
    collect_module._worker_init(task, True)  # what the killed run's worker wrote, in this process
    try:
        for attempt in (1, 2):
            collect_module._worker_attempt((attempt, seed + attempt, str(parts), max_episode_steps(task), 5, None))
    finally:
        collect_module._WORKER.pop("env").close()
    stats = collect_module.collect(task, 3, resumed, workers=1, seed=seed, exact=True)
    assert stats["resumed_attempts"] == 2
    for a, b in zip(iter_episodes(whole), iter_episodes(resumed), strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.timeout(300)  # the failure this guards against is a hang
def test_collection_whose_workers_cannot_build_their_env_stops_with_an_error(tmp_path, monkeypatch):
    """A worker that fails to start ends the collection with an error naming the task, where a worker pool would
    restart it forever. The failure is real: SAPIEN, pointed at a Vulkan driver that does not exist (the workers
    inherit the environment), cannot build the scene."""
    from torchrl_playbook.data.collect import collect
    from torchrl_playbook.io import ConfigMismatchError

    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "no_driver.json"))
    out = tmp_path / "demos.h5"
    with pytest.raises(RuntimeError, match="PushCube-v1 collection worker stopped"):
        collect("PushCube-v1", 2, out, workers=2, seed=3)
    config = tmp_path / "demos.h5.parts" / "config.json"
    assert not out.exists() and config.exists()  # kept for a resume
    # parts recorded before --exact existed (no "exact" in their config) resume as exact=False, not refused
    recorded = json.loads(config.read_text())
    assert recorded.pop("exact") is False
    config.write_text(json.dumps(recorded))
    with pytest.raises(RuntimeError, match="PushCube-v1 collection worker stopped"):
        collect("PushCube-v1", 2, out, workers=2, seed=3)
    with pytest.raises(ConfigMismatchError, match="exact: '<absent>' -> True"):
        collect("PushCube-v1", 2, out, workers=2, seed=3, exact=True)


def test_a_finished_collection_over_some_sub_tasks_is_not_taken_for_one_over_all(tmp_path):
    """A finished file of play restricted to some sub-tasks is another collection than unrestricted play, either
    way round (the check used to accept a restricted file when no --subtasks was asked)."""
    import json
    import shutil

    from torchrl_playbook.data.collect import collect

    root = Path(__file__).resolve().parents[1]
    meta = json.loads((root / "datasets" / "PlayTable-v1.json").read_text())
    settings = {k: meta["generator"][k] for k in ("seed", "max_steps", "hold_steps", "exact", "keep_failed")}
    for name, subtasks in (("some", ["push_a"]), ("all", None)):
        shutil.copy(root / "datasets" / "PlayTable-v1.h5", tmp_path / f"{name}.h5")
        generator = dict(meta["generator"], **({"subtasks": subtasks} if subtasks else {}))
        (tmp_path / f"{name}.json").write_text(json.dumps(dict(meta, generator=generator)))
    asked = dict(settings, workers=1)
    assert collect("PlayTable-v1", 400, tmp_path / "all.h5", **asked)["episodes"] == 400  # the same: kept
    assert collect("PlayTable-v1", 400, tmp_path / "some.h5", subtasks=("push_a",), **asked)["episodes"] == 400
    with pytest.raises(FileExistsError, match="already holds another collection .*subtasks=\\['push_a'\\]"):
        collect("PlayTable-v1", 400, tmp_path / "some.h5", **asked)
    with pytest.raises(FileExistsError, match="already holds another collection .*subtasks=None"):
        collect("PlayTable-v1", 400, tmp_path / "all.h5", subtasks=("push_a",), **asked)
