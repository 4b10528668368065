"""``evaluate`` and the play scheduler against known answers, on a scripted TorchRL env (no simulator)."""
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_playbook.evaluation import episode_seeds, evaluate
from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.modules.policy import PlayScheduler, make_playbook_policy

D, A, T, H, N = 3, 2, 7, 3, 6

# success steps of an episode, keyed on (reset seed + env index) % 5, and its (success_once, success_at_end)
PATTERNS = {0: {2, 3}, 1: {T - 1}, 2: set(), 3: {4, 5, 6}, 4: {0}}
OUTCOMES = {0: (True, False), 1: (True, True), 2: (False, False), 3: (True, True), 4: (True, False)}


def reward(t, i, success):
    return 0.5 * t + 10.0 * success + i  # exact in float32


class ScriptedEnv(EnvBase):
    """Observation [t, env index, pattern]; success and reward are known functions of seed, env index and t.

    Refuses an unseeded reset and a step past ``max_episode_steps``; records reset seeds, and the play index
    (if any) the policy wrote at every step.
    """

    def __init__(self, num_envs=1):
        super().__init__(batch_size=[num_envs])
        self.n, self.max_episode_steps, self.task = num_envs, T, "Scripted-v0"
        B = (num_envs,)
        self.observation_spec = Composite(observation=Unbounded((*B, D)),
                                          success=Categorical(2, (*B, 1), dtype=torch.bool), shape=B)
        self.action_spec = Bounded(-1.0, 1.0, (*B, A))
        self.reward_spec = Unbounded((*B, 1))
        self.done_spec = Composite(**{k: Categorical(2, (*B, 1), dtype=torch.bool)
                                      for k in ("done", "terminated", "truncated")}, shape=B)
        self._seed, self.reset_seeds, self.plays_seen = None, [], []

    def _set_seed(self, seed):
        self._seed = seed

    def _out(self, success):
        idx = torch.arange(self.n, dtype=torch.float32)
        pattern = torch.tensor([float((self.seed_now + i) % 5) for i in range(self.n)])
        obs = torch.stack([torch.full((self.n,), float(self.t)), idx, pattern], -1)
        false = torch.zeros(self.n, 1, dtype=torch.bool)
        return TensorDict(observation=obs, success=success, done=false, terminated=false, truncated=false,
                          batch_size=[self.n])

    def _reset(self, tensordict=None, **kwargs):
        assert self._seed is not None, "reset without set_seed"
        self.seed_now, self._seed, self.t = self._seed, None, 0
        self.reset_seeds.append(self.seed_now)
        return self._out(torch.zeros(self.n, 1, dtype=torch.bool))

    def _step(self, tensordict):
        assert self.t < T, "stepped past max_episode_steps"
        self.plays_seen.append(tensordict.get("play_index", None))
        t = self.t
        success = torch.tensor([[t in PATTERNS[(self.seed_now + i) % 5]] for i in range(self.n)])
        rew = torch.tensor([[reward(t, i, bool(success[i]))] for i in range(self.n)])
        self.t += 1
        out = self._out(success)
        out.set("reward", rew)
        out.set("truncated", torch.full((self.n, 1), self.t >= T))
        out.set("done", out["truncated"].clone())
        return out


def _zero_policy():
    return TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], A), ["observation"], ["action"])


