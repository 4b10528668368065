"""Psi (goal-conditioned IQL over plays) on relabelled state-play data: it ranks a state one window from the goal
above a far one."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from torchrl_playbook.data import goal_buffer
from torchrl_playbook.data.state_play import StatePlayData
from torchrl_playbook.objectives.psi import Psi, PsiConfig


def _train(psi, rb, steps, lr=1e-3):
    """Adam on Psi's three losses, the target networks soft-updated after every step."""
    opt = torch.optim.Adam(psi.loss.parameters(), lr)
    for _ in range(steps):
        out = psi.loss_fn(rb.sample())
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        loss.backward()
        opt.step()
        psi.updater.step()


def _chain(episodes=30, windows=12, seed=0):
    """Episodes that walk along a line, one play per window: s_j = j / windows (+ small noise)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.arange(windows).float().repeat(episodes) / windows
    obs = torch.stack([pos, torch.zeros_like(pos)], -1) + 0.01 * torch.randn(len(pos), 2, generator=g)
    nxt = torch.stack([pos + 1 / windows, torch.zeros_like(pos)], -1)
    episode = torch.arange(episodes).repeat_interleave(windows)
    td = TensorDict({"observation": obs, ("next", "observation"): nxt, "play_index": torch.zeros(len(pos)).long(),
                     "episode": episode, "task": torch.zeros_like(episode),
                     "step_count": torch.arange(windows).repeat(episodes) * 10}, batch_size=[len(pos)])
    storage = LazyTensorStorage(len(pos))
    storage.set(torch.arange(len(pos)), td)
    return StatePlayData(storage=storage, num_windows=len(pos), num_plays=2, horizon=10, tasks=["t"])


# the continuous variant's actions: each play's weight vector (inside (0, 1), as sigmoid plays are)
PLAY_WEIGHTS = torch.tensor([[0.9, 0.1], [0.1, 0.9]])


def _psi(variant):
    return Psi(obs_dim=2, num_plays=2, cfg=PsiConfig(hidden=64, tau=0.05, variant=variant), play_weights=PLAY_WEIGHTS)


@pytest.mark.parametrize("variant", ["discrete", "continuous"])
def test_psi_ranks_a_state_near_the_goal_above_a_far_one(variant):
    torch.manual_seed(0)
    data = _chain()
    rb = goal_buffer(data, 256, p=0.3, other_episode=0.1, generator=torch.Generator().manual_seed(1))
    psi = _psi(variant)
    _train(psi, rb, 400)
    goal = torch.tensor([[0.75, 0.0]]).expand(5, 2)
    near = torch.stack([torch.full((5,), 8 / 12), torch.zeros(5)], -1)  # one window before the goal
    far = torch.stack([torch.full((5,), 1 / 12), torch.zeros(5)], -1)  # eight windows before it
    v_near, v_far = psi.distance_value(near, goal), psi.distance_value(far, goal)
    assert (v_near > v_far + 0.05).all(), (v_near, v_far)
    assert psi.q_values(near, goal).shape == (5, 2)


def _stay_or_advance(p_advance: float, episodes: int = 60, windows: int = 12, num_plays: int = 2) -> StatePlayData:
    """Play 1 advances one cell along a line (0.1 per cell), play 0 stays; each window advances with p_advance.
    Plays from 2 on exist but the data never takes them."""
    g = torch.Generator().manual_seed(3)
    rows = []
    for e in range(episodes):
        pos = 0
        for w in range(windows):
            play = int(torch.rand((), generator=g) < p_advance)
            rows.append((e, w, pos, play, pos + play))
            pos += play
    e, w, pos, play, nxt = (torch.tensor(c) for c in zip(*rows))
    obs = torch.stack([pos.float() / 10, torch.zeros(len(pos))], -1)
    td = TensorDict({"observation": obs, ("next", "observation"): torch.stack([nxt.float() / 10, torch.zeros(len(pos))], -1),
                     "play_index": play, "episode": e, "task": torch.zeros_like(e), "step_count": w * 10},
                    batch_size=[len(rows)])
    storage = LazyTensorStorage(len(rows))
    storage.set(torch.arange(len(rows)), td)
    return StatePlayData(storage=storage, num_windows=len(rows), num_plays=num_plays, horizon=10, tasks=["t"])


HERE = torch.tensor([[0.2, 0.0], [0.3, 0.0], [0.4, 0.0]])
AHEAD = HERE + torch.tensor([0.1, 0.0])  # one cell ahead


@pytest.mark.parametrize("variant", ["discrete", "continuous"])
def test_psi_greedy_picks_the_play_that_moves_toward_the_goal(variant):
    """Psi-greedy must choose the advancing play toward a goal one cell ahead, though the data stays more often."""
    from torchrl_playbook.planning import PsiGreedy

    torch.manual_seed(0)
    rb = goal_buffer(_stay_or_advance(0.4), 256, p=0.3, other_episode=0.1, generator=torch.Generator().manual_seed(1))
    psi = _psi(variant)
    _train(psi, rb, 600)
    greedy = PsiGreedy(psi.eval()).td_module()
    chosen = greedy(TensorDict(observation=HERE, goal=AHEAD, batch_size=[3]))["play_index"]
    assert chosen.tolist() == [1, 1, 1]
    # the Q it ranks by is the trained one: at the data's plays it matches the TD target r + gamma (1 - d) V(s', g)
    batch = rb.sample()
    with torch.no_grad():
        q = psi.q_values(batch["observation"], batch["goal"]).gather(-1, batch["play_index"].long()[:, None])[:, 0]
        nxt = batch["next"]
        target = (nxt["reward"].reshape(-1) + 0.99 * (~nxt["done"].reshape(-1)).float()
                  * psi.distance_value(nxt["observation"], nxt["goal"]))
    assert (q - target).abs().mean() < 0.05, (q - target).abs().mean()


def test_psi_policy_weights_the_data_by_advantage():
    """IQL's actor over plays is advantage-weighted regression: toward a goal one cell ahead it advances, though
    the data stays more often (plain goal-conditioned BC would stay). One window is worth about 1 - gamma = 0.01
    of advantage, so the weighting shows at a high temperature; at the default 10 it is nearly BC."""
    from torchrl_playbook.planning import PsiPolicy

    torch.manual_seed(0)
    rb = goal_buffer(_stay_or_advance(0.4), 256, p=0.3, other_episode=0.1, generator=torch.Generator().manual_seed(1))
    chosen = {}
    for temperature in (10.0, 1000.0):
        psi = Psi(obs_dim=2, num_plays=2, cfg=PsiConfig(hidden=64, tau=0.05, temperature=temperature))
        _train(psi, rb, 600)
        actor = PsiPolicy(psi.eval()).td_module()
        chosen[temperature] = actor(TensorDict(observation=HERE, goal=AHEAD, batch_size=[3]))["play_logits"].argmax(-1)
    assert chosen[1000.0].tolist() == [1, 1, 1], chosen
    assert chosen[10.0].tolist() == [0, 0, 0], chosen


def _last_q_bias(psi):
    """The output bias of every trained (and target) copy of Psi's Q network, [copies, N]."""
    for params in (psi.loss.qvalue_network_params, psi.loss.target_qvalue_network_params):
        yield params["module", "net", str(len(psi.qvalue.module.net) - 1), "bias"]


