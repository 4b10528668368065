"""Continual play learning: extend() grows a trained playbook without changing what it learned."""
import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.modules.extend import extend, last_extension_parameters
from torchrl_playbook.modules.mcp import mcp_composite, product_composite
from torchrl_playbook.modules.playbook import _Product
from torchrl_playbook.objectives import PlaybookLoss
from torchrl_playbook.objectives.playbook import total_loss

from test_playbook import A, D, H, _batch  # noqa: E402  (one toy batch for the playbook's tests)


def _trained(steps=3, **kw):
    """A tiny playbook after a few training steps (plays placed on data, usage counted)."""
    torch.manual_seed(0)
    cfg = dict(obs_dim=D, action_dim=A, horizon=H, num_plays=6, num_primitives=4, hidden=32, primitive_hidden=16,
               ib_hidden=16, action_latent_dim=4, state_latent_dim=4)
    cfg.update(kw)
    pb = Playbook(PlaybookConfig(**cfg))
    loss = PlaybookLoss(pb)
    opt = torch.optim.Adam(pb.parameters(), 1e-2)
    for i in range(steps):
        value = total_loss(loss(_batch(seed=i)))
        opt.zero_grad()
        value.backward()
        opt.step()
    return pb


def _old_play_composites(pb, num_old_plays, obs):
    """loc, scale, prim_loc, prim_scale of the composite actor for plays 0..num_old_plays-1 on states ``obs``."""
    S = obs.shape[0]
    index = torch.arange(num_old_plays)[:, None].expand(num_old_plays, S)
    td = TensorDict(observation=obs.expand(num_old_plays, S, D), play_weights=pb.plays.weights_from_index(index),
                    batch_size=[num_old_plays, S])
    with torch.no_grad():
        pb.composite_actor().get_dist(td)
    return td["loc"], td["scale"], td["prim_loc"], td["prim_scale"]


def _snapshot(pb):
    return {n: p.detach().clone() for n, p in pb.named_parameters()}


# -- (1) an old play's composite is unchanged -------------------------------------------------------------------
def test_old_plays_composite_is_bit_identical_after_extend():
    pb = _trained()
    N, M = 6, 4
    obs = torch.rand(50, D, generator=torch.Generator().manual_seed(7))
    plays_before = pb.plays.plays.detach().clone()
    loc0, scale0, ploc0, pscale0 = _old_play_composites(pb, N, obs)
    extend(pb, 3, 2)
    plays = pb.plays.plays.detach()
    assert torch.equal(plays[:N, :M], plays_before) and torch.equal(plays[:N, M:], torch.zeros(N, 2))
    loc1, scale1, ploc1, pscale1 = _old_play_composites(pb, N, obs)
    assert torch.equal(ploc1[..., :M, :], ploc0) and torch.equal(pscale1[..., :M, :], pscale0)  # old heads
    assert torch.equal(loc1, loc0) and torch.equal(scale1, scale0)
    # the new plays do use the new primitives
    assert not torch.equal(_old_play_composites(pb, N + 3, obs)[0][N:], loc0[:3])


def test_additions_standardize_states_with_their_own_statistics():
    """The first task's statistics put these states ~500 std out; the growth sees them with its data's own."""
    pb = _trained()
    pb.set_normalization(torch.zeros(D), torch.full((D,), 0.01))
    obs = 3 + 5 * torch.rand(50, D, generator=torch.Generator().manual_seed(9))
    loc0, scale0, _, _ = _old_play_composites(pb, 6, obs)
    stats = obs.mean(0), obs.std(0)
    extend(pb, 3, 2, obs_stats=stats)
    loc1, scale1, _, _ = _old_play_composites(pb, 6, obs)
    assert torch.equal(loc1, loc0) and torch.equal(scale1, scale0)  # the old networks keep the old statistics
    x = pb.normalizer(obs)
    assert x.abs().max() > 250
    expected = (obs - stats[0]) / stats[1]
    for r in (pb.primitives.extra[0].restandardize, pb.embedding.branches[0].restandardize):
        torch.testing.assert_close(r(x), expected, rtol=1e-4, atol=1e-4)
    fresh = Playbook(PlaybookConfig(**pb.config_dict()))
    fresh.load_state_dict(pb.state_dict())
    torch.testing.assert_close(fresh.primitives.extra[0].restandardize(x), expected, rtol=1e-4, atol=1e-4)
    # without statistics the additions see what the old networks see
    extend(pb, 1, 1)
    assert torch.equal(pb.primitives.extra[1].restandardize(x), x)