@pytest.mark.parametrize("num_envs, episodes, seed", [(1, 5, 0), (2, 5, 3), (2, 7, 1)])
def test_evaluate_matches_scripted_outcomes(num_envs, episodes, seed):
    """Per-episode success_once / success_at_end / returns / seeds and the summary equal the hand-computed ones."""
    env = ScriptedEnv(num_envs)
    result = evaluate(_zero_policy(), env, episodes, seed, progress=False)
    rounds = math.ceil(episodes / num_envs)
    seeds = [10**9 + seed * 100_000 + r for r in range(rounds) for _ in range(num_envs)]
    patterns = [(s + j % num_envs) % 5 for j, s in enumerate(seeds)]
    once = [OUTCOMES[p][0] for p in patterns]
    end = [OUTCOMES[p][1] for p in patterns]
    returns = [sum(reward(t, j % num_envs, t in PATTERNS[p]) for t in range(T)) for j, p in enumerate(patterns)]
    assert env.reset_seeds == seeds[::num_envs]  # one seeded reset per round, in order
    assert result.episode_seeds == seeds == episode_seeds(episodes, seed, num_envs)
    assert result.episodes == rounds * num_envs
    assert result.success_once == once and result.success_at_end == end
    assert result.returns == returns
    assert len(set(patterns)) >= 4  # the case covers mid-episode, last-step, never and early-only successes
    s = result.summary()
    assert (s["task"], s["seed"], s["episodes"]) == ("Scripted-v0", seed, rounds * num_envs)
    assert s["success_once"] == pytest.approx(np.mean(once)) and s["success_at_end"] == pytest.approx(np.mean(end))
    assert s["return_mean"] == pytest.approx(np.mean(returns))


def _playbook():
    torch.manual_seed(0)
    return Playbook(PlaybookConfig(obs_dim=D, action_dim=A, horizon=H, num_plays=N, num_primitives=4, hidden=32,
                                   primitive_hidden=16, ib_hidden=16, action_latent_dim=4, state_latent_dim=4))


def _cycling_selector():
    """Call k puts all mass on play 1 + k % (N - 1) (never play 0, the primer's default); records t per call."""
    calls = []

    def logits(obs):
        k = len(calls)
        calls.append(obs[:, 0].tolist())
        out = torch.full((*obs.shape[:-1], N), -1e4)
        out[..., 1 + k % (N - 1)] = 0.0
        return out

    return TensorDictModule(logits, ["observation"], ["play_logits"]), calls


@pytest.mark.parametrize("primer", [True, False])
@pytest.mark.parametrize("deterministic", [True, False])
def test_playbook_policy_in_evaluate_replans_every_h_and_per_episode(primer, deterministic):
    """T=7, H=3: a play is chosen at t = 0, 3, 6 of every episode, held in between, and chosen afresh at the
    first step of episode 2 although episode 1 ended with 2 steps of its play left (with the primer given, or
    without it: evaluate then adds the policy's own)."""
    env = ScriptedEnv(2)
    selector, calls = _cycling_selector()
    policy = make_playbook_policy(_playbook(), selector, spec=env.action_spec)
    eval_env = TransformedEnv(env, policy.make_tensordict_primer()) if primer else env
    evaluate(policy, eval_env, 4, seed=0, deterministic=deterministic, progress=False)
    assert calls == [[t, t] for t in (0.0, 3.0, 6.0)] * 2  # ceil(T/H) = 3 choices per episode, both envs
    plays = [p.tolist() for p in env.plays_seen]
    first, second = [1, 1, 1, 2, 2, 2, 3], [4, 4, 4, 5, 5, 5, 1]  # the play of call k is 1 + k % 5
    assert plays == [[p, p] for p in first + second]


def _mixed_batch():
    """Envs 0 and 2 are due a new play (steps left 0); envs 1 and 3 hold plays 1 and 4 with 2 and 1 steps left."""
    return TensorDict(observation=torch.rand(4, D), play_index=torch.tensor([5, 1, 5, 4]),
                      play_steps_left=torch.tensor([[0], [2], [0], [1]]), batch_size=[4])


def _fixed_selector(logits):
    return TensorDictModule(lambda obs: logits.clone(), ["observation"], ["play_logits"])


