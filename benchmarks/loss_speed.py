"""Optimization-step time of every Table-18 method, measured side by side in one process on the same data.

    python benchmarks/loss_speed.py                       # all methods, PushCube-v1, torch's default threads
    python benchmarks/loss_speed.py --threads 1 --steps 50

Each method is built exactly as ``benchmarks/table18.py`` builds it (baselines matched to the playbook's
parameter count) and runs ``--steps`` timed steps (sample, loss, backward, Adam, target update) after
``--warmup`` untimed ones. Prints ms per step, the ratio to BC's, and the hours 10,000 steps would take.

    python benchmarks/loss_speed.py --methods cql --threads 1 --warmup 300 --steps 50 [--no-flush-denormal]

compares a step with and without the trainer's flush of subnormal floats (they slow x86 arithmetic down; a
short warm-up cannot show it, since networks produce them only after some training).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT / "datasets" / "PushCube-v1.h5"))
    p.add_argument("--methods", nargs="+", default=["bc", "iql", "cql", "playbook"])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--max-episodes", type=int, default=200)
    p.add_argument("--no-flush-denormal", action="store_true",
                   help="keep subnormal floats (the trainer flushes them to zero); compare after a long --warmup")
    args = p.parse_args()

    import torch

    from torchrl_playbook.baselines import BaselineConfig, action_spec, make_baseline
    from torchrl_playbook.config import DataConfig, PlaybookTrainConfig
    from torchrl_playbook.pipeline import Run, build_playbook, load_data
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.training import OfflineTrainer

    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="loss_speed_"))
    pcfg = PlaybookTrainConfig()
    demos = load_data(DataConfig(files=(args.data,), max_episodes_per_file=args.max_episodes), Run(tmp),
                      horizon=pcfg.horizon)
    spec = action_spec(demos.action_dim)
    match = sum(p.numel() for p in build_playbook(pcfg, demos).parameters())
    bcfg = BaselineConfig()

    def build(method):
        if method == "playbook":
            pb = build_playbook(pcfg, demos)
            loss = PlaybookLoss(pb, pcfg.loss)
            return pb, loss, demos.window_buffer(pcfg.horizon, pcfg.batch_size).sample, (), match
        b = make_baseline(method, bcfg, demos, spec, match_params=match)
        return (b.loss, b.loss_fn(), demos.step_buffer(bcfg.batch_size).sample, (b.hook(),), b.num_params())

    print(f"torch threads {torch.get_num_threads()}; batch: playbook {pcfg.batch_size} windows of "
          f"{pcfg.horizon} steps, baselines {bcfg.batch_size} transitions")
    rows = []
    for method in args.methods:
        module, loss_fn, sample, hooks, params = build(method)
        opt = torch.optim.Adam([q for q in module.parameters() if q.requires_grad], 3e-4)
        trainer = OfflineTrainer(method, module, loss_fn, opt, sample, args.warmup + args.steps, hooks=hooks,
                                 progress=False, log_every=10**9,
                                 flush_denormal=not args.no_flush_denormal)
        trainer.run(stop_at=args.warmup)
        t = time.perf_counter()
        trainer.run()
        ms = (time.perf_counter() - t) / args.steps * 1e3
        rows.append((method, params, ms))
    bc_ms = next((ms for m, _, ms in rows if m == "bc"), None)
    print(f"{'method':10s} {'params':>9s} {'ms/step':>9s} {'x BC':>6s} {'h/10k steps':>12s}")
    for method, params, ms in rows:
        ratio = f"{ms / bc_ms:6.1f}" if bc_ms else "     -"
        print(f"{method:10s} {params:9d} {ms:9.1f} {ratio} {ms * 1e4 / 3.6e6:12.2f}")


if __name__ == "__main__":
    main()