def test_base_input_clip_bounds_the_base_networks_only():
    pb = _trained()
    near = torch.rand(20, D, generator=torch.Generator().manual_seed(10))
    far = near.clone()
    far[:, 0] = 1e4  # thousands of std out under the base statistics
    before_near = pb.primitives(pb.normalizer(near))
    fresh = copy.deepcopy(pb)
    extend(pb, 2, 1, base_input_clip=3.0)
    x_near, x_far = pb.normalizer(near), pb.normalizer(far)
    assert x_near.abs().max() < 3 and x_far[:, 0].min() > 3
    loc, scale = pb.primitives(x_near)
    assert torch.equal(loc[..., :4, :], before_near[0]) and torch.equal(scale[..., :4, :], before_near[1])  # in range
    edge = x_far.clone()
    edge[:, 0] = 3.0
    far_loc, edge_loc = pb.primitives(x_far)[0], pb.primitives(edge)[0]
    assert torch.equal(far_loc[..., :4, :], edge_loc[..., :4, :])  # the base heads see the bound
    assert not torch.equal(far_loc[..., 4:, :], edge_loc[..., 4:, :])  # the new group sees the state itself
    action = torch.rand(20, H, A)
    pb.eval()  # the embedding's w: its base model sees the bound (the new branch still outputs 0 after extend)
    assert torch.equal(pb.embedding(x_far, action)[0], pb.embedding(edge, action)[0])
    # distillation's teacher is that w: the summed logits read the bound too
    from torchrl_playbook.pipeline.extend import summed_logits
    torch.testing.assert_close(torch.sigmoid(summed_logits(pb, far, action)), pb.embedding(x_far, action)[0])
    # the bound travels with the checkpoint: a playbook grown without it and loaded from it clips the same way
    state = pb.state_dict()
    extend(fresh, 2, 1)
    assert fresh.primitives.input_clip is None
    fresh.load_state_dict(state)
    assert fresh.primitives.input_clip == 3.0 and fresh.embedding.input_clip == 3.0
    assert fresh.primitives.extra[0].input_clip is None  # the growth's own networks stay unbounded
    assert torch.equal(fresh.primitives(x_far)[0], far_loc)
    # a checkpoint from before the bound was saved loads with the bound the module has
    old = {k: v for k, v in state.items() if not k.endswith("input_bound")}
    fresh.load_state_dict(old)
    assert fresh.primitives.input_clip == 3.0


def test_isolated_plays_compose_only_their_own_primitives():
    pb = _trained()
    N, M = 6, 4
    obs = torch.rand(30, D, generator=torch.Generator().manual_seed(11))
    loc0, scale0, _, _ = _old_play_composites(pb, N, obs)
    extend(pb, 3, 2, isolate=True)
    plays = pb.plays.plays.detach()
    assert torch.equal(plays[N:, :M], torch.zeros(3, M)) and (plays[N:, M:] > 0).all()
    loc1, scale1, _, _ = _old_play_composites(pb, N, obs)
    assert torch.equal(loc1, loc0) and torch.equal(scale1, scale0)  # the old plays as before
    new_loc = _old_play_composites(pb, N + 3, obs)[0][N:]
    with torch.no_grad():  # frozen heads gone wild (a new task's states): the isolated plays do not see it
        pb.primitives.out.bias.add_(100.0)
    assert torch.equal(_old_play_composites(pb, N + 3, obs)[0][N:], new_loc)
    assert not torch.equal(_old_play_composites(pb, N, obs)[0], loc0)
    # quantization: an isolated play is measured on its own primitives' dimensions only
    w = torch.full((1, M + 2), 0.5)
    w[0, M:] = pb.plays.plays[N + 1, M:].detach()
    assert int(pb.plays.nearest(w)) == N + 1
    w[0, :M] = pb.plays.plays[2, :M].detach()  # on an old play too: that one still pays for w's new dimensions
    assert int(pb.plays.nearest(w)) == N + 1
    # the layout travels with the checkpoint
    fresh = Playbook(PlaybookConfig(**pb.config_dict()))
    fresh.load_state_dict(pb.state_dict())
    assert torch.equal(fresh.plays.plays, pb.plays.plays) and fresh.plays.isolated
    with pytest.raises(ValueError, match="new_primitives"):
        extend(pb, 2, 0, isolate=True)


