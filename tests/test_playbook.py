"""PlaybookLoss, play BC, conversion, the acting policy and checkpoints, on small real data."""
import shutil

import pytest
import torch
from tensordict import TensorDict

from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.objectives import PlayBCLoss, PlaybookLoss

H, D, A = 4, 3, 2


def _batch(B=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(B, H, D, generator=g)
    mode = torch.randint(0, 2, (B,), generator=g) * 2 - 1
    actions = (0.8 * mode.float())[:, None, None].expand(B, H, A) + 0.05 * torch.randn(B, H, A, generator=g)
    return TensorDict({"observation": obs[:, 0], "action": actions, ("window", "observation"): obs,
                       ("next", "observation"): torch.rand(B, D, generator=g)}, batch_size=[B])


def _playbook(**kw):
    torch.manual_seed(0)
    cfg = dict(obs_dim=D, action_dim=A, horizon=H, num_plays=6, num_primitives=4, hidden=32, primitive_hidden=16,
               ib_hidden=16, action_latent_dim=4, state_latent_dim=4)
    cfg.update(kw)
    return Playbook(PlaybookConfig(**cfg))


def test_loss_terms_and_keys():
    loss = PlaybookLoss(_playbook().eval())  # eval: z^a is its mean, so encode() repeats the loss's play choice
    batch = _batch()
    out = loss(batch)
    assert {"loss_nll", "loss_codebook", "loss_commitment", "loss_ib", "loss_vae"} <= set(out.keys())
    # perplexity: exp of the entropy of the batch's play histogram
    p = torch.bincount(loss.encode(batch)["index"].reshape(-1), minlength=6).double()
    p = p[p > 0] / p.sum()
    torch.testing.assert_close(out["perplexity"].double(), torch.exp(-(p * p.log()).sum()), rtol=1e-5, atol=1e-6)
    loss.playbook.train()
    loss.set_keys(window_observation="obs_seq")
    b = _batch()
    b["obs_seq"] = b.pop("window")["observation"]
    assert torch.isfinite(loss(b)["loss_nll"])
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


@pytest.mark.parametrize("term", ["loss_nll", "loss_codebook", "loss_commitment", "loss_ib", "loss_vae"])
def test_each_term_decreases_alone(term):
    pb = _playbook()
    loss = PlaybookLoss(pb)
    batch = _batch()
    loss(batch)  # initializes the plays from the batch
    with torch.no_grad():  # move the plays off the batch so codebook/commitment start > 0
        pb.plays.free.add_(0.5 * torch.randn_like(pb.plays.free))
    opt = torch.optim.Adam(pb.parameters(), 3e-3)
    torch.manual_seed(1)
    first = float(loss(batch)[term].detach())
    for _ in range(60):
        value = loss(batch)[term]
        opt.zero_grad()
        value.backward()
        opt.step()
    torch.manual_seed(1)
    assert float(loss(batch)[term].detach()) < first - 0.05 * abs(first) - 1e-6


def test_gradient_isolation_of_vq_terms():
    pb = _playbook()
    loss = PlaybookLoss(pb)
    batch = _batch()
    out = loss(batch)
    out["loss_codebook"].backward(retain_graph=True)
    assert pb.plays.free.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in pb.embedding.parameters())
    pb.zero_grad()
    out["loss_commitment"].backward(retain_graph=True)
    assert pb.plays.free.grad is None or pb.plays.free.grad.abs().sum() == 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pb.embedding.parameters())
    pb.zero_grad()
    out["loss_vae"].backward()
    assert all(p.grad is None for p in pb.primitives.parameters())


