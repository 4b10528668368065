"""Speed of Delta and the planners on the CPU: a training step, a planning call (beam search, MCTS), the beams'
batched sampling against a loop over beams, the key-value cache against recomputing the prefix, and the cache's
shared levels (the context for all beams, a beam's past for its expansions) against a copy per beam.

    python benchmarks/planning_speed.py --threads 1
    python benchmarks/planning_speed.py --obs-dim 53 --plays 32 --repeats 3
    python benchmarks/planning_speed.py --threads 1 --profile     # where one beam-search call goes; a token draw

Untrained models of PlayTable-v1's sizes (53-D states, 32 plays, 7-D actions for TT+IQL): the cost of a call does
not depend on the weights. Prints one table; ratios are measured in the same run.
"""
from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Optional

import torch

from torchrl_playbook.config import cli
from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.planning.beam import BeamConfig, BeamSearchPlanner
from torchrl_playbook.planning.delta import Delta, DeltaConfig, KVCache, LatentCodec, sample_categorical
from torchrl_playbook.planning.mcts import MCTSConfig, MCTSPlanner, PlanningSet
from torchrl_playbook.planning.trajectory import TrajectoryModel, TTBeamPlanner, TTPlanConfig


@dataclass
class SpeedConfig:
    """What to time."""

    obs_dim: int = 53
    plays: int = 32
    latent_dim: int = 32
    """the state VAE's latent size, for the Delta over latents (``--delta.tokens latent``)"""
    repeats: int = 3
    """timed repetitions (the median is printed)"""
    threads: Optional[int] = None
    """torch threads"""
    profile: bool = False
    """print only where one beam-search call of the default Delta and planner (64 roots, 5 plays after 2 earlier
    transitions) spends its time"""


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def _paired_median_s(fn, repeats: int) -> tuple[float, float]:
    """Median seconds of ``fn`` with the shared cache and with a copy per beam, the two timed in turn (so a busy
    neighbour slows both alike)."""
    def copied():
        with copied_cache():
            fn()
    fn()
    copied()
    shared, own = [], []
    for _ in range(repeats):
        for f, out in ((fn, shared), (copied, own)):
            t = time.perf_counter()
            f()
            out.append(time.perf_counter() - t)
    return sorted(shared)[len(shared) // 2], sorted(own)[len(own) // 2]


@contextmanager
def copied_cache():
    """Beam searches in which every beam and expansion holds its own copy of the keys and values before it (the
    cache before ``KVCache.expand`` shared them), for the comparison: no expansion reaches ``share_from``."""
    share_from = KVCache.share_from
    KVCache.share_from = sys.maxsize
    try:
        yield
    finally:
        KVCache.share_from = share_from


def main(argv=None) -> None:
    cfg = cli(SpeedConfig, argv=argv, description=__doc__)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    S, N = cfg.obs_dim, cfg.plays
    q = lambda s, g: -(s[:, :1] - g[:, :1]).abs().expand(-1, N)  # noqa: E731  a stand-in Psi (cost ~0)
    if cfg.profile:
        from torch.profiler import profile

        planner = BeamSearchPlanner(Delta.fit(torch.randn(4000, S), N, DeltaConfig()).eval(), q, BeamConfig())
        s0, g0, context = torch.randn(S), torch.randn(S), (torch.randn(2, S), torch.randint(0, N, (2,)))
        print(f"one call: {_median_s(lambda: planner.plan(s0, g0, context), cfg.repeats):.3f} s (median)")
        with profile() as prof:
            planner.plan(s0, g0, context)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=10))
        probs = torch.softmax(torch.randn(128, 100), -1)  # one state token's draw for 128 sequences
        draws = {"torch.multinomial": lambda: torch.multinomial(probs, 1),
                 "sample_categorical": lambda: sample_categorical(probs)}
        for name, fn in draws.items():
            ms = _median_s(lambda: [fn() for _ in range(100)], cfg.repeats) * 10
            print(f"token draw [128, 100], {name}: {ms:.3f} ms")
        return
    rows = []
    pb = Playbook(PlaybookConfig(obs_dim=S, action_dim=7, num_plays=N, state_latent_dim=cfg.latent_dim)).eval()
    codec = LatentCodec(pb.normalizer, pb.state_vae)
    sizes = {"default (2 layers, 64)": (DeltaConfig(), None),
             f"default, over {cfg.latent_dim}-D state latents": (DeltaConfig(tokens="latent"), codec),
             "paper (4 layers, 128)": (DeltaConfig(layers=4, heads=4, embed=128, transitions=9), None)}
    for label, (dcfg, codec) in sizes.items():
        delta = Delta.fit(torch.randn(4000, S), N, dcfg, codec=codec)
        D = delta.obs_dim  # tokens per state
        x, p = torch.randn(32, dcfg.transitions, S), torch.randint(0, N, (32, dcfg.transitions))
        opt = torch.optim.AdamW(delta.gpt.parameters(), 6e-4)

        def train_step():
            loss = delta.loss(x, p)
            opt.zero_grad()
            loss.backward()
            opt.step()

        rows.append((label, "training step (32 sequences)", _median_s(train_step, cfg.repeats)))
        delta.eval()
        s0, g0 = torch.randn(S), torch.randn(S)
        horizon = dcfg.transitions - 1
        for width, roots in ((64, None), (64, 1), (16, None)):
            planner = BeamSearchPlanner(delta, q, BeamConfig(width=width, expansion=2, horizon=horizon, roots=roots))
            rows.append((label, f"beam search call ({width} beams, {horizon} plays{', one root' if roots else ''})",
                         _median_s(lambda: planner.plan(s0, g0), cfg.repeats)))
        # the planner's defaults as an episode calls it, after 2 earlier transitions; the cache's sharing
        context = (torch.randn(BeamConfig().context, S), torch.randint(0, N, (BeamConfig().context,)))
        for roots in (None, 1):
            planner = BeamSearchPlanner(delta, q, BeamConfig(roots=roots))
            what = (f"beam search call (64 beams, {planner.cfg.horizon} plays after {planner.context} transitions"
                    + (", one root" if roots else ""))
            shared, copied = _paired_median_s(lambda: planner.plan(s0, g0, context), cfg.repeats)
            rows += [(label, what + ")", shared), (label, what + ", cache copied per beam)", copied)]
        mcts = MCTSPlanner([PlanningSet(delta, q)], MCTSConfig())
        rows.append((label, "MCTS call (16 searches, depth 3)", _median_s(lambda: mcts.plan(s0, g0), cfg.repeats)))

        # one imagined transition for 128 sequences: batched, a loop over them, and without the KV cache
        tokens = delta.state_tokens(torch.randn(128, S))
        play = delta.play_token(torch.randint(0, N, (128,)))

        def batched():
            logits, cache = delta.start(tokens)
            logits, cache = delta.step(play, cache, D)
            delta.sample_state(logits, cache, D + 1)

        def looped():
            for b in range(16):  # 16 of the 128, scaled below
                logits, cache = delta.start(tokens[b:b + 1])
                logits, cache = delta.step(play[b:b + 1], cache, D)
                delta.sample_state(logits, cache, D + 1)

        @torch.no_grad()
        def recompute():
            seq = torch.cat([tokens, play[:, None]], 1)
            for d in range(D):
                logits, _ = delta.gpt(seq)
                local = torch.multinomial(torch.softmax(delta._masked(logits[:, -1:], seq.shape[1])[:, 0], -1), 1)
                seq = torch.cat([seq, delta.to_global(local, seq.shape[1])], 1)

        t_b = _median_s(batched, cfg.repeats)
        t_l = _median_s(looped, cfg.repeats) * 128 / 16
        t_r = _median_s(recompute, cfg.repeats)
        rows += [(label, "one transition, 128 sequences batched (KV cache)", t_b),
                 (label, "one transition, 128 sequences one by one", t_l),
                 (label, "one transition, 128 sequences batched, prefix recomputed per token", t_r)]
    # TT+IQL's planner: a step is 53 state and 7 action tokens
    tt = TrajectoryModel.fit(torch.randn(4000, S), torch.rand(4000, 7) * 2 - 1, DeltaConfig(transitions=6)).eval()
    s0, g0 = torch.randn(S), torch.randn(S)
    for roots in (None, 1):
        tt_cfg = TTPlanConfig(roots=roots)
        tt_planner = TTBeamPlanner(tt, lambda s, g: -(s[:, 0] - g[:, 0]).abs(), tt_cfg)
        rows.append(("TT+IQL (2 layers, 64)", f"beam search call ({tt_cfg.width} beams, {tt_cfg.horizon} steps"
                     f"{', one root' if roots else ''})", _median_s(lambda: tt_planner.plan(s0, g0), cfg.repeats)))
    tt_default = TTBeamPlanner(tt, lambda s, g: -(s[:, 0] - g[:, 0]).abs(), TTPlanConfig())
    shared, copied = _paired_median_s(lambda: tt_default.plan(s0, g0), cfg.repeats)
    what = f"beam search call ({tt_default.cfg.width} beams, {tt_default.cfg.horizon} steps"
    rows += [("TT+IQL (2 layers, 64)", what + ", timed in turn with the next)", shared),
             ("TT+IQL (2 layers, 64)", what + ", cache copied per beam)", copied)]
    print(f"threads: {torch.get_num_threads()}\n")
    print("| Delta | what | seconds |\n|---|---|---|")
    for label, what, s in rows:
        print(f"| {label} | {what} | {s:.3f} |")


if __name__ == "__main__":
    main()
