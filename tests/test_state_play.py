"""The data path behind every published number, checked against expectations computed here from the raw arrays:
ManiSkill-format files -> ``load_demonstrations`` (chunked, ``drop_short``) -> window / step buffers ->
``convert`` -> per-task state-play buffers and play histograms."""
import json

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

import torchrl_playbook.data.buffer as buffer_mod
from torchrl_playbook.data import load_demonstrations
from torchrl_playbook.data.state_play import convert
from torchrl_playbook.modules import Playbook, PlaybookConfig

H, D, A = 4, 3, 2
TASKS = ["PushCube-v1", "LiftPegUpright-v1"]
# per task: episode lengths (several not multiples of H) and the raw observation size (task 1 is zero-padded)
LENGTHS = {0: [9, 12, 4, 7], 1: [10, 5, 8]}
RAW_OBS = {0: D, 1: D - 1}


def _raw_episode(T, obs_dim, seed):
    rng = np.random.default_rng(seed)
    return dict(obs=rng.normal(size=(T + 1, obs_dim)).astype(np.float32),
                actions=rng.uniform(-1, 1, size=(T, A)).astype(np.float32),
                rewards=rng.uniform(size=T).astype(np.float32), success=np.arange(T) >= T - 2)


def _write(path, episodes, env_id):
    """A minimal ManiSkill trajectory file (``traj_<i>`` groups) and its JSON naming the task."""
    with h5py.File(path, "w") as h5:
        for i, ep in enumerate(episodes):
            g = h5.create_group(f"traj_{i}")
            for key, value in ep.items():
                g.create_dataset(key, data=value)
    path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": env_id}, "episodes": []}))
    return path


def _files(tmp_path, lengths=LENGTHS):
    """One file per task; returns the paths and, per task, the raw episodes in file order."""
    raw = {k: [_raw_episode(T, RAW_OBS[k], seed=10 * k + i) for i, T in enumerate(ls)] for k, ls in lengths.items()}
    paths = [_write(tmp_path / f"{TASKS[k]}.h5", raw[k], TASKS[k]) for k in sorted(raw)]
    return paths, raw


def _pad(obs):
    out = np.zeros((len(obs), D), np.float32)
    out[:, : obs.shape[1]] = obs
    return torch.from_numpy(out)


def _playbook(demos):
    """A tiny playbook whose plays sit on raw weights of the data's windows (so windows map to several plays), its
    embedding weights scaled up so that the play depends on the window's actions as well as its state."""
    torch.manual_seed(0)
    pb = Playbook(PlaybookConfig(obs_dim=D, action_dim=A, horizon=H, num_plays=6, num_primitives=4, hidden=32,
                                 primitive_hidden=16, ib_hidden=16, action_latent_dim=4, state_latent_dim=4))
    pb.set_normalization(demos.obs_loc, demos.obs_scale)
    data = demos.storage[: demos.num_steps]
    rows = torch.arange(0, demos.num_steps - H, 2)
    with torch.no_grad():
        for p in pb.embedding.parameters():
            p.mul_(4)  # at init, w barely moves with the actions (spread ~0.003)
        w = pb.embedding(pb.normalizer(data["observation"][rows]),
                         data["action"][rows[:, None] + torch.arange(H)])[0]
    pb.plays.init_from(w)
    return pb


def _expected_windows(raw, pb, stride):
    """Every window (task, episode, t) in storage order, with s_t, s_{t+H}, done and the play of the window computed
    one window at a time from the raw arrays."""
    pb.eval()
    embed = pb.embedding_module()
    cols = {k: [] for k in ("task", "episode", "step_count", "observation", "next_obs", "done", "play_index")}
    episode = 0
    for task in sorted(raw):
        for ep in raw[task]:
            T, obs = len(ep["actions"]), _pad(ep["obs"])
            starts = list(range(0, T - H + 1, stride or H))
            for t in starts:
                td = TensorDict(observation=obs[t : t + 1], action=torch.from_numpy(ep["actions"][t : t + H])[None],
                                batch_size=[1])
                with torch.no_grad():
                    cols["play_index"].append(int(embed(td)["play_index"]))
                cols["task"].append(task), cols["episode"].append(episode), cols["step_count"].append(t)
                cols["observation"].append(obs[t]), cols["next_obs"].append(obs[t + H])
                cols["done"].append(t == starts[-1])
            episode += 1
    return {k: torch.stack(v) if k in ("observation", "next_obs") else torch.tensor(v) for k, v in cols.items()}


