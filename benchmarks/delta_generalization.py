"""Does Delta generalize to episodes it did not train on? Delta trained as ``train_delta`` trains it (the same
model, AdamW, learning rate, weight decay, gradient clipping, batch and steps), on the sequences of all but a
held-out share of a maniskill_plan run folder's long episodes (those with at least a sequence of windows), its state-play data
converted by the folder's playbook; every ``--every`` steps the mean next-token NLL (nats) of state and of play
tokens on held-in sequences and on the held-out episodes' sequences.

    python benchmarks/delta_generalization.py --run-dir results/play_table/runs/seed0_pb30k_propose \\
        --dropouts 0.0 0.1

Batches are drawn uniformly among the held-in sequences (TorchRL's SliceSampler draws an episode, then a start),
and the discretizer is fitted on the held-in windows' states only. Nothing in the folder is written.

Does more play data help? ``--extra-files`` (more demonstrations of the folder's task, e.g. from
``python -m torchrl_playbook.data.collect --task PlayTable-v1 --exact --seed 100000``) are converted by the folder's
playbook and the first ``--extra-episodes`` of their long episodes join the training set; the held-out episodes
and the held-in ones scored stay the folder's own, so the rows compare:

    python benchmarks/delta_generalization.py --run-dir results/play_table/runs/seed0_pb30k_propose \
        --extra-files PlayTable-v1-extra.h5 --extra-episodes 0 400 1200
"""
from __future__ import annotations

import dataclasses
import itertools
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_playbook.config import DataConfig, DeltaTrainConfig, cli, replace
from torchrl_playbook.pipeline import Run, convert, load_data, load_plan_folder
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
    tie_heads: list[bool] = field(default_factory=lambda: [False])
    """one training per value (``--delta.tie-head``: the output heads read the token embeddings)"""
    steps: int | None = None
    """optimization steps (the folder's delta.steps when None)"""
    every: int = 250
    """steps between two measurements"""
    score: int = 1000
    """held-in sequences scored at each measurement (all held-out ones are)"""
    extra_files: list[str] = field(default_factory=list)
    """more demonstration files of the folder's task, converted by the folder's playbook, for training only (the
    held-out episodes stay the folder's own)"""
    extra_episodes: list[int] = field(default_factory=lambda: [0])
    """one training per value (and dropout): the first n long episodes of ``extra_files`` join the held-in ones"""
    seed: int = 0


def main(argv=None) -> None:
    cfg = cli(GeneralizationConfig, argv=argv, description=__doc__)
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir)
    with tempfile.TemporaryDirectory() as tmp:
        config, playbook, state_play = load_plan_folder(run_dir, tmp)
        data = state_play.storage[: state_play.num_windows]
        train_cfg = replace(DeltaTrainConfig(), config["delta"])
        L = train_cfg.model.transitions
        extra_long = []
        if cfg.extra_files:
            scratch = Run(Path(tmp), progress=False)
            demos = load_data(DataConfig.from_dict({**config["data"], "files": cfg.extra_files}), scratch,
                              playbook.config.horizon, buffer="extra")
            if demos.tasks != state_play.tasks:
                raise ValueError(f"--extra-files: tasks {demos.tasks}, the folder's are {state_play.tasks}")
            extra = convert(playbook, demos, scratch, name="extra_state_play")
            extra = extra.storage[: extra.num_windows]
            extra_long = [(a + len(data), b + len(data)) for a, b in episode_bounds(extra["episode"]) if b - a >= L]
            data = {"episode": data["episode"],  # the folder's episodes only: the held-out draw is among them
                    **{k: torch.cat([data[k], extra[k]]) for k in ("observation", "play_index")}}
        else:
            data = {k: data[k] for k in ("observation", "play_index", "episode")}
    if max(cfg.extra_episodes) > len(extra_long):
        raise ValueError(f"--extra-episodes {max(cfg.extra_episodes)}: --extra-files hold {len(extra_long)} episodes "
                         f"of {L} windows or more")
    steps = cfg.steps or train_cfg.steps
    g = torch.Generator().manual_seed(cfg.seed)
    long = [(a, b) for a, b in episode_bounds(data["episode"]) if b - a >= L]
    order = torch.randperm(len(long), generator=g).tolist()
    n_out = round(cfg.holdout * len(long))
    held_out, held_in = [long[i] for i in order[:n_out]], [long[i] for i in order[n_out:]]
    starts = lambda eps: torch.tensor([s for a, b in eps for s in range(a, b - L + 1)])  # noqa: E731
    in_starts, out_starts = starts(held_in), starts(held_out)
    score_in = in_starts[torch.randperm(len(in_starts), generator=g)[: cfg.score]]
    print(f"{len(held_in)} held-in episodes ({len(in_starts)} sequences), {len(held_out)} held out "
          f"({len(out_starts)} sequences); sequences of {L} windows, {steps} steps of batch {train_cfg.batch_size}\n")

    def scored(delta, s):
        rows = s.unsqueeze(1) + torch.arange(L)
        ones = torch.ones(len(s), L, dtype=torch.bool)
        return _nll(delta, data["observation"][rows], data["play_index"][rows], ones, ones)

    print("| extra episodes | tied head | dropout | step | held-in state / play NLL | held-out state / play NLL | s |")
    print("|---|---|---|---|---|---|---|")
    for n_extra, tie, dropout in itertools.product(cfg.extra_episodes, cfg.tie_heads, cfg.dropouts):
        torch.manual_seed(cfg.seed)
        train_eps = held_in + extra_long[:n_extra]
        in_starts = starts(train_eps)
        rows_fit = torch.cat([torch.arange(a, b) for a, b in train_eps])
        model_cfg = dataclasses.replace(train_cfg.model, dropout=dropout, tie_head=tie)
        delta = Delta.fit(data["observation"][rows_fit], state_play.num_plays, model_cfg)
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
                print(f"| {n_extra} | {tie} | {dropout} | {step} | {a[0]:.3f} / {a[1]:.3f} | {b[0]:.3f} / {b[1]:.3f} | "
                      f"{time.time() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
