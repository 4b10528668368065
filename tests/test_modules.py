"""Maths of the playbook's modules, against float64 closed forms and brute force."""

import pytest
import torch

from torchrl_playbook.modules import MixtureOfPrimitives, PlaySet, Primitives, mcp_composite


def test_mcp_matches_normalized_product_of_gaussians():
    """The composite density equals prod_m N(a; mu_m, s_m^2)^{w_m}, normalized numerically on a grid."""
    torch.manual_seed(0)
    M, A = 5, 3
    w = torch.rand(M, dtype=torch.float64) * 2
    loc = torch.randn(M, A, dtype=torch.float64)
    scale = torch.rand(M, A, dtype=torch.float64) + 0.2
    c_loc, c_scale = mcp_composite(w, loc, scale)
    grid = torch.linspace(-8, 8, 200001, dtype=torch.float64)
    for j in range(A):
        log_unnorm = (w[:, None] * torch.distributions.Normal(loc[:, j, None], scale[:, j, None]).log_prob(grid)).sum(0)
        density = torch.exp(log_unnorm - log_unnorm.max())
        density = density / torch.trapezoid(density, grid)
        mean = torch.trapezoid(grid * density, grid)
        var = torch.trapezoid((grid - mean) ** 2 * density, grid)
        assert mean.item() == pytest.approx(c_loc[j].item(), abs=1e-6)
        assert var.sqrt().item() == pytest.approx(c_scale[j].item(), rel=1e-5)


