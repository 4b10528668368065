"""Delta (the trajectory transformer over plays) and beam search."""
import itertools

import pytest
import torch

from torchrl_playbook.checks import FieldError
from torchrl_playbook.planning.beam import BeamConfig, BeamSearchPlanner
from torchrl_playbook.planning.delta import (Delta, DeltaConfig, KVCache, QuantileDiscretizer, expand_cache,
                                             reorder_cache, sample_categorical)


def test_quantile_bins_hold_equal_counts_and_decode_inside_their_bin():
    torch.manual_seed(0)
    x = torch.cat([torch.randn(4000, 1), torch.rand(4000, 1) ** 3], 1)
    disc = QuantileDiscretizer(x, bins=10)
    tok = disc.encode(x)
    for d in range(2):
        counts = torch.bincount(tok[:, d], minlength=10)
        assert (counts - 400).abs().max() <= 2
    back = disc.decode(tok)
    for d in range(2):  # a decoded value lies within the range of its bin's members
        for b in range(10):
            members = x[tok[:, d] == b, d]
            assert members.min() - 1e-6 <= back[tok[:, d] == b, d][0] <= members.max() + 1e-6


def _delta(obs_dim=3, plays=4, transitions=3, seed=0, tie_head=False):
    torch.manual_seed(seed)
    states = torch.rand(500, obs_dim)
    return Delta.fit(states, plays, DeltaConfig(layers=2, heads=2, embed=32, bins=8, transitions=transitions,
                                                tie_head=tie_head))


@pytest.mark.parametrize("tie_head", [False, True])
def test_kv_cache_gives_the_logits_of_full_recomputation(tie_head):
    delta = _delta(tie_head=tie_head).eval()
    states, plays = torch.rand(5, 3, 3), torch.randint(0, 4, (5, 3))
    tok = delta.sequence_tokens(states, plays)
    full, _ = delta.gpt(tok)
    logits, cache = delta.gpt(tok[:, :4])  # a prefix, then one token at a time
    steps = [logits]
    for t in range(4, tok.shape[1]):
        logits, cache = delta.gpt(tok[:, t:t + 1], cache)
        steps.append(logits)
    assert torch.allclose(torch.cat(steps, 1), full, atol=1e-5)
    # a reordered cache (beam pruning and expansion) continues the chosen sequences, and leaves the original intact
    logits, cache = delta.gpt(tok[:, :4])
    index = torch.tensor([4, 0, 0])
    picked = reorder_cache(cache, index)
    branch, _ = delta.gpt(tok[index, 4:5], picked)
    assert torch.allclose(branch, full[index, 4:5], atol=1e-5)
    own, _ = delta.gpt(tok[:, 4:5], cache)
    assert torch.allclose(own, full[:, 4:5], atol=1e-5)
    # and the sampling API walks the same positions: the play logits after a state equal the full pass's
    play_logits, cache = delta.start(tok[:, :3])
    ref = delta._masked(full[:, 2:3], 3)[:, 0]
    assert torch.allclose(play_logits, ref, atol=1e-5)
    assert torch.isinf(play_logits[:, 4:]).all() and torch.isfinite(play_logits[:, :4]).all()  # 4 plays of 8 ids


def test_an_expanded_cache_shares_keys_and_gives_the_logits_of_full_recomputation(monkeypatch):
    """Beam search's sequences continue one context, and a beam's expansions continue the beam: ``expand`` keeps
    what they share once (a level), ``select`` copies what pruning keeps; every token sees the logits of running
    its whole sequence anew."""
    monkeypatch.setattr(KVCache, "share_from", 1)  # share at these few sequences too
    delta = _delta().eval()
    states, plays = torch.rand(1, 3, 3), torch.randint(0, 4, (1, 3))
    head = delta.sequence_tokens(states, plays)[:, :3]  # the context every sequence shares
    tails = torch.randint(0, delta.vocab, (6, 9))
    whole = torch.cat([head.expand(6, -1), tails], 1)
    full, _ = delta.gpt(whole)
    _, cache = delta.gpt(head)
    cache = expand_cache(cache, 6)
    assert [k.shape[:3] for k, _ in cache.shared[0]] == [(1, 2, 3)] and cache.own == 0
    logits, cache = delta.gpt(tails[:, :2], cache)  # several new tokens at once (causal among them)
    steps = [logits]
    for t in range(2, 4):  # then one at a time
        logits, cache = delta.gpt(tails[:, t:t + 1], cache)
        steps.append(logits)
    assert torch.allclose(torch.cat(steps, 1), full[:, 3:7], atol=1e-5)
    keep = torch.tensor([5, 1, 1])  # pruning: the kept sequences' own keys are copied, the context stays shared
    cache = reorder_cache(cache, keep)
    assert cache.shared[0][0][0].shape[0] == 1 and cache.own == 4
    cache = expand_cache(cache, 2)  # each kept sequence continued twice: its keys become a level of 3 groups
    assert [k.shape[0] for k, _ in cache.shared[0]] == [1, 3] and cache.own == 0
    child = keep.repeat_interleave(2)  # the 6 continuations' sequences
    tail = torch.randint(0, delta.vocab, (6, 3))
    cont = torch.cat([head.expand(6, -1), tails[child, :4], tail], 1)
    ref, _ = delta.gpt(cont)
    logits, cache = delta.gpt(tail[:, :2], cache)
    assert torch.allclose(logits, ref[:, 7:9], atol=1e-5)
    picked = reorder_cache(cache, torch.tensor([4, 0]))  # the per-beam level is merged into the copies
    assert [k.shape[0] for k, _ in picked.shared[0]] == [1] and picked.own == 6
    last, _ = delta.gpt(tail[[4, 0], 2:3], picked)
    assert torch.allclose(last, ref[[4, 0], 9:10], atol=1e-5)
    monkeypatch.setattr(KVCache, "share_from", 32)  # below it, continuations get copies
    few = expand_cache(picked, 2)
    assert [k.shape[0] for k, _ in few.shared[0]] == [1] and few.own == 7 and len(few.keys[0]) == 4


def test_beam_search_plans_the_same_with_a_shared_cache_as_with_a_copy_per_beam(monkeypatch):
    """The shared levels change what is stored, not what the search computes: with the same draws, the plan and
    its imagined states equal those of a cache in which every beam holds its own copy."""
    monkeypatch.setattr(KVCache, "share_from", 1)
    delta = _delta(transitions=5).eval()
    q = lambda s, g: -(s - g).abs().sum(-1, keepdim=True).expand(-1, 4)  # noqa: E731
    planner = BeamSearchPlanner(delta, q, BeamConfig(width=6, expansion=2, horizon=2, context=2))
    now, goal, context = torch.rand(3), torch.rand(3), (torch.rand(2, 3), torch.tensor([1, 3]))
    torch.manual_seed(3)
    shared = planner.plan(now, goal, context)
    monkeypatch.setattr(KVCache, "share_from", 10 ** 9)  # every expansion copies
    torch.manual_seed(3)
    copied = planner.plan(now, goal, context)
    assert shared[0] == copied[0] and torch.equal(shared[1], copied[1])
    assert torch.allclose(shared[2], copied[2])