def test_an_isolated_growth_starts_on_the_data():
    pb = _trained()
    batch = _batch(seed=5)
    pb.eval()
    w0 = pb.embedding(batch["observation"], batch["action"])[0]
    old_plays = pb.plays.plays.detach().clone()
    extend(pb, 3, 2, isolate=True)
    w1 = pb.embedding(batch["observation"], batch["action"])[0]
    assert torch.equal(w1[:, :4], w0)  # the old dimensions as before
    assert (w1[:, 4:].std(0) > 0).all()  # the new ones vary with the window (not all sigmoid(0) = 0.5)
    pb.train()
    loss = PlaybookLoss(pb, c3=0.0, c4=0.0)
    loss(batch)  # the first training forward places the new plays on this batch's w
    plays = pb.plays.plays.detach()
    assert torch.equal(plays[:6, :4], old_plays)
    w = pb.embedding(pb.normalizer(batch["observation"]), batch["action"])[0].detach()
    gap = (plays[6:, None, 4:] - w[None, :, 4:]).abs().amax(-1).min(-1).values  # each new play is some window's w
    assert (gap < 1e-3).all()


def test_isolated_plays_pass_no_gradient_outside_their_primitives():
    pb = _trained()
    extend(pb, 3, 2, isolate=True)
    pb.train()
    pb.plays.initialized.fill_(True)  # keep the plays where they are
    w = torch.rand(21, 6)
    w[:, 4:] = pb.plays.plays[6:9, 4:].detach().repeat(7, 1)  # on the isolated plays' own dimensions
    w.requires_grad_(True)
    q, index, play = pb.plays(w)
    assert torch.equal(index, torch.arange(6, 9).repeat(7))
    q.sum().backward()
    assert torch.equal(w.grad[:, :4], torch.zeros(21, 4)) and torch.equal(w.grad[:, 4:], torch.ones(21, 2))
    codebook, commitment = PlaybookLoss(pb, c3=0.0, c4=0.0).vq_losses(dict(w=w, play=play, index=index))
    assert float(commitment) == 0.0 and float(codebook) == 0.0  # w's old dimensions are not pulled to 0


def test_isolated_plays_are_reseeded_on_their_own_dimensions():
    pb = _trained()
    extend(pb, 3, 2, isolate=True)
    ps = pb.plays
    ps.usage[:] = 1.0
    ps.usage[8] = 0.0  # one dead isolated play
    w = torch.rand(12, 6)
    w[:, :4] = 5.0  # far from every old play on the old dimensions, which an isolated play does not weigh
    w[:, 4:] = ps.plays[6:8, 4:].detach().repeat(6, 1)  # on the live isolated plays' own dimensions
    before = ps.plays.detach().clone()
    assert ps.reseed_dead(w) == 0 and torch.equal(ps.plays.detach(), before)  # every window is served
    w[0, 4:] = torch.tensor([0.99, 0.01])
    assert ps.reseed_dead(w) == 1
    torch.testing.assert_close(ps.plays[8, 4:].detach(), w[0, 4:], atol=1e-4, rtol=0)


def test_mean_distance_compares_plays_per_primitive():
    """An old play weighs 6 primitives (0 on the 2 new ones), an isolated play 2: summed, the isolated play's fewer
    squares win a window that lies closer to the old play per primitive; ``mean_distance`` picks the old play."""
    from torchrl_playbook.modules.plays import PlaySet

    ps = PlaySet(2, 4)
    with torch.no_grad():
        ps.free.zero_()  # both old plays at 0.5
        ps.grow(1, 2, isolated=True)
        ps.extra[0].zero_()  # the isolated play at 0.5 on its own 2 primitives
    w = torch.tensor([[0.6, 0.6, 0.6, 0.6, 0.3, 0.3]])  # old play: 0.22 summed, 0.037 per primitive; isolated: 0.08, 0.04
    assert ps.nearest(w).item() == 2
    ps.mean_distance.fill_(True)
    assert ps.nearest(w).item() in (0, 1)
    state = ps.state_dict()
    del state["mean_distance"]  # a checkpoint from before the option loads with summed distances
    ps.load_state_dict(state)
    assert ps.nearest(w).item() == 2