def test_mcp_is_eq6_elementwise():
    torch.manual_seed(1)
    w = torch.rand(4, 8, dtype=torch.float64)
    loc = torch.randn(4, 8, 6, dtype=torch.float64)
    var = torch.rand(4, 8, 6, dtype=torch.float64) + 0.1
    c_loc, c_scale = mcp_composite(w, loc, var.sqrt())
    for b in range(4):
        for j in range(6):
            s = sum(w[b, m] / var[b, m, j] for m in range(8))
            mu = sum(w[b, m] / var[b, m, j] * loc[b, m, j] for m in range(8)) / s
            assert c_loc[b, j].item() == pytest.approx(mu.item(), rel=1e-12)
            assert c_scale[b, j].item() ** 2 == pytest.approx((1 / s).item(), rel=1e-12)
    # float32 agrees with float64
    c32, s32 = mcp_composite(w.float(), loc.float(), var.sqrt().float())
    torch.testing.assert_close(c32.double(), c_loc, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(s32.double(), c_scale, atol=1e-5, rtol=1e-5)


def test_one_hot_weights_select_one_primitive():
    loc, scale = torch.randn(2, 3, 4), torch.rand(2, 3, 4) + 0.1
    w = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    c_loc, c_scale = mcp_composite(w, loc, scale)
    torch.testing.assert_close(c_loc, torch.stack([loc[0, 1], loc[1, 2]]))
    torch.testing.assert_close(c_scale, torch.stack([scale[0, 1], scale[1, 2]]))


def test_mixture_log_prob_and_mode():
    torch.manual_seed(2)
    w = torch.rand(5, 3, dtype=torch.float64)
    loc, scale = torch.randn(5, 3, 2, dtype=torch.float64), torch.rand(5, 3, 2, dtype=torch.float64) + 0.1
    a = torch.randn(5, 2, dtype=torch.float64)
    dist = MixtureOfPrimitives(w, loc, scale)
    p = w / w.sum(-1, keepdim=True)
    comp = torch.distributions.Normal(loc, scale).log_prob(a[:, None]).sum(-1)  # [5, 3]
    expected = torch.log((p * comp.exp()).sum(-1))
    torch.testing.assert_close(dist.log_prob(a), expected)
    torch.testing.assert_close(dist.deterministic_sample, loc[torch.arange(5), w.argmax(-1)])
    # a weight of 0 (an old play on an extension's primitives) is no share at all, however sharp that component is
    w0 = torch.cat([w[:, :2], torch.zeros(5, 1, dtype=torch.float64)], -1)
    sharp = scale.clone()
    sharp[:, 2] = 1e-3
    far = loc.clone()
    far[:, 2] = a + 1e-4  # the zero-weight component sits on the action
    two = MixtureOfPrimitives(w[:, :2], loc[:, :2], scale[:, :2])
    three = MixtureOfPrimitives(w0, far, sharp)
    assert (three.mixture_distribution.probs[:, 2] == 0).all()
    torch.testing.assert_close(three.log_prob(a), two.log_prob(a), rtol=0, atol=1e-12)
    w0.requires_grad_(True)  # and its gradient stays finite (a log of 0 must not reach the backward pass)
    MixtureOfPrimitives(w0, far, sharp).log_prob(a).sum().backward()
    assert torch.isfinite(w0.grad).all()


def test_quantization_nearest_and_straight_through():
    torch.manual_seed(3)
    plays = PlaySet(7, 4)
    w = torch.rand(50, 4, requires_grad=True)
    q, index, play = plays(w)
    d = torch.cdist(w.detach(), plays.plays.detach())  # plays placed on w can coincide: compare distances
    torch.testing.assert_close(d.gather(-1, index[:, None]).squeeze(-1), d.min(-1).values)
    torch.testing.assert_close(q, plays.plays[index])  # forward value: the play
    c = torch.randn(50, 4)
    (q * c).sum().backward()
    torch.testing.assert_close(w.grad, c)  # backward: identity to w
    assert plays.free.grad is None  # the plays learn from the codebook term, not through the straight-through path
    assert ((plays.plays > 0) & (plays.plays < 1)).all()


def test_quantizer_in_eval_mode_neither_initializes_nor_counts():
    """Conversion and acting run the play set in eval mode: a batch must not move the plays or their usage."""
    torch.manual_seed(3)
    plays = PlaySet(5, 4).eval()
    before, usage = plays.plays.detach().clone(), plays.usage.clone()
    w = torch.rand(40, 4)
    q, index, _ = plays(w)
    assert not bool(plays.initialized)  # an eval-mode batch does not place the plays
    torch.testing.assert_close(plays.plays, before)
    torch.testing.assert_close(plays.usage, usage)
    assert torch.equal(index, torch.cdist(w, before).argmin(-1))
    torch.testing.assert_close(q, before[index])
    plays.train()
    plays(w)
    assert bool(plays.initialized) and not torch.equal(plays.usage, usage)  # while training, both happen


def test_dead_plays_are_reseeded_onto_the_batch():
    torch.manual_seed(4)
    plays = PlaySet(6, 3)
    plays.initialized.fill_(True)
    w = torch.full((64, 3), 0.5) + 0.01 * torch.randn(64, 3)
    for _ in range(300):  # every window picks the same play: the other five die
        plays(w)
    dead = plays.usage < 1 / 60
    assert int(dead.sum()) >= 4
    alive_before = plays.plays[~dead].detach().clone()
    n = plays.reseed_dead(w)
    assert n == int(dead.sum())
    d = torch.cdist(plays.plays.detach(), w).min(-1).values
    assert (d[dead] < 0.1).all()  # the re-seeded plays sit on data
    torch.testing.assert_close(plays.plays[~dead].detach(), alive_before)  # the others are untouched


def test_playset_grow_keeps_old_plays():
    plays = PlaySet(4, 3)
    free, old = plays.free, plays.plays.detach().clone()
    new = plays.grow(2, 1)
    assert plays.plays.shape == (6, 4) and plays.num_plays == 6 and plays.num_primitives == 4
    assert plays.free is free and [p.shape for p in new] == [(2, 4)]  # old plays keep their parameter
    assert torch.equal(plays.plays[:4, :3], old)
    assert torch.equal(plays.plays[:4, 3], torch.zeros(4))  # exactly 0 on the new primitive
    (plays.plays[4:].sum() + plays.plays[:4].sum()).backward()
    assert new[0].grad.abs().sum() > 0 and plays.free.grad.abs().sum() > 0


def test_limited_vectors_take_only_the_first_plays_and_place_none():
    """``limit``: a vector's nearest among the first ``limit`` plays; at an isolated growth's first training batch
    the new plays are placed on the unlimited vectors only."""
    plays = PlaySet(3, 2)
    plays.initialized.fill_(True)
    plays.grow(2, 2, isolated=True)
    plays.initialized.fill_(False)  # as extend(isolate=True) leaves it
    w = torch.rand(40, 4)
    limit = torch.full((40,), 5)
    limit[20:] = 3
    plays.train()
    _, index, _ = plays(w, limit)
    assert (index[20:] < 3).all()
    new = plays.plays[3:, 2:].detach()
    # each new play was placed on one of the unlimited vectors (their sigmoid round trip, within float error)
    gap = (new.unsqueeze(1) - w[:20, 2:].unsqueeze(0)).abs().amax(-1).min(-1).values
    assert (gap < 1e-4).all(), gap
    free = plays.nearest(w)
    assert torch.equal(plays.nearest(w, torch.full((40,), 5)), free) and (free[20:] >= 3).any()
    plays.initialized.fill_(False)
    plays(w[20:], limit[20:])  # only limited vectors: the plays wait for a batch with a free one
    assert not bool(plays.initialized) and torch.equal(plays.plays[3:, 2:].detach(), new)


def test_fixed_one_hot_plays():
    plays = PlaySet(3, 3, fixed_one_hot=True)
    torch.testing.assert_close(plays.plays, torch.eye(3))
    with pytest.raises(ValueError):
        PlaySet(4, 3, fixed_one_hot=True)


def test_primitives_are_independent():
    torch.manual_seed(5)
    prims = Primitives(5, 2, num_primitives=4, hidden=8)
    obs = torch.randn(10, 5)
    loc, scale = prims(obs)
    assert loc.shape == scale.shape == (10, 4, 2) and (scale > 0).all()
    loc[:, 1].sum().backward()
    # only primitive 1's parameters receive gradient
    for layer in list(prims.hidden) + [prims.out]:
        g = layer.weight.grad.abs().sum(dim=(1, 2))
        assert g[1] > 0 and torch.all(g[[0, 2, 3]] == 0)


def test_each_primitive_is_its_own_mlp_at_any_batch_shape():
    """The head-major batched products equal, head by head, a plain MLP with that head's weights, for
    states of shape [D], [B, D] and [B, H, D]."""
    torch.manual_seed(6)
    prims = Primitives(5, 2, num_primitives=3, hidden=8, depth=2).double()

    def head(m, x):
        h = x
        for layer in prims.hidden:
            h = torch.nn.functional.silu(h @ layer.weight[m] + layer.bias[m])
        loc, raw = (h @ prims.out.weight[m] + prims.out.bias[m]).chunk(2, -1)
        return loc, prims.min_scale + (prims.max_scale - prims.min_scale) * torch.sigmoid(raw)

    for shape in [(5,), (4, 5), (2, 3, 5)]:
        obs = torch.randn(shape, dtype=torch.float64)
        loc, scale = prims(obs)
        assert loc.shape == scale.shape == shape[:-1] + (3, 2)
        for m in range(3):
            want_loc, want_scale = head(m, obs)
            torch.testing.assert_close(loc[..., m, :], want_loc)
            torch.testing.assert_close(scale[..., m, :], want_scale)


@pytest.mark.parametrize("composite", ["product", "mixture"])
def test_bounded_actor_equals_torchrl_safe_projection(composite):
    """With a Bounded spec the composite actor clamps its actions inside the distribution; every exploration
    type gives exactly what TorchRL's safe=True projection of the unbounded actor gives, with bounds that bind."""
    import dataclasses

    from tensordict import TensorDict
    from torchrl.data import Bounded
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import IndependentNormal, ProbabilisticActor

    from torchrl_playbook.modules import Playbook, PlaybookConfig

    torch.manual_seed(7)
    pb = Playbook(dataclasses.replace(PlaybookConfig(num_plays=4, num_primitives=3, hidden=16, primitive_hidden=8),
                                      obs_dim=6, action_dim=2, composite=composite))
    # a batched env's spec: per-env, per-dimension bounds
    spec = Bounded(torch.tensor([-0.05, -0.2]).expand(64, 2), torch.tensor([0.05, 0.1]).expand(64, 2), shape=(64, 2))
    actor = pb.composite_actor(spec=spec)
    td = TensorDict(observation=torch.randn(64, 6), play_weights=pb.plays.plays[torch.randint(4, (64,))],
                    batch_size=[64])
    for shape in [(1,), (3, 5)]:  # the same bounds for every env: it acts at any batch size, clamped
        small = TensorDict(observation=torch.randn(*shape, 6), play_weights=pb.plays.plays[torch.randint(4, shape)],
                           batch_size=shape)
        action = actor(small)["action"]
        assert action.shape == (*shape, 2)
        assert (action >= spec.space.low[0]).all() and (action <= spec.space.high[0]).all()
    if composite == "product":
        reference = ProbabilisticActor(pb.composite_module(), in_keys=["loc", "scale"], spec=spec, safe=True,
                                       distribution_class=IndependentNormal, out_keys=["action"])
    else:
        reference = ProbabilisticActor(pb.composite_module(), spec=spec, safe=True, out_keys=["action"],
                                       in_keys={"weights": "play_weights", "prim_loc": "prim_loc",
                                                "prim_scale": "prim_scale"},
                                       distribution_class=MixtureOfPrimitives)
    with torch.no_grad():
        for kind in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM, ExplorationType.MODE,
                     ExplorationType.MEAN):
            with set_exploration_type(kind):
                torch.manual_seed(0)
                ours = actor(td.clone())["action"]
                torch.manual_seed(0)
                theirs = reference(td.clone())["action"]
            assert torch.equal(ours, theirs), kind
            assert (ours == spec.space.low).any() and (ours == spec.space.high).any(), kind
            assert ((ours >= spec.space.low) & (ours <= spec.space.high)).all(), kind
        unbounded = pb.composite_actor().get_dist(td)
        bounded = actor.get_dist(td)
        a = torch.zeros(64, 2)
        torch.testing.assert_close(bounded.log_prob(a), unbounded.log_prob(a))
        torch.testing.assert_close(bounded.variance, unbounded.variance)