@pytest.mark.parametrize("batch_size, stride", [(5, None), (7, None), (1, None), (5, 3)])
def test_convert_two_tasks_matches_raw_windows_and_default_batch(tmp_path, batch_size, stride):
    """Conversion in small batches (chunks spanning / ending at the task boundary) equals the default-batch
    conversion entry by entry, and both equal windows, tasks, states and plays computed here from the raw files."""
    paths, raw = _files(tmp_path)
    demos = load_demonstrations(paths, min_length=H, scratch_dir=tmp_path / "demos")
    pb = _playbook(demos)
    pb.train()
    small = convert(pb, demos, scratch_dir=tmp_path / "small", batch_size=batch_size, stride=stride)
    assert pb.training  # conversion restores the mode it found
    full = convert(pb, demos, scratch_dir=tmp_path / "full", stride=stride)
    exp = _expected_windows(raw, pb, stride)
    n = len(exp["episode"])
    assert small.num_windows == full.num_windows == n == len(small.storage) == len(full.storage)
    assert small.tasks == TASKS and small.num_plays == 6 and small.stride == stride
    a, b = small.storage[:n], full.storage[:n]
    for key in b.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert b["task"].tolist() == exp["task"].tolist()
    assert b["episode"].tolist() == exp["episode"].tolist()
    assert b["step_count"].tolist() == exp["step_count"].tolist()
    assert b["next", "done"].reshape(-1).tolist() == exp["done"].tolist()
    assert torch.equal(b["observation"], exp["observation"])
    assert torch.equal(b["next", "observation"], exp["next_obs"])
    assert b["play_index"].tolist() == exp["play_index"].tolist()
    assert len(set(exp["play_index"].tolist())) > 1  # the play check is not trivially satisfied
    low, high = full.state_range()  # over the raw windows' first and last states
    states = torch.cat([exp["observation"], exp["next_obs"]])
    assert torch.equal(low, states.min(0).values) and torch.equal(high, states.max(0).values)
    if stride is None:  # H = 4, lengths 9,12,4,7 | 10,5,8: 2+3+1+1 | 2+1+2 windows
        assert exp["task"].tolist() == [0] * 7 + [1] * 5


def test_per_task_buffers_and_histograms(tmp_path):
    """``buffer(task=i)`` samples exactly task i's entries (all of them reachable, values intact); an unknown or
    empty task raises; ``play_histogram`` equals a bincount of the stored plays, and per-task ones sum to the total."""
    paths, raw = _files(tmp_path)
    demos = load_demonstrations(paths, min_length=H, tasks=TASKS + ["PullCube-v1"],
                                scratch_dir=tmp_path / "demos")  # task 2 has no files
    sp = convert(_playbook(demos), demos, scratch_dir=tmp_path / "sp", batch_size=5)
    stored = sp.storage[: sp.num_windows]
    key_of = {(int(e), int(t)): i for i, (e, t) in enumerate(zip(stored["episode"], stored["step_count"]))}
    torch.manual_seed(0)
    for task in (0, 1):
        expected = {k for k, i in key_of.items() if int(stored["task"][i]) == task}
        assert expected and len(expected) < sp.num_windows
        rb, seen = sp.buffer(16, task=task), set()
        for _ in range(40):
            s = rb.sample()
            assert s.shape == (16,) and (s["task"] == task).all()
            for j in range(16):
                i = key_of[(int(s["episode"][j]), int(s["step_count"][j]))]
                assert torch.equal(s["observation"][j], stored["observation"][i])
                assert int(s["play_index"][j]) == int(stored["play_index"][i])
                seen.add((int(s["episode"][j]), int(s["step_count"][j])))
        assert seen == expected
    for task in (2, 7):
        with pytest.raises(ValueError, match="no state-play entries"):
            sp.buffer(16, task=task)
    hists = [sp.play_histogram(task) for task in range(3)]
    for task, h in enumerate(hists):
        plays = stored["play_index"][stored["task"] == task]
        assert torch.equal(h, torch.bincount(plays, minlength=sp.num_plays)) and len(h) == sp.num_plays
    assert int(hists[2].sum()) == 0
    total = sp.play_histogram()
    assert torch.equal(total, hists[0] + hists[1] + hists[2]) and int(total.sum()) == sp.num_windows
    assert torch.equal(total, torch.bincount(stored["play_index"], minlength=sp.num_plays))