def test_psi_bcq_picks_by_q_among_the_plays_the_actor_supports():
    """Play 2 is never in the data; its Q is raised above every other play's by hand, as an extrapolation can be.
    Psi-greedy then takes it; PsiBCQ (threshold 0.3) still advances toward a goal one cell ahead (the data advances
    40% of the time, stays 60%: both supported); threshold 1 is the actor's argmax, which stays like the data."""
    from torchrl_playbook.planning import PsiBCQ, PsiGreedy

    torch.manual_seed(0)
    rb = goal_buffer(_stay_or_advance(0.4, num_plays=3), 256, p=0.3, other_episode=0.1,
                     generator=torch.Generator().manual_seed(1))
    psi = Psi(obs_dim=2, num_plays=3, cfg=PsiConfig(hidden=64, tau=0.05))
    _train(psi, rb, 600)
    psi.eval()
    with torch.no_grad():
        for bias in _last_q_bias(psi):
            bias[..., 2] += 10.0
    td = TensorDict(observation=HERE, goal=AHEAD, batch_size=[3])
    assert PsiGreedy(psi).td_module()(td.clone())["play_index"].tolist() == [2, 2, 2]
    assert PsiBCQ(psi, 0.3).td_module()(td.clone())["play_index"].tolist() == [1, 1, 1]
    assert PsiBCQ(psi, 1.0).td_module()(td.clone())["play_index"].tolist() == [0, 0, 0]
    assert PsiBCQ(psi, 0.0).td_module()(td.clone())["play_index"].tolist() == [2, 2, 2]
    with pytest.raises(ValueError, match="threshold"):
        PsiBCQ(psi, 1.5)


def test_a_conservative_psi_ranks_a_play_the_data_never_took_below_those_it_did():
    """Play 2 is never in the data and starts with the highest Q (its output bias raised by 2, as an
    extrapolation can be). Plain IQL never trains that output and keeps it first; CQL's term over plays pushes it
    below the data's plays and keeps their ranking: toward a goal ahead, advancing stays first. The term trains
    the loss's own Q copies."""
    argmax = {}
    for conservative in (0.0, 0.01):
        torch.manual_seed(0)
        rb = goal_buffer(_stay_or_advance(0.4, num_plays=3), 256, p=0.3, other_episode=0.1,
                         generator=torch.Generator().manual_seed(1))
        psi = Psi(obs_dim=2, num_plays=3, cfg=PsiConfig(hidden=64, tau=0.05, conservative=conservative))
        with torch.no_grad():
            for bias in _last_q_bias(psi):
                bias[..., 2] += 2.0
        if conservative:
            batch = rb.sample()
            out = psi.loss_fn(batch)
            assert torch.isclose(out["loss_conservative"], conservative * psi.conservative_term(batch))
            out["loss_conservative"].backward()
            assert next(_last_q_bias(psi)).grad is not None  # the trained copies, not self.qvalue's own parameters
        else:
            assert "loss_conservative" not in psi.loss_fn(rb.sample()).keys()
        _train(psi, rb, 600)
        psi.eval()
        with torch.no_grad():
            argmax[conservative] = [psi.q_values(HERE, goal).argmax(-1).tolist()
                                    for goal in (AHEAD, HERE + torch.tensor([0.3, 0.0]))]
    assert argmax[0.0] == [[2, 2, 2]] * 2, argmax
    assert argmax[0.01] == [[1, 1, 1]] * 2, argmax
    with pytest.raises(ValueError, match="conservative"):
        PsiConfig(variant="continuous", conservative=0.1)