def test_likeliest_states_are_greedy_token_by_token_and_reach_beam_search(monkeypatch):
    """``likeliest``: each state token is the argmax of Delta's logits given the tokens before it (decoded one at
    a time here), whatever the generator; ``states="likeliest"`` passes it from beam search; the three planners'
    configs refuse another value."""
    from torchrl_playbook.planning.mcts import MCTSConfig
    from torchrl_playbook.planning.trajectory import TTPlanConfig

    delta = _delta(transitions=5).eval()
    state, plays = torch.rand(2, 3), torch.tensor([1, 2])

    def prefix():  # a state's 3 tokens, then a play at position 3: the logits of position 4
        _, cache = delta.start(delta.state_tokens(state))
        return delta.step(delta.play_token(plays), cache, 3)

    toks = [delta.sample_state(*prefix(), 4, torch.Generator().manual_seed(g), likeliest=True)[0] for g in (0, 1)]
    assert torch.equal(toks[0], toks[1])
    logits, cache = prefix()
    greedy = []
    for d in range(3):  # the same decode written out: argmax, feed it, the next logits
        greedy.append(delta.to_global(logits.argmax(-1), 4 + d))
        logits, cache = delta.step(greedy[-1], cache, 4 + d)
    assert torch.equal(torch.stack(greedy, -1), toks[0])
    seen = []
    real = type(delta).sample_tokens

    def spy(self, logits, cache, position, count, generator=None, likeliest=False):
        seen.append(likeliest)
        return real(self, logits, cache, position, count, generator, likeliest)

    monkeypatch.setattr(type(delta), "sample_tokens", spy)
    q = lambda s, g: -(s - g).abs().sum(-1, keepdim=True).expand(-1, 4)  # noqa: E731
    BeamSearchPlanner(delta, q, BeamConfig(width=4, expansion=2, horizon=2, states="likeliest")).plan(
        torch.rand(3), torch.rand(3))
    assert seen and all(seen)
    for config in (BeamConfig, MCTSConfig, TTPlanConfig):
        with pytest.raises(FieldError, match="states"):
            config(states="mode")


def test_categorical_sampling_follows_the_probabilities_and_never_draws_an_impossible_entry():
    probs = torch.tensor([[0.0, 0.2, 0.0, 0.8], [0.5, 0.0, 0.5, 0.0], [0.0, 0.0, 0.0, 1.0]]).repeat(4000, 1)
    draws = sample_categorical(probs, torch.Generator().manual_seed(0)).view(4000, 3)
    counts = torch.stack([torch.bincount(draws[:, r], minlength=4) for r in range(3)]) / 4000
    assert (counts[probs[:3] == 0] == 0).all()
    assert torch.allclose(counts, probs[:3], atol=0.03)
    with pytest.raises(ValueError, match="sums to 0"):
        sample_categorical(torch.softmax(torch.full((2, 3), -float("inf")), -1))


@pytest.mark.parametrize("tie_head", [False, True])
def test_delta_overfits_a_tiny_sequence_set(tie_head):
    delta = _delta(tie_head=tie_head)
    states = torch.rand(4, 3, 3, generator=torch.Generator().manual_seed(0))
    states[:, 0, 0] = torch.tensor([0.06, 0.31, 0.56, 0.81])  # first tokens apart: every next token determined
    plays = torch.tensor([[0, 1, 2], [3, 2, 1], [1, 1, 0], [2, 0, 3]])
    opt = torch.optim.Adam(delta.gpt.parameters(), 3e-3)
    first = float(delta.loss(states, plays).detach())
    for _ in range(300):
        loss = delta.loss(states, plays)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.05 < first
    # greedy decoding from each sequence's first state and play reproduces its next state's tokens
    delta.eval()
    tok = delta.sequence_tokens(states, plays)
    logits, cache = delta.start(tok[:, :3])
    assert torch.equal(delta.to_global(logits.argmax(-1), 3), tok[:, 3])
    logits, cache = delta.step(tok[:, 3], cache, 3)
    assert torch.equal(delta.to_global(logits.argmax(-1), 4), tok[:, 4])


def test_a_tied_head_scores_each_bin_and_play_by_its_own_input_embedding():
    """--delta.tie-head: no head of its own; the logit of bin b of state dimension d (of play p) is the final
    hidden state times the embedding of the token that bin (play) is, and gradients reach the embedding from it."""
    delta = _delta(tie_head=True).eval()
    assert delta.gpt.head is None and not any(name.startswith("gpt.head") for name, _ in delta.named_parameters())
    states, plays = torch.rand(2, 3, 3), torch.randint(0, 4, (2, 3))
    tok = delta.sequence_tokens(states, plays)
    logits, _ = delta.gpt(tok, keep_cache=False)
    hidden = {}
    delta.gpt.ln.register_forward_hook(lambda m, i, o: hidden.setdefault("h", o))
    delta.gpt(tok, keep_cache=False)
    E = delta.gpt.tok.weight
    for t in (0, 1, 2, 3, 6):  # outputs predicting dims 1, 2, the play, state 1's dim 0, state 1's play
        slot = (t + 1) % delta.stride
        count = 4 if slot == delta.obs_dim else 8
        ids = delta.offset[slot] + torch.arange(count)
        torch.testing.assert_close(logits[:, t, :count], hidden["h"][:, t] @ E[ids].T)
    delta.gpt(tok, keep_cache=False)[0][0, 0, 3].backward()  # the logit of bin 3 of dimension 1
    assert delta.gpt.tok.weight.grad[delta.offset[1] + 3].abs().sum() > 0
    state_dict = delta.state_dict()
    assert "gpt.head_ids" in state_dict and "gpt.head" not in state_dict
    assert "gpt.head" in _delta().state_dict()  # the default keeps its per-position heads


def test_delta_dropout_acts_in_training_only():
    states, plays = torch.rand(2, 3, 3), torch.randint(0, 4, (2, 3))
    plain = _delta(transitions=3)
    torch.manual_seed(0)
    dropped = Delta.fit(torch.rand(500, 3), 4, DeltaConfig(layers=2, heads=2, embed=32, bins=8, transitions=3,
                                                           dropout=0.5))
    dropped.load_state_dict(plain.state_dict())
    tok = plain.sequence_tokens(states, plays)
    assert torch.equal(plain.train().gpt(tok, keep_cache=False)[0], plain.eval().gpt(tok, keep_cache=False)[0])
    assert torch.equal(dropped.eval().gpt(tok, keep_cache=False)[0], plain.gpt(tok, keep_cache=False)[0])
    assert not torch.allclose(dropped.train().gpt(tok, keep_cache=False)[0], plain.gpt(tok, keep_cache=False)[0])