def test_bimodal_playbook_keeps_both_modes_single_gaussian_averages():
    """Two action modes (+0.8 / -0.8) in the same states: Playbook+BC reproduces both, a Gaussian BC averages."""
    from torchrl_playbook.modules.policy import PlayBC, make_playbook_policy
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    pb = _playbook(num_plays=4, num_primitives=4)
    loss = PlaybookLoss(pb, c3=0.0, c4=0.0)
    opt = torch.optim.Adam(pb.parameters(), 3e-3)
    for i in range(300):
        batch = _batch(128, seed=i)
        out = loss(batch)
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    pb.eval()
    # convert: the play of each window, then play BC on (state, play)
    data = _batch(512, seed=10_000)
    plays = pb.embedding_module()(data.clone())["play_index"]
    mode = data["action"][:, 0, 0] > 0
    # the two modes land on different plays
    assert set(plays[mode].tolist()).isdisjoint(set(plays[~mode].tolist()))
    bc = PlayBC(D, 4, hidden=32)
    bc_loss = PlayBCLoss(bc.td_module())
    bc_opt = torch.optim.Adam(bc.parameters(), 3e-3)
    train = TensorDict(observation=data["observation"], play_index=plays, batch_size=[512])
    for _ in range(200):
        bc_opt.zero_grad()
        bc_loss(train)["loss_play_bc"].backward()
        bc_opt.step()
    policy = make_playbook_policy(pb, bc.td_module())
    states = TensorDict(observation=torch.rand(2000, D), batch_size=[2000])
    with set_exploration_type(ExplorationType.RANDOM):
        acts = policy(states.clone())["action"][:, 0]
    near_mode = ((acts - 0.8).abs() < 0.25) | ((acts + 0.8).abs() < 0.25)
    assert near_mode.float().mean() > 0.8
    assert 0.25 < (acts > 0).float().mean() < 0.75

    # a single Gaussian (one play, one primitive) fitted to the same data
    g = _playbook(num_plays=1, num_primitives=1)
    g_loss = PlaybookLoss(g, c3=0.0, c4=0.0)
    g_opt = torch.optim.Adam(g.parameters(), 3e-3)
    for i in range(400):
        out = g_loss(_batch(128, seed=i))
        g_opt.zero_grad()
        out["loss_nll"].backward()
        g_opt.step()
    g.eval()
    td = TensorDict(observation=torch.rand(2000, D), play_weights=torch.ones(2000, 1), batch_size=[2000])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mean_action = g.composite_actor()(td)["action"][:, 0]
    assert mean_action.abs().mean() < 0.3  # the average of the modes, which is neither
    assert (((mean_action - 0.8).abs() < 0.25) | ((mean_action + 0.8).abs() < 0.25)).float().mean() < 0.1


@pytest.mark.parametrize("stride, episodes, steps, last", [
    # windows at t = 0, 4 of the 9-step episode, 0, 4, 8 of the 12-step one; the 4-step one fits one
    (None, [0, 0, 1, 1, 1, 2], [0, 4, 0, 4, 8, 0], [False, True, False, False, True, True]),
    # overlapping: a window every 2 steps while a whole one still fits
    (2, [0, 0, 0, 1, 1, 1, 1, 1, 2], [0, 2, 4, 0, 2, 4, 6, 8, 0],
     [False, False, True, False, False, False, False, True, True]),
])
def test_conversion_one_play_per_window(tmp_path, stride, episodes, steps, last):
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.data.state_play import convert
    from test_data import _episode, _write

    lengths = [9, 12, 4]
    path = _write(tmp_path / "d.h5", [_episode(T, obs_dim=D, act_dim=A, seed=i) for i, T in enumerate(lengths)])
    demos = load_demonstrations(path, min_length=H, drop_short=True)
    pb = _playbook()
    pb.eval()
    sp = convert(pb, demos, scratch_dir=tmp_path / "sp", stride=stride)
    data = sp.storage[: sp.num_windows]
    assert data["episode"].tolist() == episodes
    assert data["step_count"].tolist() == steps
    assert data["next", "done"].reshape(-1).tolist() == last
    full = demos.storage[: demos.num_steps]
    starts = [0, 9, 21]
    for k in range(sp.num_windows):
        row = starts[int(data["episode"][k])] + int(data["step_count"][k])
        td = TensorDict(observation=full["observation"][row : row + 1], action=full["action"][row : row + H][None],
                        batch_size=[1])
        assert int(pb.embedding_module()(td)["play_index"]) == int(data["play_index"][k])
        assert torch.equal(data["next", "observation"][k], full["next", "observation"][row + H - 1])
    if stride is None:
        seq = sp.sequence_buffer(length=2, batch_size=1).sample()
        assert (seq["step_count"][1] - seq["step_count"][0]).item() == H
    else:
        with pytest.raises(ValueError, match="non-overlapping"):
            sp.sequence_buffer(length=2, batch_size=1)