def test_scheduler_mixed_batch_deterministic():
    """New envs take the argmax of their logits; holding envs keep their play (even where the logits disagree)
    and count down; play_weights are the chosen plays' vectors."""
    pb = _playbook()
    logits = torch.tensor([[0.0, 0.1, 0.2, 3.0, 0.3, 0.4],    # env 0 -> 3
                           [9.0, 0.0, 0.0, 0.0, 0.0, 0.0],    # env 1 holds 1
                           [0.0, 0.5, 2.0, 1.9, 0.0, 0.0],    # env 2 -> 2
                           [9.0, 0.0, 0.0, 0.0, 0.0, 0.0]])   # env 3 holds 4
    sched = PlayScheduler(_fixed_selector(logits), pb.plays, horizon=H)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = sched(_mixed_batch())
    index = torch.tensor([3, 1, 2, 4])
    assert out["play_index"].tolist() == index.tolist() == out["next", "play_index"].tolist()
    assert out["next", "play_steps_left"].tolist() == [[H - 1], [1], [H - 1], [0]]
    assert torch.equal(out["play_weights"], pb.plays.weights_from_index(index))
    # the env holding 1 step left is due a new play at the step after
    nxt = TensorDict(observation=torch.rand(4, D), play_index=out["next", "play_index"],
                     play_steps_left=out["next", "play_steps_left"], batch_size=[4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out2 = sched(nxt)
    assert out2["play_index"].tolist() == [3, 1, 2, 0]  # env 3 takes the argmax (0) of its row
    assert out2["next", "play_steps_left"].tolist() == [[H - 2], [0], [H - 2], [H - 1]]


def test_scheduler_mixed_batch_random_samples():
    """Under RANDOM new envs sample their play: all mass on one play picks it; spread logits pick several plays
    over many draws where DETERMINISTIC always picks the argmax; holding envs never change."""
    pb = _playbook()
    peaked = torch.full((4, N), -1e4)
    peaked[:, 4] = 0.0
    sched = PlayScheduler(_fixed_selector(peaked), pb.plays, horizon=H)
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        out = sched(_mixed_batch())
    assert out["play_index"].tolist() == [4, 1, 4, 4]
    assert torch.equal(out["play_weights"], pb.plays.weights_from_index(torch.tensor([4, 1, 4, 4])))

    spread = torch.tensor([0.0, 0.3, 0.2, 0.1, 0.0, 0.0]).expand(4, N)  # argmax 1, all plays likely
    sched = PlayScheduler(_fixed_selector(spread), pb.plays, horizon=H)
    chosen = {ExplorationType.RANDOM: set(), ExplorationType.DETERMINISTIC: set()}
    for mode in chosen:
        with set_exploration_type(mode):
            for _ in range(100):
                out = sched(_mixed_batch())
                assert out["play_index"][[1, 3]].tolist() == [1, 4]
                assert out["next", "play_steps_left"].tolist() == [[H - 1], [1], [H - 1], [0]]
                chosen[mode] |= set(out["play_index"][[0, 2]].tolist())
    assert chosen[ExplorationType.DETERMINISTIC] == {1}
    assert len(chosen[ExplorationType.RANDOM]) >= 4


def test_a_selector_that_writes_play_index_drives_the_scheduler():
    """The selector contract: a module writing ``play_index`` (a planner's choice) instead of ``play_logits`` is
    asked every H steps and its play is held; a module writing neither is refused when the policy is built."""
    env = ScriptedEnv(2)
    choose = TensorDictModule(lambda obs: (1 + obs[..., 0].long() % 5), ["observation"], ["play_index"])
    pb = _playbook()
    policy = make_playbook_policy(pb, choose, spec=env.action_spec)
    evaluate(policy, env, 2, seed=0, progress=False)
    plays = [p.tolist() for p in env.plays_seen]
    assert plays == [[p, p] for p in [1, 1, 1, 4, 4, 4, 2]]  # chosen at t = 0, 3, 6 as 1 + t % 5
    with pytest.raises(ValueError, match="must write 'play_logits' or 'play_index'"):
        make_playbook_policy(pb, TensorDictModule(lambda obs: obs, ["observation"], ["scores"]))