def test_delta_loss_counts_only_the_real_tokens_of_padded_sequences():
    """All tokens real: the plain loss. Padding: its values change nothing, and the loss is the mean over exactly
    the real tokens (here: the first sequence whole, the second's first state and play, and its next state)."""
    delta = _delta(transitions=3).eval()
    states, plays = torch.rand(2, 3, 3), torch.randint(0, 4, (2, 3))
    ones = torch.ones(2, 3, dtype=torch.bool)
    assert torch.allclose(delta.loss(states, plays, ones, ones), delta.loss(states, plays))
    state_real = torch.tensor([[True] * 3, [True, True, False]])
    play_real = torch.tensor([[True] * 3, [True, False, False]])
    masked = delta.loss(states, plays, state_real, play_real)
    other_states, other_plays = states.clone(), plays.clone()
    other_states[1, 2], other_plays[1, 1:] = torch.rand(3), (plays[1, 1:] + 1) % 4
    assert torch.equal(delta.loss(other_states, other_plays, state_real, play_real), masked)
    tok = delta.sequence_tokens(states, plays)
    logits, _ = delta.gpt(tok[:, :-1], keep_cache=False)
    logp = torch.log_softmax(delta._masked(logits, 1), -1)
    pos = torch.arange(1, tok.shape[1]) % delta.stride
    nll = -logp.gather(-1, (tok[:, 1:] - delta.offset[pos]).unsqueeze(-1)).squeeze(-1)  # [2, 11]
    # sequence 1's real targets: state 0's last two tokens, play 0, state 1's three tokens
    expected = (nll[0].sum() + nll[1, :6].sum()) / (11 + 6)
    assert torch.allclose(masked, expected)
    with pytest.raises(ValueError, match="both state_real and play_real"):
        delta.loss(states, plays, state_real)
    # token_nll: the same terms, split into state and play targets (targets 2, 6, 10 of a sequence are plays)
    split = delta.token_nll(states, plays, state_real, play_real)
    play_at = [2, 6, 10]
    state_at = [j for j in range(11) if j not in play_at]
    torch.testing.assert_close(split["play"], torch.cat([nll[0, play_at], nll[1, [2]]]))
    torch.testing.assert_close(split["state"], torch.cat([nll[0, state_at], nll[1, [0, 1, 3, 4, 5]]]))
    assert split["state_dim"].tolist() == [1, 2, 0, 1, 2, 0, 1, 2] + [1, 2, 0, 1, 2]
    whole = delta.token_nll(states, plays)
    assert len(whole["state"]) == 2 * 8 and len(whole["play"]) == 2 * 3
    torch.testing.assert_close(torch.cat([whole["state"], whole["play"]]).mean(), delta.loss(states, plays))


class _ToyDelta:
    """A deterministic stand-in with Delta's sampling interface: a 1-D state on a grid of 16 cells, and play p
    moves it by MOVES[p] cells (every sequence of plays can be enumerated)."""

    MOVES = torch.tensor([-1, 1, 3])
    num_plays, obs_dim, state_dim = 3, 1, 1

    def max_transitions(self):
        return 10

    def state_tokens(self, s):
        return s.round().long().clamp(0, 15)

    def decode_state(self, tok):
        return tok.float()

    def play_token(self, play):
        return play

    def _play_logits(self, n):
        return torch.zeros(n, self.num_plays)  # uniform over plays

    def start(self, tokens):
        return self._play_logits(len(tokens)), [(tokens[:, -1:].float(), tokens[:, -1:].float())]

    def step(self, token, cache, position):
        return token, [(cache[0][0], token[:, None].float())]  # remember the play

    def sample_state(self, play, cache, position, generator=None, likeliest=False):
        state = (cache[0][0][:, 0].long() + self.MOVES[play]).clamp(0, 15)
        return state[:, None], self._play_logits(len(state)), [(state[:, None].float(), state[:, None].float())]


def test_beam_search_returns_the_best_enumerable_sequence():
    toy = _ToyDelta()
    goal = torch.tensor([9.0])
    q = lambda s, g: -(s + toy.MOVES.float()[None] - g).abs()  # noqa: E731  Q(s, g, p): distance after play p
    # one root expanding every play, 27 beams: all 27 sequences are kept, an exhaustive search
    planner = BeamSearchPlanner(toy, q, BeamConfig(width=27, expansion=3, horizon=3, score="last", roots=1))
    start = torch.tensor([2.0])
    first, plays, states = planner.plan(start, goal)
    # brute force: the sequence whose last state is nearest the goal (by the same score)
    best = max(itertools.product(range(3), repeat=3),
               key=lambda seq: float(q(torch.tensor([[min(15, max(0, 2 + sum(int(toy.MOVES[p]) for p in seq)))]]).float(),
                                       goal[None]).max()))
    end = lambda seq: float(2 + sum(int(toy.MOVES[p]) for p in seq))  # noqa: E731
    assert float(q(states[-1:], goal[None]).max()) == float(q(torch.tensor([[end(best)]]), goal[None]).max())
    assert states[0].item() == 2.0 and states.shape == (4, 1) and len(plays) == 3
    assert states[-1].item() == end(plays.tolist())
    # with one beam and one play per expansion the search is a single random rollout, not a search
    narrow = BeamSearchPlanner(toy, q, BeamConfig(width=1, expansion=1, horizon=3))
    rollouts = set()
    for seed in range(8):
        torch.manual_seed(seed)
        _, seq, imagined = narrow.plan(start, goal)
        assert len(seq) == 3 and imagined[-1].item() == min(15.0, max(0.0, end(seq.tolist())))  # the toy's walls
        rollouts.add(tuple(seq.tolist()))
    assert len(rollouts) > 1  # sampled, so the seeds give different rollouts


class _ToyDeltaNoJump(_ToyDelta):
    """The toy whose play probabilities never propose play 2 (the jump of +3)."""

    def _play_logits(self, n):
        return torch.tensor([0.0, 0.0, -float("inf")]).expand(n, 3)