def test_padded_sequences_hold_whole_short_episodes_and_their_last_state(tmp_path):
    """Episodes of 2 and 6 windows (9 and 24 steps) in sequences of 4: the short one comes whole, then the state
    it ended in, then padding; the long one as consecutive windows from a random start, all real."""
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.data.state_play import convert, padded_sequences
    from test_data import _episode, _write

    path = _write(tmp_path / "d.h5", [_episode(T, obs_dim=D, act_dim=A, seed=i) for i, T in enumerate([9, 24])])
    sp = convert(_playbook().eval(), load_demonstrations(path, min_length=H), scratch_dir=tmp_path / "sp")
    data = sp.storage[: sp.num_windows]
    assert data["episode"].tolist() == [0, 0] + [1] * 6
    batch = sp.sequence_buffer(length=4, batch_size=64, pad=True).sample()
    assert batch.shape == (64, 4)
    states, plays, state_real, play_real = padded_sequences(batch)
    short = batch["episode"][:, 0] == 0
    n = int(short.sum())
    assert 0 < n < 64  # both episodes sampled
    assert play_real[short].tolist() == [[True, True, False, False]] * n
    assert state_real[short].tolist() == [[True, True, True, False]] * n
    assert torch.equal(states[short][:, :2], data["observation"][:2].expand(n, 2, D))
    assert torch.equal(states[short][:, 2], data["next", "observation"][1].expand(n, D))
    assert torch.equal(plays[short][:, :2], data["play_index"][:2].expand(n, 2))
    assert state_real[~short].all() and play_real[~short].all()
    first = 2 + batch["step_count"][~short][:, 0] // H  # storage row of each long sequence's first window
    assert len(set(first.tolist())) > 1  # random starts
    rows = first.unsqueeze(1) + torch.arange(4)
    assert torch.equal(states[~short], data["observation"][rows]) and torch.equal(plays[~short], data["play_index"][rows])
    broken = batch.clone()
    broken["collector", "mask"][0] = torch.tensor([True, False, True, False])
    with pytest.raises(ValueError, match="real windows first"):
        padded_sequences(broken)


@pytest.mark.parametrize("stride", [0, H + 1])
def test_conversion_rejects_stride_outside_window(tmp_path, stride):
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.data.state_play import convert
    from test_data import _episode, _write

    demos = load_demonstrations(_write(tmp_path / "d.h5", [_episode(9, obs_dim=D, act_dim=A, seed=0)]), min_length=H)
    with pytest.raises(ValueError, match="stride must be in 1..horizon"):
        convert(_playbook(), demos, scratch_dir=tmp_path / "sp", stride=stride)


def _counting_selector():
    """A selector writing random ``play_logits``, and the list it appends to on every call."""
    from tensordict.nn import TensorDictModule

    calls = []

    def logits(obs):
        calls.append(1)
        return torch.randn(obs.shape[0], 6)

    return TensorDictModule(logits, ["observation"], ["play_logits"]), calls


def test_scheduler_holds_plays_for_h_steps():
    from torchrl_playbook.modules.policy import PlayScheduler

    pb = _playbook()
    selector, calls = _counting_selector()
    sched = PlayScheduler(selector, pb.plays, horizon=3)
    td = TensorDict(observation=torch.rand(2, D), batch_size=[2])
    seen = []
    for t in range(7):
        td = sched(td)
        seen.append(td["play_index"].clone())
        td = TensorDict(observation=torch.rand(2, D), play_index=td["next", "play_index"],
                        play_steps_left=td["next", "play_steps_left"], batch_size=[2])
    assert len(calls) == 3  # t = 0, 3, 6
    assert torch.equal(seen[0], seen[1]) and torch.equal(seen[1], seen[2])
    assert torch.equal(seen[3], seen[4]) and torch.equal(seen[4], seen[5])


