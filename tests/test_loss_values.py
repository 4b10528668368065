"""PlaybookLoss against independent computations: each term's value, the IB estimator in float64, which
parameters each term trains, the ablation switches and the normalization, all on one small batch."""
import copy
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.modules.policy import PlayBC, make_playbook_policy
from torchrl_playbook.objectives import PlaybookLoss

H, D, A = 4, 3, 2


def _batch(B=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = 2 * torch.rand(B, H, D, generator=g) - 1
    return TensorDict({"observation": obs[:, 0], "action": torch.randn(B, H, A, generator=g).clamp(-1, 1),
                       ("window", "observation"): obs, ("next", "observation"): torch.rand(B, D, generator=g)},
                      batch_size=[B])


def _playbook(**kw):
    torch.manual_seed(0)
    cfg = dict(obs_dim=D, action_dim=A, horizon=H, num_plays=6, num_primitives=4, hidden=32, primitive_hidden=16,
               ib_hidden=16, action_latent_dim=4, state_latent_dim=5)
    cfg.update(kw)
    pb = Playbook(PlaybookConfig(**cfg))
    pb.set_normalization(torch.tensor([0.1, -0.2, 0.3]), torch.tensor([0.5, 2.0, 1.5]))
    return pb


def _normal_log_prob64(x, loc, scale):
    x, loc, scale = x.double(), loc.double(), scale.double()
    return (-0.5 * ((x - loc) / scale) ** 2 - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


def test_pairwise_latent_mapping_matches_forward_pair_by_pair():
    pb = _playbook()
    obs, z = torch.randn(5, D), torch.randn(3, 4)  # B != K, so a swapped broadcast cannot pass
    loc, scale = pb.latent_mapping.pairwise(obs, z)
    assert loc.shape == scale.shape == (5, 3, 5)
    for i in range(5):
        for j in range(3):
            l, s = pb.latent_mapping(obs[i], z[j])
            torch.testing.assert_close(loc[i, j], l)
            torch.testing.assert_close(scale[i, j], s)


def test_ib_estimate_equals_pair_by_pair_float64():
    """log p(z^s_i | s_i, z_i) - log mean_j p(z^s_i | s_i, z_j) over the window's own latent and the others',
    each pair once: rows whose own index is among the others average over K - 1 latents, not K."""
    pb = _playbook()
    loss = PlaybookLoss(pb)
    B = 8
    torch.manual_seed(1)
    z_s, obs, z = torch.randn(B, 5), torch.randn(B, D), torch.randn(B, 4)
    others = torch.tensor([0, 3, 5, 7])  # rows 0, 3, 5, 7 meet their own latent among the others
    got = loss.ib_mutual_information(z_s, obs, z, others)
    lm = copy.deepcopy(pb.latent_mapping).double()
    expected = []
    for i in range(B):
        js = [i] + [j for j in others.tolist() if j != i]
        terms = torch.stack([_normal_log_prob64(z_s[i], *lm(obs[i].double(), z[j].double())) for j in js])
        expected.append(terms[0] - (torch.logsumexp(terms, 0) - math.log(len(js))))
    torch.testing.assert_close(got.double(), torch.stack(expected), atol=1e-4, rtol=1e-4)
    # the estimate is bounded by log(number of latents averaged): 4 where the own latent is among the others, 5 else
    own = torch.zeros(B, dtype=torch.bool)
    own[others] = True
    assert (got <= torch.where(own, math.log(4), math.log(5)) + 1e-5).all()


def test_ib_negatives_of_the_batch_size_average_every_row_over_all_b_latents():
    """``ib_negatives >= B``: the paper's estimate, log p(z^s_i | s_i, z_i) - log mean over all B windows' z_j."""
    pb = _playbook()
    B = 6
    loss = PlaybookLoss(pb, ib_negatives=B)
    others = loss.ib_others(B)
    assert sorted(others.tolist()) == list(range(B))
    torch.manual_seed(2)
    z_s, obs, z = torch.randn(B, 5), torch.randn(B, D), torch.randn(B, 4)
    got = loss.ib_mutual_information(z_s, obs, z, others)
    lm = copy.deepcopy(pb.latent_mapping).double()
    for i in range(B):
        terms = torch.stack([_normal_log_prob64(z_s[i], *lm(obs[i].double(), z[j].double())) for j in range(B)])
        expected = terms[i] - (torch.logsumexp(terms, 0) - math.log(B))
        torch.testing.assert_close(got[i].double(), expected, atol=1e-4, rtol=1e-4)
    assert len(PlaybookLoss(pb, ib_negatives=4).ib_others(B)) == 3  # fewer: K - 1 others


def test_ib_loss_value_and_its_sign():
    """loss_ib = c3 * -(mean MI estimate - ib_beta * KL(N(z_loc, z_scale) || N(0, I))), z^s from the state VAE."""
    pb = _playbook()
    loss = PlaybookLoss(pb, c3=0.3, ib_beta=0.05)
    batch = _batch()
    enc = loss.encode(batch)
    others = torch.tensor([2, 9, 11])
    torch.manual_seed(7)
    ib, meta = loss.ib_loss(batch, enc, others)
    torch.manual_seed(7)
    z_s = pb.state_vae.encode(pb.normalizer(batch["next", "observation"])).detach()
    mi = loss.ib_mutual_information(z_s, enc["obs"], enc["z"], others).mean()
    loc, scale = enc["z_loc"].double(), enc["z_scale"].double()
    kl = (0.5 * (loc**2 + scale**2 - 1 - 2 * scale.log()).sum(-1)).mean()
    torch.testing.assert_close(ib.double(), -(mi.double() - 0.05 * kl), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(meta["ib_kl"].double(), kl, atol=1e-5, rtol=1e-5)


def test_nll_and_vq_values():
    """loss_nll is -mean log N(a; MCP(play / sum(play), primitives(s))) with the nearest play; VQ terms are the
    squared distances between the raw weights and that play."""
    pb = _playbook()
    loss = PlaybookLoss(pb, c1=0.7, c2=0.2, c3=0.0, c4=0.0)
    batch = _batch()
    loss(batch)  # places the plays on this batch's raw weights
    with torch.no_grad():
        pb.plays.free.add_(0.3 * torch.randn_like(pb.plays.free))  # and moves them off, so VQ terms are > 0
    torch.manual_seed(3)
    out = loss(batch)
    torch.manual_seed(3)
    w, *_ = pb.embedding(pb.normalizer(batch["observation"]), batch["action"])
    w = w.detach().double()
    plays = pb.plays.plays.detach().double()
    play = plays[torch.cdist(w, plays).argmin(-1)]  # [B, M]
    weights = play / play.sum(-1, keepdim=True)
    loc, scale = pb.primitives(pb.normalizer(batch["window", "observation"]))  # [B, H, M, A]
    loc, scale = loc.detach().double(), scale.detach().double()
    precision = weights[:, None, :, None] / scale**2
    var = 1 / precision.sum(-2)
    mean = var * (precision * loc).sum(-2)
    expected_nll = -_normal_log_prob64(batch["action"], mean, var.sqrt()).mean()
    torch.testing.assert_close(out["loss_nll"].double(), expected_nll, atol=1e-4, rtol=1e-4)
    sq = (w - play).pow(2).sum(-1).mean()
    assert float(sq) > 1e-3
    torch.testing.assert_close(out["loss_codebook"].double(), 0.7 * sq, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["loss_commitment"].double(), 0.2 * sq, atol=1e-5, rtol=1e-5)


def test_vae_value():
    pb = _playbook()
    loss = PlaybookLoss(pb, c4=0.4, vae_beta=0.1)
    batch = _batch()
    torch.manual_seed(5)
    vae, _ = loss.vae_loss(batch)
    torch.manual_seed(5)
    states = torch.cat([pb.normalizer(batch["observation"]), pb.normalizer(batch["next", "observation"])])
    loc, scale = pb.state_vae.encoder(states)
    z = loc + scale * torch.randn_like(loc)
    recon = 0.5 * (pb.state_vae.decoder(z) - states).pow(2).sum(-1).mean()
    kl = (0.5 * (loc**2 + scale**2 - 1 - 2 * scale.log()).sum(-1)).mean()
    torch.testing.assert_close(vae, recon + 0.1 * kl)


# which parameter groups each term may train (the others must receive exactly nothing)
_GROUPS = {
    "plays": lambda pb: [pb.plays.free],
    "state_embedding": lambda pb: [*pb.embedding.state_encoder.parameters(), *pb.embedding.projection.parameters()],
    "action_encoder": lambda pb: list(pb.embedding.action_encoder.parameters()),
    "primitives": lambda pb: list(pb.primitives.parameters()),
    "latent_mapping": lambda pb: list(pb.latent_mapping.parameters()),
    "state_vae": lambda pb: list(pb.state_vae.parameters()),
}


@pytest.mark.parametrize("term, trains", [
    ("loss_nll", {"state_embedding", "action_encoder", "primitives"}),  # straight-through to w, not to the plays
    ("loss_codebook", {"plays"}),
    ("loss_commitment", {"state_embedding", "action_encoder"}),
    ("loss_ib", {"action_encoder", "latent_mapping"}),  # z^s is detached: the IB sends nothing into the VAE
    ("loss_vae", {"state_vae"}),  # and the VAE nothing into the embedding
])
def test_gradient_isolation_per_term(term, trains):
    pb = _playbook()
    loss = PlaybookLoss(pb)
    batch = _batch()
    loss(batch)
    with torch.no_grad():
        pb.plays.free.add_(0.3 * torch.randn_like(pb.plays.free))
    pb.zero_grad()
    loss(batch)[term].backward()
    for group, params in _GROUPS.items():
        got = sum(float(p.grad.abs().sum()) for p in params(pb) if p.grad is not None)
        assert (got > 0) == (group in trains), f"{term} -> {group}: |grad| = {got}"
    assert sum(p.numel() for g in _GROUPS.values() for p in g(pb)) == sum(p.numel() for p in pb.parameters())


def _policy_td(pb, play):
    """A state batch whose selector puts all its mass on ``play``."""
    from tensordict.nn import TensorDictModule

    N = pb.plays.num_plays
    selector = TensorDictModule(lambda obs: torch.nn.functional.one_hot(
        torch.full(obs.shape[:-1], play), N).float() * 50, ["observation"], ["play_logits"])
    return make_playbook_policy(pb, selector), TensorDict(observation=torch.randn(7, D), batch_size=[7])


def test_mixture_ablation_through_loss_and_policy():
    """composite="mixture": loss_nll is -log sum_m p_m N(a; mu_m, sigma_m) with p = play / sum(play); the
    deterministic action is the most probable component's mean."""
    pb = _playbook(composite="mixture")
    loss = PlaybookLoss(pb, c3=0.0, c4=0.0)
    batch = _batch()
    out = loss(batch)
    w, *_ = pb.embedding(pb.normalizer(batch["observation"]), batch["action"])
    plays = pb.plays.plays.detach().double()
    play = plays[torch.cdist(w.detach().double(), plays).argmin(-1)]
    p = play / play.sum(-1, keepdim=True)
    loc, scale = pb.primitives(pb.normalizer(batch["window", "observation"]))
    comp = _normal_log_prob64(batch["action"][:, :, None], loc.detach(), scale.detach())  # [B, H, M]
    expected = -torch.logsumexp(comp + p[:, None].log(), -1).mean()
    torch.testing.assert_close(out["loss_nll"].double(), expected, atol=1e-4, rtol=1e-4)
    out["loss_nll"].backward()
    assert pb.primitives.out.weight.grad.abs().sum() > 0
    pb.eval()
    policy, td = _policy_td(pb, play=2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        act = policy(td)["action"]
    k = pb.plays.plays[2].argmax()
    prim_loc, _ = pb.primitives(pb.normalizer(td["observation"]))
    torch.testing.assert_close(act, prim_loc[:, k].detach())


def test_fixed_one_hot_ablation_through_loss_and_policy():
    """fixed_one_hot=True: plays are the M unit vectors and never train; each play acts as its own primitive."""
    pb = _playbook(fixed_one_hot=True, num_plays=4, num_primitives=4)
    loss = PlaybookLoss(pb)
    opt = torch.optim.Adam(pb.parameters(), 1e-2)
    batch = _batch()
    prims_before = pb.primitives.out.weight.detach().clone()
    for _ in range(3):
        out = loss(batch)
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    torch.testing.assert_close(pb.plays.plays, torch.eye(4))
    assert not torch.equal(pb.primitives.out.weight, prims_before)
    w, *_ = pb.embedding(pb.normalizer(batch["observation"]), batch["action"])
    _, index, _ = pb.plays(w)
    torch.testing.assert_close(index, torch.cdist(w.detach(), torch.eye(4)).argmin(-1))
    pb.eval()
    policy, td = _policy_td(pb, play=3)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        act = policy(td)["action"]
    prim_loc, _ = pb.primitives(pb.normalizer(td["observation"]))
    torch.testing.assert_close(act, prim_loc[:, 3].detach())


def test_normalization_is_applied_everywhere():
    """A playbook with statistics (loc, scale) on raw states equals the same weights with identity statistics on
    (s - loc) / scale, in every loss term, in the embedding, in the acting policy and in play BC."""
    pb = _playbook()
    ident = copy.deepcopy(pb)
    ident.set_normalization(torch.zeros(D), torch.ones(D))
    loc, scale = pb.normalizer.loc, pb.normalizer.scale
    raw = _batch()
    norm = raw.clone()
    for key in ("observation", ("window", "observation"), ("next", "observation")):
        norm.set(key, (raw.get(key) - loc) / scale)
    outs = []
    for model, batch in ((pb, raw), (ident, norm)):
        torch.manual_seed(11)
        outs.append(PlaybookLoss(model)(batch))
    for key in ("loss_nll", "loss_codebook", "loss_commitment", "loss_ib", "loss_vae"):
        torch.testing.assert_close(outs[0][key], outs[1][key], msg=key)
    # the statistics matter: the same weights on raw states differ
    torch.manual_seed(11)
    assert not torch.allclose(PlaybookLoss(ident)(raw)["loss_nll"], outs[0]["loss_nll"])
    pb.eval(), ident.eval()
    e_raw = pb.embedding_module()(raw.select("observation", "action").clone())
    e_norm = ident.embedding_module()(norm.select("observation", "action").clone())
    assert torch.equal(e_raw["play_index"], e_norm["play_index"])
    bc = PlayBC(D, 6, hidden=16, normalizer=pb.normalizer)
    bc_ident = PlayBC(D, 6, hidden=16, normalizer=ident.normalizer)
    bc_ident.net.load_state_dict(bc.net.state_dict())
    torch.testing.assert_close(bc(raw["observation"]), bc_ident(norm["observation"]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a_raw = make_playbook_policy(pb, bc.td_module())(raw.select("observation").clone())["action"]
        a_norm = make_playbook_policy(ident, bc_ident.td_module())(norm.select("observation").clone())["action"]
    torch.testing.assert_close(a_raw, a_norm)