def test_beam_search_starts_from_width_roots_of_independent_rollouts():
    """By default the search starts from ``width`` copies of the current state (the trajectory transformer's
    ``beam_plan``): with one play sampled per beam it is the best of ``width`` independent rollouts of Delta,
    which here finds a sequence ending on the goal (3 of the 27 sequences do) in every seed. From a single root
    the same settings are one rollout, and the first play is whatever Delta sampled."""
    toy = _ToyDelta()
    goal, start = torch.tensor([9.0]), torch.tensor([2.0])
    q = lambda s, g: -(s - g).abs().expand(-1, 3)  # noqa: E731  a state's value: its distance to the goal
    ends, firsts = set(), set()
    for seed in range(10):
        wide = BeamSearchPlanner(toy, q, BeamConfig(width=64, expansion=1, horizon=3),
                                 generator=torch.Generator().manual_seed(seed))
        first, plays, states = wide.plan(start, goal)
        assert states[-1].item() == 9.0 and sorted(plays.tolist()) == [1, 2, 2] and first == int(plays[0])
        one = BeamSearchPlanner(toy, q, BeamConfig(width=64, expansion=1, horizon=3, roots=1),
                                generator=torch.Generator().manual_seed(seed))
        first, _, states = one.plan(start, goal)
        ends.add(states[-1].item())
        firsts.add(first)
    assert len(ends) > 1 and firsts == {0, 1, 2}
    with pytest.raises(FieldError, match="roots"):
        BeamConfig(roots=0)


def test_beam_search_scored_by_first_is_q_greedy_over_the_roots_sampled_plays():
    """With ``score="first"`` the chosen play is the best by Q(s_t, g, .) of the ``roots`` x ``expansion`` plays
    sampled from Delta at the current state, whatever the horizon: the imagined futures never change it. Here Q's
    best play (+3 toward the goal) is one Delta never proposes, so the search takes the next best of those it
    samples."""
    toy = _ToyDeltaNoJump()
    goal, start = torch.tensor([9.0]), torch.tensor([2.0])
    q = lambda s, g: -(s + toy.MOVES.float()[None] - g).abs()  # noqa: E731
    assert int(q(start[None], goal[None]).argmax()) == 2  # Psi-greedy's play
    for horizon in (1, 2, 4):
        planner = BeamSearchPlanner(toy, q, BeamConfig(width=64, expansion=2, horizon=horizon, score="first"),
                                    generator=torch.Generator().manual_seed(horizon))
        first, plays, _ = planner.plan(start, goal)
        assert first == 1 and len(plays) == horizon
    # one root sampling one play: the search executes Delta's sample, Q never chooses
    firsts = {BeamSearchPlanner(toy, q, BeamConfig(expansion=1, horizon=3, score="first", roots=1),
                                generator=torch.Generator().manual_seed(seed)).plan(start, goal)[0] for seed in range(20)}
    assert firsts == {0, 1}
    # 64 roots sampling one play each: both proposable plays are drawn, and Q takes the better
    firsts = {BeamSearchPlanner(toy, q, BeamConfig(expansion=1, horizon=3, score="first"),
                                generator=torch.Generator().manual_seed(seed)).plan(start, goal)[0] for seed in range(20)}
    assert firsts == {1}


class _ToyDeltaOnePlay(_ToyDelta):
    """The toy whose play probabilities put everything on play 1."""

    def _play_logits(self, n):
        return torch.tensor([-float("inf"), 0.0, -float("inf")]).expand(n, 3)


def test_beam_search_never_expands_a_play_of_probability_zero():
    """Expanding more plays than have nonzero probability: ``torch.multinomial`` without replacement then returns
    zero-probability plays; the search expands the likeliest one again instead, so every plan is Delta's."""
    toy = _ToyDeltaOnePlay()
    q = lambda s, g: -(s + toy.MOVES.float()[None] - g).abs()  # noqa: E731  prefers play 2 (+3) toward 9
    for seed in range(5):
        planner = BeamSearchPlanner(toy, q, BeamConfig(width=8, expansion=3, horizon=3),
                                    generator=torch.Generator().manual_seed(seed))
        first, plays, _ = planner.plan(torch.tensor([2.0]), torch.tensor([9.0]))
        assert first == 1 and plays.tolist() == [1, 1, 1]
    from torchrl_playbook.planning.trajectory import TTPlanConfig

    for config in (BeamConfig, TTPlanConfig):  # a typo is refused with the config, not met after training
        with pytest.raises(FieldError, match="score"):
            config(score="best")


def test_planners_score_states_by_psis_v_with_value_v():
    """With ``value="v"`` beam search and MCTS rank imagined states by the given V(s, g), not by max over plays of
    Q: here Q points at one cell and V at another, and each planner's plan ends where its value says."""
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    toy = _ToyDelta()
    goal = torch.tensor([9.0])
    q = lambda s, g: -(s + toy.MOVES.float()[None] - g).abs()  # noqa: E731  best near the goal, cell 9
    v = lambda s, g: -(s[:, 0] - 3.0).abs()  # noqa: E731  best at cell 3
    start = torch.tensor([2.0])
    by_q = BeamSearchPlanner(toy, q, BeamConfig(width=27, expansion=3, horizon=3, score="last"))
    by_v = BeamSearchPlanner(toy, q, BeamConfig(width=27, expansion=3, horizon=3, score="last", value="v"),
                             state_value=v)
    end_q = by_q.plan(start, goal)[2][-1:]  # three plays from 2 end on odd cells: best max Q is -1 (5, 7, 9, 11)
    assert float(q(end_q, goal[None]).max()) == -1.0 and end_q.item() != 3.0
    assert by_v.plan(start, goal)[2][-1].item() == 3.0
    with pytest.raises(ValueError, match="state value"):
        BeamSearchPlanner(toy, q, BeamConfig(value="v"))
    with pytest.raises(FieldError, match="value"):
        BeamConfig(value="q")
    grid = _GridDelta([[1, 0], [0, 1]])
    q2 = lambda s, g: torch.cat([-(s + m.float() - g).abs().sum(-1, keepdim=True) for m in grid.moves], -1)  # noqa: E731
    v2 = lambda s, g: -(s - torch.tensor([0.0, 2.0])).abs().sum(-1)  # noqa: E731  V wants (0, 2); Q wants the goal (2, 0)
    cfg = MCTSConfig(iterations=40, depth=2)
    steps_q, _ = MCTSPlanner([PlanningSet(grid, q2)], cfg).plan(torch.zeros(2), torch.tensor([2.0, 0.0]))
    steps_v, states_v = MCTSPlanner([PlanningSet(grid, q2, state_value=v2)], MCTSConfig(iterations=40, depth=2, value="v")
                                    ).plan(torch.zeros(2), torch.tensor([2.0, 0.0]))
    assert steps_q[0] == (0, 0) and steps_v[0] == (0, 1), (steps_q, steps_v)  # toward x by Q, toward y by V
    assert states_v[-1].tolist() == [0.0, 2.0]
    with pytest.raises(ValueError, match="state value"):
        MCTSPlanner([PlanningSet(grid, q2)], MCTSConfig(value="v"))