def test_chunked_drop_short_storage_length_and_samplers(tmp_path, monkeypatch):
    """With short episodes dropped and several chunk flushes, the storage holds exactly the kept steps (equal to an
    unchunked load); window and step samplers reach every valid row and never a row at or past ``num_steps``."""
    lengths = {0: [9, 2, 12, 3, 4], 1: [10, 1, 7]}  # 2, 3 and 1 are dropped (min_length = H)
    paths, raw = _files(tmp_path, lengths)
    kept = [(task, ep) for task in (0, 1) for ep in raw[task] if len(ep["actions"]) >= H]
    kept_lengths = [len(ep["actions"]) for _, ep in kept]
    ref = load_demonstrations(paths, min_length=H, drop_short=True, scratch_dir=tmp_path / "ref")
    calls = []
    monkeypatch.setattr(buffer_mod, "_CHUNK_STEPS", 5)
    set_ = type(ref.storage).set
    monkeypatch.setattr(type(ref.storage), "set", lambda self, *a, **k: (calls.append(1), set_(self, *a, **k))[1])
    demos = load_demonstrations(paths, min_length=H, drop_short=True, scratch_dir=tmp_path / "chunked")
    assert len(calls) >= 4  # several flushes
    capacity = sum(sum(ls) for ls in lengths.values())
    assert demos.storage.max_size == capacity > demos.num_steps  # capacity is only an upper bound
    assert len(demos.storage) == demos.num_steps == ref.num_steps == sum(kept_lengths)
    assert demos.episode_lengths.tolist() == kept_lengths and demos.num_episodes == len(kept)
    assert demos.episode_sources.tolist() == [[0, 0], [0, 2], [0, 4], [1, 0], [1, 2]]
    data, ref_data = demos.storage[: demos.num_steps], ref.storage[: ref.num_steps]
    for key in ref_data.keys(True, True):
        assert torch.equal(data[key], ref_data[key]), key
    for name in ("obs_loc", "obs_scale", "action_loc", "action_scale"):
        assert torch.equal(getattr(demos, name), getattr(ref, name)), name
    # the independent expectation, from the raw arrays
    obs = torch.cat([_pad(ep["obs"][:-1]) for _, ep in kept])
    assert torch.equal(data["observation"], obs)
    assert torch.equal(data["next", "observation"], torch.cat([_pad(ep["obs"][1:]) for _, ep in kept]))
    assert torch.equal(data["action"], torch.cat([torch.from_numpy(ep["actions"]) for _, ep in kept]))
    assert data["task"].tolist() == [t for (t, _), T in zip(kept, kept_lengths) for _ in range(T)]
    assert data["episode"].tolist() == [e for e, T in enumerate(kept_lengths) for _ in range(T)]
    assert data["step_count"].tolist() == [s for T in kept_lengths for s in range(T)]
    # no terminated/truncated datasets in the files: terminated defaults to success, and every episode ends
    done = [bool(ep["success"][s]) or s == len(ep["actions"]) - 1 for _, ep in kept for s in range(len(ep["actions"]))]
    assert data["next", "done"].reshape(-1).tolist() == done
    row_of = {(int(e), int(s)): r for r, (e, s) in enumerate(zip(data["episode"], data["step_count"]))}
    assert (obs.abs().sum(-1) > 0).all()  # so an all-zero (unwritten) row can only come from past num_steps

    torch.manual_seed(0)
    wb, seen = demos.window_buffer(H, batch_size=32), set()
    for _ in range(60):
        w = wb.sample()
        for j in range(32):
            e, t = int(w["episode"][j]), int(w["step_count"][j])
            assert t + H <= kept_lengths[e]
            r = row_of[(e, t)]
            assert torch.equal(w["window", "observation"][j], obs[r : r + H])
            assert torch.equal(w["next", "observation"][j], data["next", "observation"][r + H - 1])
            assert int(w["task"][j]) == kept[e][0]
            seen.add((e, t))
    assert seen == {(e, t) for e, T in enumerate(kept_lengths) for t in range(T - H + 1)}
    sb, seen = demos.step_buffer(64), set()
    for _ in range(40):
        s = sb.sample()
        assert (s["observation"].abs().sum(-1) > 0).all()
        for j in range(64):
            r = row_of[(int(s["episode"][j]), int(s["step_count"][j]))]
            assert torch.equal(s["observation"][j], obs[r]) and torch.equal(s["action"][j], data["action"][r])
            seen.add(r)
    assert seen == set(range(demos.num_steps))


def test_second_conversion_into_the_same_folder_leaves_the_first_intact(tmp_path):
    """Converting into a folder that holds an earlier, smaller conversion writes files of the new size (no warning
    of a grown file) and does not rewrite the earlier storage's rows under it (its files were mapped, not shared)."""
    import warnings

    paths, raw = _files(tmp_path)
    one = load_demonstrations(paths[:1], min_length=H, scratch_dir=tmp_path / "one")
    both = load_demonstrations(paths, min_length=H, scratch_dir=tmp_path / "both")
    first = convert(_playbook(one), one, scratch_dir=tmp_path / "sp")
    before = first.storage[: first.num_windows].clone()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = convert(_playbook(both), both, scratch_dir=tmp_path / "sp")
    assert second.num_windows > first.num_windows
    after = first.storage[: first.num_windows]
    for key in before.keys(True, True):
        assert torch.equal(after[key], before[key]), key
    # the second conversion is whole: its task-1 windows (rows past the first storage's length) are there
    assert second.storage[: second.num_windows]["task"].tolist() == [0] * 7 + [1] * 5
