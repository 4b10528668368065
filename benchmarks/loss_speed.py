"""Optimization-step time of every Table-18 method, measured side by side in one process on the same data.

    python benchmarks/loss_speed.py                       # all methods, PushCube-v1, torch's default threads
    python benchmarks/loss_speed.py --threads 1 --steps 50
    python benchmarks/loss_speed.py --methods bc_pairs playbook --threads 1 --neighbour   # beside a busy process
    python benchmarks/loss_speed.py --methods bc_pairs playbook --threads 1 --autocast    # and in bf16 autocast
    python benchmarks/loss_speed.py --methods bc_pairs playbook --threads 1 --compile     # and torch.compile'd
    python benchmarks/loss_speed.py --methods bc_pairs playbook --threads 1 --breakdown   # the step's parts alone

Each method is built as ``benchmarks/table18.py`` builds it (baselines matched to the playbook's parameter
count), for the playbook of ``--playbook`` (default: ``PlaybookTrainConfig``'s wide model, 64-wide primitives and
32 IB negatives, the sizes of the tables measured with it; the main job's and today's Table 18's:
``--playbook.primitive-hidden 32 --playbook.ib-negatives 8``), and runs ``--steps`` timed steps (sample, loss,
backward, Adam, target update) after
``--warmup`` untimed ones. Prints ms per step, the ratio to BC's, the hours 10,000 steps would take, and
the warm-up's wall time (which holds ``--compile``'s compilation).

    python benchmarks/loss_speed.py --methods cql --threads 1 --warmup 300 --steps 50 [--no-flush-denormal]

compares a step with and without the trainer's flush of subnormal floats (they slow x86 arithmetic down; a
short warm-up cannot show it, since networks produce them only after some training).
"""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

from torchrl_playbook.baselines import BaselineConfig, action_spec, make_baseline
from torchrl_playbook.config import DataConfig, PlaybookTrainConfig, cli
from torchrl_playbook.objectives import PlaybookLoss, total_loss
from torchrl_playbook.pipeline import Run, build_playbook, load_data
from torchrl_playbook.training import OfflineTrainer

ROOT = Path(__file__).resolve().parents[1]
BUSY = "import torch; torch.set_num_threads(1); x = torch.randn(512, 512)\nwhile True: x = (x @ x).tanh()"


@dataclass
class LossSpeedConfig:
    """Which methods to time, on which data, for how long."""

    data: str = str(ROOT / "datasets" / "PushCube-v1.h5")
    """demonstration file the methods train on"""
    methods: tuple[str, ...] = ("bc", "bc_pairs", "iql", "cql", "playbook")
    """methods to time; bc_pairs is BC at the playbook's width (hidden) on as many (state, action) pairs per batch
    as the playbook's windows hold (batch size x H), the yardstick of the playbook's step"""
    steps: int = 30
    """timed optimization steps per method and round"""
    rounds: int = 1
    """rounds of timed steps, the methods interleaved; the median round is reported"""
    warmup: int = 5
    """untimed steps before them"""
    threads: Optional[int] = None
    """torch intra-op threads (default: torch's)"""
    max_episodes: int = 200
    """read at most this many episodes of the file"""
    no_flush_denormal: tyro.conf.FlagCreatePairsOff[bool] = False
    """keep subnormal floats (the trainer flushes them to zero); compare after a long --warmup"""
    neighbour: bool = False
    """time every step beside one busy process (a one-thread matmul loop), as when jobs share the cores"""
    autocast: bool = False
    """also time every method with its loss under ``torch.autocast("cpu", torch.bfloat16)`` (mixed precision:
    bf16 matrix products, on CPUs with AMX or AVX-512 BF16 many times faster than fp32's)"""
    compile: bool = False
    """also time the playbook with its loss's NLL term under torch.compile (``--compile`` of the recipes; the
    first steps, which compile, are among the warm-up)"""
    profile: bool = False
    """after timing, print torch.profiler's top operators over 10 more steps of each method"""
    playbook: PlaybookTrainConfig = dataclasses.field(default_factory=PlaybookTrainConfig)
    """the playbook timed (and the width of bc_pairs), e.g. ``--playbook.primitive-hidden 32 --playbook.ib-negatives 8``
    for a smaller model"""
    breakdown: bool = False
    """after timing, time each part of the playbook's step alone (forward and backward of every loss term on one
    batch, the primitives alone, Adam's step) beside bc_pairs' whole step, in ms and as a share of BC's step"""