def test_a_checkpoint_without_the_support_mask_loads_unisolated():
    pb = _trained()
    extend(pb, 3, 2)
    state = {k: v for k, v in pb.state_dict().items() if k != "plays.support"}
    fresh = Playbook(PlaybookConfig(**pb.config_dict()))
    fresh.load_state_dict(state)
    assert not fresh.plays.isolated and torch.equal(fresh.plays.plays, pb.plays.plays)


def test_fixed_one_hot_old_plays_unchanged():
    pb = _trained(num_plays=4, fixed_one_hot=True)
    obs = torch.rand(20, D, generator=torch.Generator().manual_seed(8))
    loc0, scale0, _, _ = _old_play_composites(pb, 4, obs)
    assert extend(pb, 2, 2) == list(pb.primitives.extra[0].parameters()) + list(pb.embedding.branches[0].parameters())
    torch.testing.assert_close(pb.plays.plays, torch.eye(6), rtol=0, atol=0)
    loc1, scale1, _, _ = _old_play_composites(pb, 4, obs)
    assert torch.equal(loc1, loc0) and torch.equal(scale1, scale0)
    with pytest.raises(ValueError):
        extend(pb, 2, 1)


def _old_product(w, loc, scale):
    """The playbook's composite before primitives could be added: normalized weights, one MCP product over M."""
    return mcp_composite(w / w.sum(-1, keepdim=True).clamp_min(1e-8), loc, scale)


@pytest.mark.parametrize("M", [3, 4, 5, 7, 15, 16, 31, 33])
@pytest.mark.parametrize("m", [1, 2, 5])
def test_grouped_product_is_exact_for_zero_weighted_new_primitives(M, m):
    """product_composite (what _Product computes) equals the composite as it was computed before growth existed,
    bit for bit, and keeps old composites bit for bit after zero-weighted primitives are added, at any M."""
    g = torch.Generator().manual_seed(M * 10 + m)
    w = torch.rand(8, 10, M, generator=g)
    loc, scale = torch.randn(8, 10, M + m, A, generator=g), torch.rand(8, 10, M + m, A, generator=g) + 0.01
    before = _old_product(w, loc[..., :M, :], scale[..., :M, :])
    padded = torch.cat([w, torch.zeros(8, 10, m)], -1)
    after = product_composite(padded, loc, scale, (M, m))
    assert torch.equal(after[0], before[0]) and torch.equal(after[1], before[1])
    # one group: exactly _Product; several groups with weight everywhere: the same product up to rounding
    assert all(torch.equal(a, b) for a, b in zip(_Product()(w, loc[..., :M, :], scale[..., :M, :]), before))
    assert all(torch.equal(a, b) for a, b in zip(product_composite(padded, loc, scale, (M + m,)),
                                                 _old_product(padded, loc, scale)))
    full = torch.rand(8, 10, M + m, generator=g)
    for a, b in zip(product_composite(full, loc, scale, (M, m)), _old_product(full, loc, scale)):
        torch.testing.assert_close(a, b)


def test_grouped_product_on_an_extended_playbook_with_seven_primitives():
    """At M = 7, where _Product's plain sum over M + m regroups here: the grouped product is exact end to end."""
    pb = _trained(num_primitives=7)
    obs = torch.rand(30, D, generator=torch.Generator().manual_seed(9))
    loc0, scale0, _, _ = _old_play_composites(pb, 6, obs)
    extend(pb, 2, 2)
    _, _, ploc, pscale = _old_play_composites(pb, 6, obs)
    index = torch.arange(6)[:, None].expand(6, 30)
    loc1, scale1 = product_composite(pb.plays.weights_from_index(index).detach(), ploc, pscale,
                                     pb.primitives.group_sizes)
    assert pb.primitives.group_sizes == (7, 2)
    assert torch.equal(loc1, loc0) and torch.equal(scale1, scale0)


def test_embedding_unchanged_on_old_dimensions():
    pb = _trained().eval()
    batch = _batch(seed=3)
    w0, z0, *_ = pb.embedding(batch["observation"], batch["action"])
    extend(pb, 3, 2)
    w1, z1, *_ = pb.embedding(batch["observation"], batch["action"])
    assert w1.shape == (64, 6)
    assert torch.equal(w1[:, :4], w0) and torch.equal(z1, z0)
    assert torch.equal(w1[:, 4:], torch.full((64, 2), 0.5))