def test_beam_search_puts_the_context_before_the_current_state():
    delta = _delta(transitions=5).eval()
    seen = []
    start = delta.start
    delta.start = lambda tokens: seen.append(tokens) or start(tokens)
    planner = BeamSearchPlanner(delta, lambda s, g: -(s - g).abs().sum(-1, keepdim=True).expand(-1, 4),
                                BeamConfig(width=4, expansion=2, horizon=2, context=3))
    assert planner.context == 2  # 5 transitions: 2 earlier + the current state + 2 ahead
    past, plays, now = torch.rand(3, 3), torch.tensor([1, 3, 0]), torch.rand(3)
    planner.plan(now, torch.zeros(3), (past, plays))
    expected = torch.cat([delta.sequence_tokens(past[None, 1:], plays[None, 1:]), delta.state_tokens(now[None])], 1)
    assert torch.equal(seen[-1], expected)  # the last 2 transitions, then the current state
    planner.plan(now, torch.zeros(3))
    assert torch.equal(seen[-1], delta.state_tokens(now[None]))
    with torch.no_grad():  # and Delta's play logits after it are those of the full sequence
        full, _ = delta.gpt(expected)
    assert torch.allclose(start(expected)[0], delta._masked(full[:, -1:], expected.shape[1])[:, 0], atol=1e-5)


class _GridDelta:
    """A deterministic 2-D stand-in with Delta's interface: play p moves the state by MOVES[p] on a 0..5 grid."""

    obs_dim = 2

    def __init__(self, moves):
        self.moves = torch.tensor(moves, dtype=torch.long)
        self.num_plays = len(moves)

    def state_tokens(self, s):
        return s.round().long()

    def decode_state(self, tok):
        return tok.float()

    def play_token(self, play):
        return play

    def start(self, tokens):
        return torch.zeros(len(tokens), self.num_plays), {"state": tokens}

    def step(self, token, cache, position):
        return token, dict(cache, play=token)

    def sample_state(self, logits, cache, position, generator=None, likeliest=False):
        state = (cache["state"] + self.moves[cache["play"]]).clamp(0, 5)
        return state, torch.zeros(len(state), self.num_plays), {"state": state}


def test_mcts_mixes_two_planning_sets_when_only_the_mix_reaches_the_goal():
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    goal = torch.tensor([2.0, 1.0])
    dist = lambda s, g: -(s - g).abs().sum(-1, keepdim=True)  # noqa: E731  the value of being at s
    along_x = _GridDelta([[1, 0], [2, 0]])  # set 0: plays 0, 1 move along x
    along_y = _GridDelta([[0, 1], [0, 2]])  # set 1: plays 2, 3 (offset 2) move along y
    # Psi_i: Q(s, g, play) = the value after the set's own play
    q_x = lambda s, g: torch.cat([dist(s + m.float(), g) for m in along_x.moves], -1)  # noqa: E731
    q_y = lambda s, g: torch.cat([dist(s + m.float(), g) for m in along_y.moves], -1)  # noqa: E731
    start = torch.tensor([0.0, 0.0])
    both = MCTSPlanner([PlanningSet(along_x, q_x, 0), PlanningSet(along_y, q_y, 2)], MCTSConfig(iterations=40, depth=3))
    steps, states = both.plan(start, goal)
    reached = [bool((s == goal).all()) for s in states]
    assert any(reached), (steps, states)
    used = {i for i, _ in steps[: reached.index(True)]}
    assert used == {0, 1}  # the plan to the goal takes plays of both sets
    assert int(both(start[None], goal[None])) in (0, 1, 2, 3)
    only_x = MCTSPlanner([PlanningSet(along_x, q_x, 0)], MCTSConfig(iterations=40, depth=3))
    _, states = only_x.plan(start, goal)
    assert not any(bool((s == goal).all()) for s in states)  # one set alone cannot reach it


def test_mcts_last_and_gain_critics_stop_an_overrating_set_from_winning_the_search():
    """Set 0's Psi rates every state alike and above any real value (as a Psi that never saw the goal may); its
    plays cannot reach the goal. Valued by their own Psi, set 0's leaves win and the plan never leaves set 0;
    valued by the last set's Psi (over every play, as an extended playbook's newest set is), or by each set's gain
    over its value at the root, the plan heads for the goal with set 1's plays."""
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    goal, start = torch.tensor([0.0, 4.0]), torch.tensor([0.0, 0.0])
    dist = lambda s, g: -(s - g).abs().sum(-1, keepdim=True)  # noqa: E731
    along_x = _GridDelta([[1, 0], [2, 0]])  # set 0: plays 0, 1
    every = _GridDelta([[1, 0], [2, 0], [0, 1], [0, 2]])  # set 1: plays 0-3, the same 0, 1 and two along y
    q_flat = lambda s, g: torch.ones(len(s), 2)  # noqa: E731  above every real value (<= 0)
    q_every = lambda s, g: torch.cat([dist(s + m.float(), g) for m in every.moves], -1)  # noqa: E731
    sets = [PlanningSet(along_x, q_flat, 0), PlanningSet(every, q_every, 0)]
    for critic in ("own", "last", "gain"):
        planner = MCTSPlanner(sets, MCTSConfig(iterations=40, depth=3, critic=critic))
        steps, states = planner.plan(start, goal)
        closest = min(float((s - goal).abs().sum()) for s in states)
        if critic == "own":  # the over-rating set took the whole plan, which never nears the goal
            assert all(i == 0 for i, _ in steps) and closest == 4, (steps, states)
            assert int(planner(start[None], goal[None])) in (0, 1)
        else:
            assert closest <= 1 and int(planner(start[None], goal[None])) in (2, 3), (critic, steps, states)
    one = [MCTSPlanner([sets[1]], MCTSConfig(iterations=40, depth=3, critic=c)).plan(start, goal)[0]
           for c in ("own", "gain")]
    assert one[0] == one[1]  # over one set the gain is the own value less a constant: the same search
    with pytest.raises(ValueError, match="critic"):
        MCTSPlanner([PlanningSet(every, q_every, 0), PlanningSet(along_x, q_flat, 2)], MCTSConfig(critic="last"))
    with pytest.raises(ValueError, match="critic"):
        MCTSConfig(critic="newest")