@pytest.mark.slow
def test_psi_ranks_near_states_above_far_ones_on_real_play_data(tmp_path):
    """On converted PlayTable-v1 play data (the shipped file's first 60 episodes, a small untrained playbook: the
    plays need not mean anything for the distance), V(s, g) of the last window before the goal exceeds that of
    the episode's first window for most episodes."""
    from pathlib import Path

    from torchrl_playbook.config import DataConfig, PlaybookTrainConfig
    from torchrl_playbook.modules import PlaybookConfig
    from torchrl_playbook.pipeline import Run, build_playbook, convert, load_data

    root = Path(__file__).resolve().parents[1]
    run = Run(dir=tmp_path, progress=False)
    demos = load_data(DataConfig(files=(str(root / "datasets" / "PlayTable-v1.h5"),), max_episodes_per_file=60),
                      run, 10)
    torch.manual_seed(0)
    pb = build_playbook(PlaybookTrainConfig(model=PlaybookConfig(num_plays=8, num_primitives=4, hidden=32)), demos)
    data = convert(pb.eval(), demos, run)
    rb = goal_buffer(data, 256, p=0.2, other_episode=0.1, generator=torch.Generator().manual_seed(1))
    psi = Psi(demos.obs_dim, data.num_plays, PsiConfig(hidden=128, tau=0.05), normalizer=pb.normalizer)
    _train(psi, rb, 800)
    rows = data.storage[: data.num_windows]
    wins = []
    for e in rows["episode"].unique():
        ep = rows[rows["episode"] == e]
        if len(ep) < 6:
            continue
        goal = ep["next", "observation"][-1:]
        near, far = psi.distance_value(ep["observation"][-1:], goal), psi.distance_value(ep["observation"][:1], goal)
        wins.append(bool(near > far))
    assert len(wins) >= 30 and sum(wins) / len(wins) >= 0.8, (sum(wins), len(wins))


def test_the_psi_and_gcbc_stages_train_their_selectors(tmp_path):
    """The pipeline's own stages (not a test loop): ``train_psi`` relabels goals and soft-updates Psi's target Q
    (it ends next to the online Q, where a fresh one is far from it), and Psi-greedy advances toward a goal one
    cell ahead; ``train_gcbc`` stays toward the current state and advances toward a goal three cells ahead, its
    advancing share growing with the goal's distance."""
    from torchrl_playbook.config import GCBCTrainConfig, PsiTrainConfig
    from torchrl_playbook.modules import Playbook, PlaybookConfig
    from torchrl_playbook.pipeline import Run, train_gcbc, train_psi
    from torchrl_playbook.pipeline.plan import build_psi
    from torchrl_playbook.planning import PsiGreedy

    torch.manual_seed(0)
    data = _stay_or_advance(0.4)
    pb = Playbook(PlaybookConfig(obs_dim=2, action_dim=7, num_plays=2, num_primitives=2, hidden=16,
                                 primitive_hidden=8, ib_hidden=8, action_latent_dim=2, state_latent_dim=2))
    run = Run(tmp_path, progress=False)
    model = PsiConfig(hidden=64, tau=0.05)
    psi = train_psi(PsiTrainConfig(model=model, steps=600, batch_size=256, lr=1e-3, goal_p=0.3), data, pb, run)
    assert PsiGreedy(psi).td_module()(TensorDict(observation=HERE, goal=AHEAD, batch_size=[3]))[
        "play_index"].tolist() == [1, 1, 1]
    online, targets = dict(psi.loss.named_parameters()), dict(psi.loss.named_buffers())
    fresh = dict(build_psi(model, 2, pb).loss.named_buffers())
    keys = [k for k in online if k.startswith("qvalue_network_params") and "target_" + k in targets]
    gap = lambda other: torch.cat([(online[k] - other["target_" + k]).flatten() for k in keys]).abs().mean()  # noqa
    assert keys and gap(targets) < 0.05 * gap(fresh), (gap(targets), gap(fresh))
    bc = train_gcbc(GCBCTrainConfig(steps=600, batch_size=256, lr=1e-3, goal_p=0.3, hidden=64), data, pb, run)
    with torch.no_grad():
        advance = [torch.softmax(bc(HERE, goal=HERE + torch.tensor([d, 0.0])), -1)[:, 1] for d in (0.0, 0.1, 0.3)]
    assert (advance[0] < 0.5).all() and (advance[2] > 0.5).all()
    assert (advance[0] < advance[1]).all() and (advance[1] < advance[2]).all()