# -- (2) an optimizer step moves the new parameters and no frozen value ------------------------------------------
@pytest.mark.parametrize("make_opt", [
    lambda new, pb: torch.optim.Adam(new, 1e-2, weight_decay=0.1),
    lambda new, pb: torch.optim.AdamW(pb.parameters(), 1e-2, weight_decay=0.1),  # every parameter, decoupled decay
], ids=["adam_new_params_l2", "adamw_all_params"])
def test_optimizer_step_changes_new_parameters_only(make_opt):
    pb = _trained()
    old_ids = {id(p) for p in pb.parameters()}
    plays_before = pb.plays.plays.detach().clone()
    new = extend(pb, 3, 2)
    assert old_ids.isdisjoint(id(p) for p in new)
    assert all(not p.requires_grad and p.grad is None for p in pb.parameters() if id(p) in old_ids)
    assert {id(p) for p in pb.parameters()} == old_ids | {id(p) for p in new}
    loss, opt = PlaybookLoss(pb), make_opt(new, pb)
    before = _snapshot(pb)
    names = {id(p): n for n, p in pb.named_parameters()}
    for step in range(2):
        value = total_loss(loss(_batch(seed=10 + step)))
        opt.zero_grad()
        value.backward()
        opt.step()
        after = _snapshot(pb)
        for p in pb.parameters():
            n = names[id(p)]
            if id(p) in old_ids:
                assert torch.equal(after[n], before[n]), f"frozen {n} moved"
                assert p.grad is None
            elif step == 0:
                # the new branch's last layer starts at 0, so the layers behind it get no gradient on the first step
                behind = n.startswith("embedding.branches.0.") and not n.startswith("embedding.branches.0.projection.2")
                assert (p.grad.abs().sum() > 0) != behind, n
                assert behind or not torch.equal(after[n], before[n]), f"new {n} did not move"
            else:
                assert not torch.equal(after[n], before[n]), f"new {n} did not move in two steps"
    plays = pb.plays.plays.detach()
    assert torch.equal(plays[:6, :4], plays_before) and torch.equal(plays[:6, 4:], torch.zeros(6, 2))


def test_optimizer_built_before_extend_moves_nothing_frozen():
    """The old bug: grow() replaced the play parameter, so an existing optimizer trained a stale tensor."""
    pb = _trained(steps=0)
    loss = PlaybookLoss(pb)
    opt = torch.optim.Adam(pb.parameters(), 1e-2, weight_decay=0.1)
    value = total_loss(loss(_batch()))
    opt.zero_grad(set_to_none=False)
    value.backward()
    opt.step()  # the optimizer now has moments for every old parameter
    free = pb.plays.free
    new = extend(pb, 2, 1)
    assert pb.plays.free is free  # same parameter object: the optimizer still points at the live tensor
    opt.add_param_group({"params": new})
    before = {n: p.detach().clone() for n, p in pb.named_parameters() if not p.requires_grad}
    value = total_loss(PlaybookLoss(pb)(_batch(seed=1)))
    opt.zero_grad(set_to_none=False)  # would keep zero grads on old parameters; extend() dropped them
    value.backward()
    opt.step()
    assert all(torch.equal(p, before[n]) for n, p in pb.named_parameters() if n in before)
    assert len(before) == len(list(pb.parameters())) - len(new)