def test_mcts_goal_support_keeps_a_set_off_goals_its_data_never_reached():
    """Set 0's data stays on the row y = 0, and its Psi over-rates every goal (as a Psi extrapolating to a goal
    its data never reached may); set 1's data covers the grid. Over both sets the over-rating set takes the plan;
    with ``goal_support`` a goal off the row is searched over set 1 alone, which reaches it, while a goal on the
    row keeps both sets in the search. The supporting sets follow each box, widened by the share asked for."""
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet, search_suffix

    start = torch.tensor([0.0, 0.0])
    dist = lambda s, g: -(s - g).abs().sum(-1, keepdim=True)  # noqa: E731
    along_x = _GridDelta([[1, 0], [2, 0]])
    every = _GridDelta([[1, 0], [2, 0], [0, 1], [0, 2]])
    q_flat = lambda s, g: torch.ones(len(s), 2)  # noqa: E731
    q_every = lambda s, g: torch.cat([dist(s + m.float(), g) for m in every.moves], -1)  # noqa: E731
    row = dict(state_low=torch.tensor([0.0, 0.0]), state_high=torch.tensor([5.0, 0.0]))
    grid = dict(state_low=torch.tensor([0.0, 0.0]), state_high=torch.tensor([5.0, 5.0]))
    sets = [PlanningSet(along_x, q_flat, 0, **row), PlanningSet(every, q_every, 0, **grid)]
    off_row = torch.tensor([0.0, 4.0])
    steps, _ = MCTSPlanner(sets, MCTSConfig(iterations=40, depth=3)).plan(start, off_row)
    assert all(i == 0 for i, _ in steps)  # the over-rating set wins without the support
    gated = MCTSPlanner(sets, MCTSConfig(iterations=40, depth=3, goal_support=0.05))
    steps, states = gated.plan(start, off_row)
    assert all(i == 1 for i, _ in steps) and min(float((s - off_row).abs().sum()) for s in states) <= 1
    assert gated.supporting_sets(torch.tensor([3.0, 0.0])) == [0, 1]
    assert gated.supporting_sets(torch.tensor([3.0, 0.2])) == [0, 1]  # inside the row's box widened by 5% of 5
    assert gated.supporting_sets(torch.tensor([3.0, 0.3])) == [1]
    assert gated.supporting_sets(torch.tensor([9.0, 9.0])) == [0, 1]  # in no box: every set
    on_row = torch.tensor([3.0, 0.0])  # the same planner after an off-row goal: both sets again, as without it
    assert set(gated.search(start, on_row).set_visits) == {0, 1}
    torch.manual_seed(0)
    plain = MCTSPlanner(sets, MCTSConfig(iterations=40, depth=3)).plan(start, on_row)
    torch.manual_seed(0)
    assert gated.plan(start, on_row)[0] == plain[0]
    with pytest.raises(ValueError, match="shape"):
        gated.supporting_sets(torch.zeros(3))
    MCTSPlanner([PlanningSet(along_x, q_flat, 0)], MCTSConfig(goal_support=0.05))  # one set: no range needed
    assert search_suffix(gated.cfg, 2) == "_support0.05" and search_suffix(gated.cfg, 1) == ""
    with pytest.raises(ValueError, match="state range"):
        MCTSPlanner([PlanningSet(along_x, q_flat, 0), sets[1]], MCTSConfig(goal_support=0.05))
    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="goal.support"):
            MCTSConfig(goal_support=bad)


def test_mcts_normalized_values_choose_the_set_that_nears_the_goal():
    """Both Psis honest but their values packed into 0.96 +- 0.008 (as Psi's max Q on the play table): UCB's
    exploration term dwarfs them and the root splits its visits evenly between a set that can reach the goal and
    one that cannot; min-max normalized (MuZero's), the values steer the visits to the set that nears the goal."""
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    goal, start = torch.tensor([0.0, 4.0]), torch.tensor([0.0, 0.0])
    dist = lambda s, g: -(s - g).abs().sum(-1, keepdim=True)  # noqa: E731
    narrow = lambda d: lambda s, g: (  # noqa: E731
        0.96 + 0.001 * torch.cat([dist(s + m.float(), g) for m in d.moves], -1))
    along_x, along_y = _GridDelta([[1, 0], [2, 0]]), _GridDelta([[0, 1], [0, 2]])
    sets = [PlanningSet(along_x, narrow(along_x), 0), PlanningSet(along_y, narrow(along_y), 2)]
    visits = {norm: MCTSPlanner(sets, MCTSConfig(iterations=16, depth=3, normalize=norm)).search(start, goal).set_visits
              for norm in (False, True)}
    assert visits[False] == {0: 8, 1: 8}
    assert visits[True][1] >= 3 * visits[True][0], visits


def test_every_goal_conditioned_selector_runs_in_a_torchrl_collector():
    """Psi-greedy, Psi's policy, Playbook+GCBC, beam search and MCTS (small untrained models) act in PlayTable-v1 through a
    SyncDataCollector, the goal supplied by SetGoal; each holds its play for H steps."""
    try:  # torchrl >= 0.11 names it Collector
        from torchrl.collectors import Collector as SyncDataCollector
    except ImportError:
        from torchrl.collectors import SyncDataCollector
    from torchrl.envs import Compose, TransformedEnv

    from torchrl_playbook.envs import ManiSkillEnv
    from torchrl_playbook.modules import Playbook, PlaybookConfig
    from torchrl_playbook.modules.policy import PlayBC
    from torchrl_playbook.objectives.psi import Psi, PsiConfig
    from torchrl_playbook.pipeline import selector_policy
    from torchrl_playbook.planning import PsiBCQ, PsiGreedy, PsiPolicy, SampledPlay, SetGoal
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    torch.manual_seed(0)
    base = ManiSkillEnv("PlayTable-v1", max_episode_steps=8)
    D, H, N = base.obs_dim, 3, 4
    pb = Playbook(PlaybookConfig(obs_dim=D, action_dim=7, horizon=H, num_plays=N, num_primitives=2)).eval()
    greedy = PsiGreedy(Psi(D, N, PsiConfig(hidden=16, depth=1)).eval())
    # 5 transitions: beam search's horizon of 2 plus the current state leave room for a context of 2
    delta = Delta.fit(torch.randn(200, D), N, DeltaConfig(layers=1, heads=1, embed=16, bins=4, transitions=5)).eval()
    selectors = dict(psi_greedy=greedy, psi_policy=PsiPolicy(greedy.psi), psi_bcq=PsiBCQ(greedy.psi),
                     gcbc=PlayBC(D, N, goal_dim=D, hidden=16).eval(),
                     gcbc_sample=SampledPlay(PlayBC(D, N, goal_dim=D, hidden=16).eval()),
                     beam=BeamSearchPlanner(delta, greedy.q_values, BeamConfig(width=4, expansion=2, horizon=2)),
                     mcts=MCTSPlanner([PlanningSet(delta, greedy.q_values)], MCTSConfig(iterations=3, depth=2)))
    goal = torch.zeros(D)
    base.close()
    for name, selector in selectors.items():
        base = ManiSkillEnv("PlayTable-v1", max_episode_steps=8)  # a collector closes its env when shut down
        policy = selector_policy(pb, selector, base.action_spec)
        env = TransformedEnv(base, Compose(SetGoal(goal), policy.make_tensordict_primer()))
        collector = SyncDataCollector(env, policy, frames_per_batch=8, total_frames=8)
        batch = next(iter(collector)).reshape(-1)
        collector.shutdown()
        assert batch["action"].shape == (8, 7) and torch.equal(batch["goal"], goal.expand(8, D)), name
        plays = batch["play_index"]
        assert (plays[:3] == plays[0]).all() and (plays[3:6] == plays[3]).all(), (name, plays)
        if name == "beam":  # the scheduler kept the earlier choices for it: the state each was made in, the play
            assert selector.context == 2
            assert batch["context_length"][:, 0].tolist() == [0, 1, 1, 1, 2, 2, 2, 2]
            assert torch.equal(batch["context_observation"][3, -1], batch["observation"][0])
            assert torch.equal(batch["context_play"][6], torch.stack([plays[0], plays[3]]))