def test_policy_replans_every_k_steps_when_asked():
    from torchrl_playbook.modules.policy import make_playbook_policy

    pb = _playbook()
    selector, calls = _counting_selector()
    with pytest.raises(ValueError, match="replan_every"):
        make_playbook_policy(pb, selector, replan_every=0)
    for replan_every, expected in ((None, 2), (2, 4)):  # H = 4: t = 0, 4 / t = 0, 2, 4, 6 over 7 steps
        calls.clear()
        policy = make_playbook_policy(pb, selector, replan_every=replan_every)
        td = TensorDict(observation=torch.rand(2, D), batch_size=[2])
        for _ in range(7):
            td = policy(td)
            assert td["action"].shape == (2, A)
            td = TensorDict(observation=torch.rand(2, D), play_index=td["next", "play_index"],
                            play_steps_left=td["next", "play_steps_left"], batch_size=[2])
        assert len(calls) == expected, replan_every


def test_play_bc_takes_task_and_goal_by_name():
    from torchrl_playbook.modules.policy import PlayBC

    torch.manual_seed(0)
    bc = PlayBC(D, 6, num_tasks=2, goal_dim=D, hidden=16)
    obs, goal = torch.rand(5, D), torch.rand(5, D)
    task = torch.tensor([1, 1, 1, 1, 1])
    logits = bc(obs, task=task, goal=goal)
    assert not torch.equal(logits, bc(obs, task=1 - task, goal=goal))  # the task input is used
    assert not torch.equal(logits, bc(obs, task=task, goal=goal.flip(0)))  # and the goal
    with pytest.raises(ValueError, match="task-conditioned"):
        bc(obs, goal=goal)
    out = bc.td_module()(TensorDict(observation=obs, task=task, goal=goal, batch_size=[5]))
    torch.testing.assert_close(out["play_logits"], logits)
    plain = PlayBC(D, 6, num_tasks=2, hidden=16)
    fixed = plain.td_module(task=1)(TensorDict(observation=obs, batch_size=[5]))  # a selector for one task
    torch.testing.assert_close(fixed["play_logits"], plain(obs, task=task))


@pytest.mark.skipif(not (shutil.which("c++") or shutil.which("g++")), reason="inductor builds C++: no compiler here")
def test_compiled_loss_equals_eager_and_falls_back():
    """PlaybookLoss(compile=True) runs its NLL term under torch.compile (inductor, a real C++ build): the same
    loss terms and gradients as the eager loss on the same batch, within float tolerance. A backend that fails
    leaves the eager path running, with the failure kept."""
    from torchrl_playbook.compiled import CompiledOrEager

    batch = _batch()
    eager_pb, compiled_pb = _playbook(), _playbook()
    eager, compiled = PlaybookLoss(eager_pb), PlaybookLoss(compiled_pb, compile=True)
    for loss in (eager, compiled):  # plays initialized from the batch, identically
        torch.manual_seed(3)
        loss(batch)
    values = {}
    for name, loss in (("eager", eager), ("compiled", compiled)):
        torch.manual_seed(4)
        out = loss(batch)
        out["loss_nll"].backward()
        values[name] = out
    assert compiled._nll.failed is None
    for term in ("loss_nll", "loss_codebook", "loss_commitment", "action_scale"):
        torch.testing.assert_close(values["compiled"][term], values["eager"][term], rtol=1e-5, atol=1e-6)
    for (name, p), q in zip(eager_pb.named_parameters(), compiled_pb.parameters()):
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-6, msg=name)

    # a copy compiles its own loss: changing the copy's primitives changes its NLL, not the original's
    import copy

    clone = copy.deepcopy(compiled)
    with torch.no_grad():
        for p in clone.playbook.primitives.parameters():
            p.mul_(0.5)
    torch.manual_seed(4)
    assert not torch.allclose(clone(batch)["loss_nll"], values["compiled"]["loss_nll"])

    def broken(gm, example_inputs):
        raise RuntimeError("no backend here")

    fn = CompiledOrEager(lambda x: x * 2, backend=broken)
    assert torch.equal(fn(torch.ones(3)), torch.full((3,), 2.0)) and isinstance(fn.failed, Exception)
    assert torch.equal(fn(torch.ones(2)), torch.full((2,), 2.0))  # eager from then on
