"""Goal relabelling of state-play data: geometric distances inside the episode, rewards, other-episode goals."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from torchrl_playbook.data.goals import GoalRelabel, goal_buffer
from torchrl_playbook.data.state_play import StatePlayData


def _data(lengths=(40, 3, 25)):
    """Windows whose ("next", "observation") is (episode, window number): a goal names where it came from."""
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    window = torch.cat([torch.arange(n) for n in lengths])
    storage = LazyTensorStorage(len(episode))
    td = TensorDict({"observation": torch.zeros(len(episode), 2), "play_index": torch.zeros(len(episode)).long(),
                     ("next", "observation"): torch.stack([episode, window], -1).float(), "episode": episode,
                     "task": torch.zeros_like(episode), "step_count": 10 * window}, batch_size=[len(episode)])
    storage.set(torch.arange(len(episode)), td)
    return StatePlayData(storage=storage, num_windows=len(episode), num_plays=1, horizon=10, tasks=["t"])


def test_goals_follow_the_geometric_distance_and_rewards():
    data = _data()
    rb = goal_buffer(data, 4096, p=0.2, other_episode=0.1, generator=torch.Generator().manual_seed(0))
    batch = torch.cat([rb.sample() for _ in range(10)])
    ep, win = batch["episode"], batch["step_count"] // 10
    goal_ep, goal_win = batch["goal"][:, 0].long(), batch["goal"][:, 1].long()
    other = goal_ep != ep
    assert abs(other.float().mean().item() - 0.1) < 0.01  # the other-episode share
    assert (batch["next", "reward"][other] == 0).all() and (batch["goal_steps"][other] == 0).all()
    same = ~other
    eta = goal_win[same] - win[same] + 1
    assert (eta >= 1).all() and torch.equal(eta, batch["goal_steps"][same])
    last = torch.tensor([39, 2, 24])[ep[same]]
    assert (goal_win[same] <= last).all()  # clipped to the episode's last window
    # far from the episode's end, eta is Geometric(0.2) on {1, 2, ...}: P(1) = 0.2, mean 5
    free = (win[same] + 30 <= last)
    k = eta[free].float()
    assert abs((k == 1).float().mean().item() - 0.2) < 0.02 and abs(k.mean().item() - 5.0) < 0.25
    # reward 1 and done exactly when the goal is this window's own end
    reached = same.clone()
    reached[same] = goal_win[same] == win[same]
    assert torch.equal(batch["next", "reward"].squeeze(-1) == 1, reached)
    assert torch.equal(batch["next", "done"].squeeze(-1), reached)
    assert torch.equal(batch["goal"], batch["next", "goal"])


def test_one_episode_draws_every_goal_from_itself():
    """With a single episode there is no other one: other_episode=1 still gives geometric goals in it."""
    rb = goal_buffer(_data((6,)), 256, p=0.5, other_episode=1.0, generator=torch.Generator().manual_seed(0))
    batch = rb.sample()
    win, goal_win = batch["step_count"] // 10, batch["goal"][:, 1].long()
    assert (goal_win >= win).all() and torch.equal(batch["goal_steps"], goal_win - win + 1)
    assert torch.equal(batch["next", "reward"].squeeze(-1) == 1, goal_win == win) and (goal_win == win).any()


def test_goal_relabelling_refuses_overlapping_windows_and_bad_rates():
    data = _data()
    with pytest.raises(ValueError, match="0 < p <= 1"):
        GoalRelabel(data, p=0.0)
    data.stride = 5
    with pytest.raises(ValueError, match="non-overlapping"):
        GoalRelabel(data)


def test_step_relabelling_and_the_goal_conditioned_baselines_view():
    """GoalRelabel.over_steps on transitions, and _GoalConcat's [state, goal] observations under both keys."""
    from torchrl_playbook.pipeline.plan import _GoalConcat

    data = _data()
    data.storage._storage.set_("observation", data.storage._storage["next", "observation"] - torch.tensor([0., 1.]))
    relabel = GoalRelabel.over_steps(data.storage, data.num_windows, p=0.5, other_episode=0.0,
                                     generator=torch.Generator().manual_seed(0))
    rows = torch.arange(data.num_windows).repeat(20)
    td = _GoalConcat(relabel)(data.storage[rows], rows)
    state, goal = td["observation"][:, :2], td["observation"][:, 2:]
    assert torch.equal(goal, td["next", "observation"][:, 2:]) and torch.equal(goal, td["goal"])
    assert (goal[:, 0] == state[:, 0]).all()  # other_episode=0: always this episode
    reached = td["next", "reward"].squeeze(-1) == 1
    # reward 1 exactly where the goal is the next state, and then done
    assert torch.equal(reached, (goal == td["next", "observation"][:, :2]).all(-1))
    assert torch.equal(reached, td["next", "done"].squeeze(-1))
    assert 0.4 < reached.float().mean() < 0.65  # P(eta = 1) = 0.5, plus the rows at their episode's end


def test_delta_sequences_are_consecutive_windows_of_one_long_enough_episode():
    """``sequence_buffer(L)`` as ``train_delta`` reads it (flat, reshaped to [-1, L]): each row is L consecutive
    windows of one episode, and an episode shorter than L windows is never drawn."""
    data = _data((5, 2, 7))
    rb = data.sequence_buffer(length=3, batch_size=16)
    rows = torch.cat([rb.sample().reshape(-1, 3) for _ in range(50)])
    episode, window = rows["episode"], rows["step_count"] // 10
    assert (episode == episode[:, :1]).all() and (episode != 1).all()
    assert torch.equal(window - window[:, :1], torch.arange(3).expand_as(window))
    assert set(episode[:, 0].tolist()) == {0, 2} and set(window[:, 0].tolist()) == set(range(5))  # every start
