"""Does Delta generalize to episodes it did not train on? Delta trained as ``train_delta`` trains it (the same
model, AdamW, learning rate, weight decay, gradient clipping, batch and steps), on the sequences of all but a held-out share of a
maniskill_plan run folder's long episodes (those with at least a sequence of windows), its state-play data
converted by the folder's playbook; every ``--every`` steps the mean next-token NLL (nats) of state and of play
tokens on held-in sequences and on the held-out episodes' sequences.

    python benchmarks/delta_generalization.py --run-dir results/play_table/runs/seed0_pb30k_propose \\
        --dropouts 0.0 0.1

Batches are drawn uniformly among the held-in sequences (TorchRL's SliceSampler draws an episode, then a start),
and the discretizer is fitted on the held-in windows' states only. Nothing in the folder is written.
"""
from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_playbook.config import DeltaTrainConfig, cli, replace
from torchrl_playbook.pipeline import load_plan_folder
from torchrl_playbook.planning.delta import Delta

from delta_fit import _nll, episode_bounds


@dataclass
class GeneralizationConfig:
    """Delta's held-in and held-out NLL along its training."""

    run_dir: str = "results/play_table/runs/seed0_pb30k_propose"
    """a maniskill_plan run folder with checkpoints/playbook.pt"""
    holdout: float = 0.2
    """share of the long episodes held out"""
    dropouts: list[float] = field(default_factory=lambda: [0.0])
    """one training per value (Delta's dropout: embeddings, attention, residual branches)"""
    steps: int | None = None
    """optimization steps (the folder's delta.steps when None)"""
    every: int = 250
    """steps between two measurements"""
    score: int = 1000
    """held-in sequences scored at each measurement (all held-out ones are)"""
    seed: int = 0


def main(argv=None) -> None:
    cfg = cli(GeneralizationConfig, argv=argv, description=__doc__)
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir)
    with tempfile.TemporaryDirectory() as tmp:
        config, _, state_play = load_plan_folder(run_dir, tmp)
        data = state_play.storage[: state_play.num_windows]
    train_cfg = replace(DeltaTrainConfig(), config["delta"])
    steps = cfg.steps or train_cfg.steps
    L = train_cfg.model.transitions
    g = torch.Generator().manual_seed(cfg.seed)
    long = [(a, b) for a, b in episode_bounds(data["episode"]) if b - a >= L]
    order = torch.randperm(len(long), generator=g).tolist()
    n_out = round(cfg.holdout * len(long))
    held_out, held_in = [long[i] for i in order[:n_out]], [long[i] for i in order[n_out:]]
    starts = lambda eps: torch.tensor([s for a, b in eps for s in range(a, b - L + 1)])  # noqa: E731
    in_starts, out_starts = starts(held_in), starts(held_out)
    score_in = in_starts[torch.randperm(len(in_starts), generator=g)[: cfg.score]]
    rows_in = torch.cat([torch.arange(a, b) for a, b in held_in])
    print(f"{len(held_in)} held-in episodes ({len(in_starts)} sequences), {len(held_out)} held out "
          f"({len(out_starts)} sequences); sequences of {L} windows, {steps} steps of batch {train_cfg.batch_size}\n")

    def scored(delta, s):
        rows = s.unsqueeze(1) + torch.arange(L)
        ones = torch.ones(len(s), L, dtype=torch.bool)
        return _nll(delta, data["observation"][rows], data["play_index"][rows], ones, ones)

    print("| dropout | step | held-in state / play NLL | held-out state / play NLL | s |")
    print("|---|---|---|---|---|")
    for dropout in cfg.dropouts:
        torch.manual_seed(cfg.seed)
        model_cfg = dataclasses.replace(train_cfg.model, dropout=dropout)
        delta = Delta.fit(data["observation"][rows_in], state_play.num_plays, model_cfg)
        opt = torch.optim.AdamW(delta.gpt.parameters(), train_cfg.lr, weight_decay=0.1)
        start = time.time()
        for step in range(1, steps + 1):
            pick = in_starts[torch.randint(len(in_starts), (train_cfg.batch_size,), generator=g)]
            rows = pick.unsqueeze(1) + torch.arange(L)
            delta.train()
            loss = delta.loss(data["observation"][rows], data["play_index"][rows])
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(delta.gpt.parameters(), 10.0)  # OfflineTrainer's default
            opt.step()
            if step % cfg.every == 0 or step == steps:
                delta.eval()
                a, b = scored(delta, score_in), scored(delta, out_starts)
                print(f"| {dropout} | {step} | {a[0]:.3f} / {a[1]:.3f} | {b[0]:.3f} / {b[1]:.3f} | "
                      f"{time.time() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