def main(argv=None) -> None:
    cfg = cli(LossSpeedConfig, argv=argv, description=__doc__.split("\n\n")[0])
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    tmp = Path(tempfile.mkdtemp(prefix="loss_speed_"))
    pcfg = cfg.playbook
    demos = load_data(DataConfig(files=(cfg.data,), max_episodes_per_file=cfg.max_episodes), Run(tmp),
                      horizon=pcfg.horizon)
    spec = action_spec(demos.action_dim)
    match = sum(p.numel() for p in build_playbook(pcfg, demos).parameters())
    bcfg = BaselineConfig()

    def build(method):
        if method in ("playbook", "playbook_compiled"):
            pb = build_playbook(pcfg, demos)
            loss = PlaybookLoss(pb, pcfg.loss, compile=method == "playbook_compiled")
            return pb, loss, demos.window_buffer(pcfg.horizon, pcfg.batch_size).sample, (), match
        if method == "bc_pairs":
            b = make_baseline("bc", dataclasses.replace(bcfg, hidden=pcfg.model.hidden), demos, spec)
            pairs = pcfg.batch_size * pcfg.horizon
            return b.loss, b.loss_fn(), demos.step_buffer(pairs).sample, (b.hook(),), b.num_params()
        b = make_baseline(method, bcfg, demos, spec, match_params=match)
        return (b.loss, b.loss_fn(), demos.step_buffer(bcfg.batch_size).sample, (b.hook(),), b.num_params())

    print(f"torch threads {torch.get_num_threads()}; batch: playbook {pcfg.batch_size} windows of "
          f"{pcfg.horizon} steps, baselines {bcfg.batch_size} transitions, bc_pairs "
          f"{pcfg.batch_size * pcfg.horizon}; {'one busy neighbour process' if cfg.neighbour else 'nothing beside'}")

    def prepare(method, autocast=False):
        """A trainer for ``method``, warmed up; returns (label, trainer, params, warm-up seconds)."""
        module, loss_fn, sample, hooks, params = build(method)
        if autocast:
            loss_fn = _autocast(loss_fn)
        opt = torch.optim.Adam([q for q in module.parameters() if q.requires_grad], 3e-4)
        trainer = OfflineTrainer(method, module, loss_fn, opt, sample, cfg.warmup, hooks=hooks,
                                 progress=False, log_every=10**9,
                                 flush_denormal=not cfg.no_flush_denormal)
        t = time.perf_counter()
        trainer.run()
        return method + (" bf16" if autocast else ""), trainer, params, time.perf_counter() - t

    def time_steps(trainer) -> float:
        trainer.steps += cfg.steps
        t = time.perf_counter()
        trainer.run()
        return (time.perf_counter() - t) / cfg.steps * 1e3

    methods = list(cfg.methods)
    if cfg.compile:
        if "playbook" not in methods or cfg.warmup < 1:
            raise SystemExit("--compile times the playbook compiled beside it: include playbook in --methods, and "
                             "--warmup >= 1 (the compilation happens there)")
        methods.insert(methods.index("playbook") + 1, "playbook_compiled")
    busy = subprocess.Popen([sys.executable, "-c", BUSY]) if cfg.neighbour else None
    try:
        prepared = [prepare(m, a) for m in methods for a in ((False, True) if cfg.autocast else (False,))]
        times = {label: [] for label, *_ in prepared}
        for _ in range(cfg.rounds):  # interleaved, so a change in what else runs falls on every method alike
            for label, trainer, *_ in prepared:
                times[label].append(time_steps(trainer))
        if cfg.profile:
            for label, trainer, *_ in prepared:
                _profile(trainer, label)
        if cfg.breakdown:
            if not {"playbook", "bc_pairs"} <= set(methods):
                raise SystemExit("--breakdown compares the playbook's parts with bc_pairs: include both in --methods")
            trainers = {label: trainer for label, trainer, *_ in prepared}
            _breakdown(trainers["playbook"], trainers["bc_pairs"], cfg.steps, max(1, cfg.rounds))
    finally:
        if busy is not None:
            busy.kill()
    rows = [(label, params, float(np.median(times[label])), warmup_s) for label, _, params, warmup_s in prepared]
    # ratios to the fp32 yardsticks, also for the bf16 rows
    bc_ms = next((ms for m, _, ms, _ in rows if m == "bc"), None)
    pairs_ms = next((ms for m, _, ms, _ in rows if m == "bc_pairs"), None)
    print(f"{'method':22s} {'params':>9s} {'ms/step':>9s} {'x BC':>6s} {'x bc_pairs':>10s} {'h/10k steps':>12s} "
          f"{'warm-up s':>10s}")
    for method, params, ms, warmup_s in rows:
        ratio = f"{ms / bc_ms:6.1f}" if bc_ms else "     -"
        ratio_pairs = f"{ms / pairs_ms:10.2f}" if pairs_ms else "         -"
        print(f"{method:22s} {params:9d} {ms:9.1f} {ratio} {ratio_pairs} {ms * 1e4 / 3.6e6:12.2f} {warmup_s:10.1f}")