def test_sampled_play_draws_from_the_selectors_probabilities_while_actions_stay_deterministic():
    """``SampledPlay`` draws its play from the wrapped selector's logits (frequencies follow its softmax) and does
    so under deterministic exploration too, where the scheduler would take the logits' argmax."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_playbook.planning import SampledPlay

    logits = torch.tensor([2.0, 1.0, -10.0, 0.0])
    sampled = SampledPlay(lambda observation, goal: logits.expand(len(observation), 4))
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = TensorDict(observation=torch.zeros(20000, 3), goal=torch.zeros(20000, 3), batch_size=[20000])
        plays = sampled.td_module()(td)["play_index"]
    freq = torch.bincount(plays, minlength=4).float() / len(plays)
    assert torch.allclose(freq, torch.softmax(logits, -1), atol=0.015) and freq[2] == 0
    assert len(set(plays[:50].tolist())) > 1  # not the argmax every time


def _walks(n: int, length: int = 4, seed: int = 0):
    """Random walks on the integers 0..7 with actions -1 / +1 (1-D states and actions, deterministic dynamics)."""
    g = torch.Generator().manual_seed(seed)
    acts = torch.randint(0, 2, (n, length), generator=g).float() * 2 - 1
    s = [torch.randint(0, 8, (n,), generator=g).float()]
    for t in range(length - 1):
        s.append((s[-1] + acts[:, t]).clamp(0, 7))
    return torch.stack(s, 1)[..., None], acts[..., None]


def test_trajectory_model_learns_the_dynamics_and_tt_plans_toward_the_goal():
    """TT+IQL's pieces: the trajectory transformer over (state, action) tokens learns deterministic dynamics, and
    its beam search returns actions whose imagined states follow them to the goal."""
    from torchrl_playbook.planning.trajectory import TrajectoryModel, TTBeamPlanner, TTPlanConfig

    torch.manual_seed(0)
    states, actions = _walks(2048)  # enough walks that the model learns the dynamics, not the walks
    grid = QuantileDiscretizer(torch.arange(8.0).repeat(10)[:, None], 8)  # one bin per state
    model = TrajectoryModel(grid, QuantileDiscretizer(actions.reshape(-1, 1), 8),
                            DeltaConfig(layers=2, heads=2, embed=32, bins=8, transitions=4))
    assert torch.equal(grid.decode(grid.encode(torch.arange(8.0)[:, None])), torch.arange(8.0)[:, None])
    assert model.stride == 2 and model.sequence_tokens(states, actions).shape == (2048, 8)
    opt = torch.optim.Adam(model.gpt.parameters(), 3e-3)
    for _ in range(300):
        batch = torch.randint(0, len(states), (128,))
        loss = model.loss(states[batch], actions[batch])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    # after a state and an action, the most likely next state is the dynamics'
    s = torch.arange(1.0, 6.0)[:, None]
    for a in (-1.0, 1.0):
        tok = torch.cat([model.state_tokens(s), model.action_tokens(torch.full_like(s, a))], -1)
        logits, _ = model.gpt(tok)
        nxt = model.decode_state(model.to_global(logits[:, -1].argmax(-1), 2)[:, None])
        assert torch.equal(nxt, (s + a).clamp(0, 7)), a
    planner = TTBeamPlanner(model, lambda s, g: -(s - g).abs().sum(-1),
                            TTPlanConfig(width=64, expansion=8, horizon=3, replan_every=3))
    plan, imagined = planner.plan(torch.tensor([2.0]), torch.tensor([5.0]))
    assert plan.shape == (3, 1) and imagined.shape == (4, 1), (plan, imagined)
    assert torch.equal(imagined[:, 0], torch.tensor([2.0, 3.0, 4.0, 5.0])), (plan, imagined)
    assert torch.equal(plan[:, 0], torch.ones(3))
    with pytest.raises(FieldError, match="roots"):
        TTPlanConfig(roots=0)


def test_tt_policy_holds_each_plan_for_its_steps_in_a_torchrl_collector():
    """The TT+IQL policy acts in PlayTable-v1 through a SyncDataCollector (an untrained small transformer, a
    stand-in value): it plans every ``replan_every`` steps and executes that plan's actions in between."""
    try:
        from torchrl.collectors import Collector as SyncDataCollector
    except ImportError:
        from torchrl.collectors import SyncDataCollector
    from torchrl.envs import Compose, TransformedEnv

    from torchrl_playbook.envs import ManiSkillEnv
    from torchrl_playbook.planning import SetGoal
    from torchrl_playbook.planning.trajectory import TrajectoryModel, TTBeamPlanner, TTPlanConfig, TTPolicy

    torch.manual_seed(0)
    base = ManiSkillEnv("PlayTable-v1", max_episode_steps=8)
    D = base.obs_dim
    model = TrajectoryModel.fit(torch.randn(200, D), torch.rand(200, 7) * 2 - 1,
                                DeltaConfig(layers=1, heads=1, embed=16, bins=4, transitions=4)).eval()
    planner = TTBeamPlanner(model, lambda s, g: -(s - g).abs().sum(-1),
                            TTPlanConfig(width=4, expansion=2, horizon=3, replan_every=3))
    policy = TTPolicy(planner)
    env = TransformedEnv(base, Compose(SetGoal(torch.zeros(D)), policy.make_tensordict_primer()))
    collector = SyncDataCollector(env, policy, frames_per_batch=8, total_frames=8)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    assert batch["action"].shape == (8, 7)
    assert batch["tt_steps_left"][:, 0].tolist() == [0, 2, 1, 0, 2, 1, 0, 2]  # at each step's start
    plans = batch["next", "tt_plan"]
    for start in (0, 3, 6):
        for j in range(min(3, 8 - start)):  # the actions taken are the plan's, in order
            assert torch.equal(batch["action"][start + j], plans[start][j])
    assert not torch.equal(plans[0], plans[3])  # a new plan every 3 steps