# -- (3) shapes after growth --------------------------------------------------------------------------------------
def test_shapes_and_config_after_extend():
    pb = _trained()
    B = 64
    new = extend(pb, 3, 2)
    N, M = 9, 6
    assert (pb.config.num_plays, pb.config.num_primitives) == (N, M)
    assert pb.plays.plays.shape == (N, M) and pb.plays.usage.shape == (N,)
    torch.testing.assert_close(pb.plays.usage.sum(), torch.tensor(1.0))
    assert [tuple(p.shape) for p in new[:1]] == [(3, M)]
    batch = _batch()
    w, z, z_loc, z_scale = pb.embedding(batch["observation"], batch["action"])
    assert w.shape == (B, M) and z.shape == z_loc.shape == z_scale.shape == (B, 4)
    q, index, play = pb.plays(w)
    assert q.shape == play.shape == (B, M) and index.shape == (B,) and int(index.max()) < N
    assert pb.plays.nearest(w).shape == (B,) and pb.plays.weights_from_index(index).shape == (B, M)
    loc, scale = pb.primitives(batch["observation"])
    assert loc.shape == scale.shape == (B, M, A) and pb.primitives.group_sizes == (4, 2)
    assert pb.primitives.extra[0].hidden[0].weight.shape == (2, D, 16)
    td = TensorDict(observation=batch["observation"], play_weights=w, batch_size=[B])
    pb.composite_actor()(td)
    assert td["loc"].shape == td["action"].shape == (B, A)
    # a second extension stacks: old plays weigh 0 on every later primitive
    extend(pb, 1, 1)
    plays = pb.plays.plays.detach()
    assert plays.shape == (10, 7) and pb.config.num_plays == 10 and pb.config.num_primitives == 7
    assert torch.equal(plays[:6, 4:], torch.zeros(6, 3)) and torch.equal(plays[6:9, 6:], torch.zeros(3, 1))
    assert (plays[9] > 0).all() and pb.embedding.num_outputs == 7 and pb.primitives.group_sizes == (4, 2, 1)


def test_checkpoint_reloads_into_playbook_from_updated_config():
    pb = _trained()
    extend(pb, 3, 2)
    extend(pb, 1, 0)  # plays only: a branch over the same M
    state = pb.state_dict()
    rng = torch.get_rng_state()
    fresh = Playbook(PlaybookConfig(**pb.config_dict()))
    rng_after_build = torch.get_rng_state()
    fresh.load_state_dict(state)
    assert torch.equal(torch.get_rng_state(), rng_after_build)  # loading draws no random numbers
    assert not torch.equal(rng, rng_after_build)
    assert fresh.state_dict().keys() == state.keys()
    assert all(torch.equal(v, state[k]) for k, v in fresh.state_dict().items())
    pb.eval(), fresh.eval()
    batch = _batch(seed=4)
    for a, b in zip(pb.embedding(batch["observation"], batch["action"]),
                    fresh.embedding(batch["observation"], batch["action"])):
        assert torch.equal(a, b)
    assert torch.equal(fresh.plays.plays, pb.plays.plays)
    assert all(torch.equal(a, b) for a, b in zip(fresh.primitives(batch["observation"]),
                                                 pb.primitives(batch["observation"])))
    params = last_extension_parameters(fresh)
    assert [p.shape for p in params] == [p.shape for p in [pb.plays.extra[-1], *pb.embedding.branches[-1].parameters()]]
    assert {id(p) for p in fresh.parameters() if p.requires_grad} == {id(p) for p in params}
    # sizes that do not add up still fail as before
    with pytest.raises(RuntimeError):
        Playbook(PlaybookConfig(**{**pb.config_dict(), "num_plays": 6, "num_primitives": 4})).load_state_dict(state)


# -- (4) training goes on ---------------------------------------------------------------------------------------
def test_training_continues_after_extend():
    pb = _trained()
    new = extend(pb, 3, 2)
    new_ids = {id(p) for p in new}
    frozen = {n: p.detach().clone() for n, p in pb.named_parameters() if id(p) not in new_ids}
    loss = PlaybookLoss(pb, c3=0.0, c4=0.0)  # IB and VAE networks are frozen: those terms carry no gradient
    opt = torch.optim.Adam(new, 1e-2)
    batch = _batch(seed=20)
    nll = []
    with torch.no_grad():  # the old plays all look dead on new data: re-seeding must not move them
        pb.plays.usage.zero_()
    for step in range(40):
        out = loss(batch)
        value = total_loss(out)
        assert torch.isfinite(value)
        opt.zero_grad()
        value.backward()
        assert all(p.grad is None for p in pb.parameters() if id(p) not in new_ids)
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in new)
        opt.step()
        nll.append(float(out["loss_nll"].detach()))
        if step % 10 == 0:
            loss.reseed_dead_plays(batch)
    assert nll[-1] < nll[0] - 0.1
    assert all(torch.equal(p, frozen[n]) for n, p in pb.named_parameters() if n in frozen)
    full = total_loss(PlaybookLoss(pb)(batch))  # the whole loss, IB and VAE included, is finite too
    assert torch.isfinite(full)


def test_extend_rejects_empty_growth():
    pb = _trained(steps=0)
    with pytest.raises(ValueError):
        extend(pb, 0, 2)