def _profile(trainer: OfflineTrainer, name: str, steps: int = 10) -> None:
    from torch.profiler import profile

    trainer.steps += steps
    with profile() as prof:
        trainer.run()
    print(f"\n{name}: torch.profiler over {steps} steps\n"
          + prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def _breakdown(playbook: OfflineTrainer, bc: OfflineTrainer, steps: int, rounds: int) -> None:
    """Each part of the playbook's step alone on one batch (forward + backward, gradients cleared), the median of
    ``rounds`` rounds of ``steps`` calls, the parts interleaved; and bc_pairs' whole step."""
    loss, pb = playbook.loss_fn, playbook.module
    batch = playbook.sample()
    M, width = pb.primitives.num_primitives, pb.primitives.hidden[0].weight.shape[-1]
    states = pb.normalizer(batch.get(("window", "observation")).flatten(0, 1))

    def backward(value):
        value.backward()
        pb.zero_grad(set_to_none=True)

    def nll():  # primitives, MCP product, log-density, from the batch's quantized plays
        enc = loss.encode(batch)
        backward(loss.nll_loss(batch, dict(enc, w_st=enc["w_st"].detach()))[0])

    def primitives_only():
        loc, scale = pb.primitives(states)
        backward(loc.sum() + scale.sum())

    def adam():
        for p in pb.parameters():
            p.grad = torch.zeros_like(p)
        playbook.optimizer.step()
        pb.zero_grad(set_to_none=True)

    parts = {
        "whole step (sample, loss, backward, Adam)": lambda: (setattr(playbook, "steps", playbook.steps + 1),
                                                               playbook.run()),
        "loss forward + backward": lambda: backward(total_loss(loss(batch))),
        "embedding + quantization (codebook, commitment)": lambda: backward(sum(loss.vq_losses(loss.encode(batch)))),
        "NLL: primitives, MCP product, log-density": nll,
        f"primitives alone ({M} heads x {width} on {states.shape[0]} states)": primitives_only,
        "IB pair term": lambda: backward(loss.ib_loss(batch, loss.encode(batch))[0]),
        "state VAE": lambda: backward(loss.vae_loss(batch)[0]),
        "Adam step": adam,
        "bc_pairs: whole step": lambda: (setattr(bc, "steps", bc.steps + 1), bc.run()),
    }
    times = {name: [] for name in parts}
    for _ in range(rounds):
        for name, fn in parts.items():
            fn()  # warm
            t = time.perf_counter()
            for _ in range(steps):
                fn()
            times[name].append((time.perf_counter() - t) / steps * 1e3)
    bc_ms = float(np.median(times["bc_pairs: whole step"]))
    print(f"\nthe playbook's step by part (ms, median of {rounds} rounds of {steps}; x bc_pairs' whole step)")
    for name, t in times.items():
        print(f"  {name:58s} {np.median(t):8.1f} {np.median(t) / bc_ms:6.2f}")


def _autocast(loss_fn):
    """``loss_fn`` with its forward under bf16 autocast (the backward follows the forward's dtypes)."""
    def fn(batch):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return loss_fn(batch)

    return fn


if __name__ == "__main__":
    main()