def test_delta_over_state_vae_latents_tokenizes_latents_and_plans_in_states():
    """``DeltaConfig.tokens = "latent"``: a state's tokens are its state-VAE latent's bins (fewer than its
    dimensions), imagined tokens decode through the VAE's decoder to states, and the VAE stays frozen."""
    from torchrl_playbook.modules import Playbook, PlaybookConfig
    from torchrl_playbook.planning.delta import LatentCodec

    torch.manual_seed(0)
    pb = Playbook(PlaybookConfig(obs_dim=6, action_dim=2, horizon=3, num_plays=4, num_primitives=2,
                                 state_latent_dim=3)).eval()
    codec = LatentCodec(pb.normalizer, pb.state_vae)
    states = torch.randn(300, 6)
    cfg = DeltaConfig(layers=1, heads=1, embed=16, bins=8, transitions=4, tokens="latent")
    delta = Delta.fit(states, 4, cfg, codec=codec).eval()
    assert (delta.obs_dim, delta.state_dim, delta.stride) == (3, 6, 4)
    offsets = torch.arange(3) * 8
    tok = delta.state_tokens(states[:5])
    assert torch.equal(tok, delta.discretizer.encode(codec.encode(states[:5])) + offsets)
    decoded = delta.decode_state(tok)
    assert decoded.shape == (5, 6)
    assert torch.allclose(decoded, codec.decode(delta.discretizer.decode(tok - offsets)))
    planner = BeamSearchPlanner(delta, lambda s, g: -(s - g).abs().sum(-1, keepdim=True).expand(-1, 4),
                                BeamConfig(width=4, expansion=2, horizon=2, context=0))
    first, plays, imagined = planner.plan(states[0], states[1])
    assert imagined.shape == (3, 6) and len(plays) == 2 and first == int(plays[0])  # it acts on its plan's first
    assert torch.equal(imagined[0], states[0])  # the imagined trajectory starts at the real current state
    delta.train()
    delta.loss(states[:8].reshape(2, 4, 6), torch.randint(0, 4, (2, 4))).backward()
    assert all(p.grad is None for p in codec.parameters())
    assert all(p.grad is not None for p in delta.gpt.parameters() if p.requires_grad)


def test_planners_take_a_goal_conditioned_policy_as_proposal_and_prior():
    """``beam.proposal = "policy"`` samples every expansion from the policy (here certain of play 1, where Delta
    is uniform); ``mcts.prior = "policy"`` makes it PUCT's prior, so a single search expands the policy's play."""
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    toy = _ToyDelta()
    goal = torch.tensor([9.0])
    q = lambda s, g: -(s + toy.MOVES.float()[None] - g).abs()  # noqa: E731
    policy = lambda s, g: torch.tensor([-20.0, 20.0, -20.0]).expand(len(s), 3)  # noqa: E731  always play 1
    beam = BeamSearchPlanner(toy, q, BeamConfig(width=9, expansion=1, horizon=3, proposal="policy"), policy=policy)
    _, plays, _ = beam.plan(torch.tensor([2.0]), goal)
    assert plays.tolist() == [1, 1, 1]  # Delta alone would have sampled plays 0 and 2 too
    with pytest.raises(ValueError, match="policy"):
        BeamSearchPlanner(toy, q, BeamConfig(proposal="policy"))
    grid = _GridDelta([[1, 0], [2, 0], [0, 1]])
    dist = lambda s, g: -(s - g).abs().sum(-1, keepdim=True).expand(-1, 3)  # noqa: E731
    prefers_2 = lambda s, g: torch.tensor([0.0, 0.0, 5.0]).expand(len(s), 3)  # noqa: E731
    one = MCTSConfig(iterations=1, depth=1, prior="policy")
    root = MCTSPlanner([PlanningSet(grid, dist, policy=prefers_2)], one).search(torch.zeros(2), torch.ones(2))
    assert list(root.children) == [(0, 2)]
    with pytest.raises(ValueError, match="policy"):
        MCTSPlanner([PlanningSet(grid, dist)], one)


def test_what_evaluation_workers_receive_survives_torch_save_and_load():
    """An extended playbook and MCTS over two planning sets with Psi (continuous and discrete variants), in one
    ``SelectorPolicy`` through torch.save / torch.load as the workers get it: the copies hold the same tensors and
    group layout, Psi's values and policy agree, the copied Psi still reads the copied playbook's normalizer, the
    search plans the same under the same seed, and rebuilding draws nothing from the caller's generator."""
    import io

    from torchrl_playbook.modules import Playbook, PlaybookConfig
    from torchrl_playbook.objectives.psi import Psi, PsiConfig
    from torchrl_playbook.pipeline import SelectorPolicy
    from torchrl_playbook.planning import PsiGreedy
    from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet

    torch.manual_seed(0)
    D = 6
    pb = Playbook(PlaybookConfig(obs_dim=D, action_dim=2, horizon=2, num_plays=3, num_primitives=2, hidden=16,
                                 primitive_hidden=8)).eval()
    pb.extend(new_plays=2, new_primitives=1)
    weights = pb.plays.weights_from_index(torch.arange(5)).detach()
    psis = [Psi(D, 3, PsiConfig(hidden=16, depth=1), normalizer=pb.normalizer).eval(),
            Psi(D, 5, PsiConfig(hidden=16, depth=1, variant="continuous"), normalizer=pb.normalizer,
                play_weights=weights).eval()]
    deltas = [Delta.fit(torch.randn(100, D), n, DeltaConfig(layers=1, heads=1, embed=8, bins=4, transitions=3)).eval()
              for n in (3, 5)]
    mcts = MCTSPlanner([PlanningSet(d, PsiGreedy(p).q_values) for d, p in zip(deltas, psis)],
                       MCTSConfig(iterations=4, depth=2))
    buffer = io.BytesIO()
    torch.save(SelectorPolicy(pb, mcts), buffer)
    rng = torch.get_rng_state()
    copy = torch.load(io.BytesIO(buffer.getvalue()), weights_only=False)
    assert torch.equal(torch.get_rng_state(), rng)
    assert copy.playbook.primitives.group_sizes == pb.primitives.group_sizes
    assert all(torch.equal(a, b) for a, b in zip(copy.playbook.state_dict().values(), pb.state_dict().values()))
    x, g = torch.randn(4, D), torch.randn(4, D)
    for p, c in zip(psis, [s.q_values.__self__.psi for s in copy.selector.sets]):
        assert torch.equal(c.q_values(x, g), p.q_values(x, g))
        assert torch.equal(c.distance_value(x, g), p.distance_value(x, g)) and not c.training
        assert c.value.module.normalizer is copy.playbook.normalizer
    assert torch.equal(copy.selector.sets[0].q_values.__self__.psi.play_logits(x, g), psis[0].play_logits(x, g))
    plans = []
    for planner in (mcts, copy.selector):
        torch.manual_seed(3)
        plans.append(planner.plan(x[0], g[0])[0])
    assert plans[0] == plans[1] and len(plans[0]) > 0
