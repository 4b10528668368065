"""How well each run folder's Delta predicts its own state-play data: the mean next-token negative log-likelihood
(nats) of state tokens and of play tokens, on the sequences of the long episodes (every start of a sequence of
Delta's length inside an episode with that many windows, up to ``--sequences`` of them) and on the short
episodes (each whole, with the state it ended in, the rest padding and not counted), as ``--delta.pad-short``
trains on them.

    python benchmarks/delta_fit.py --run-dirs results/play_table/runs/seed0_pb30k_propose \\
        results/play_table/runs/seed0_pb30k_pad

Every folder must hold the same playbook (a copy of one folder, its Delta retrained) so that the state-play data,
converted once from the first folder's playbook, is each Delta's own training data. In-sample figures: the
folders' Deltas trained on all of it (on its long episodes; a folder run with ``--delta.extra-files`` trained on
more, its short episodes stay unseen). Deltas fitted with other discretizers (``pad_short`` adds the episodes'
ending states to the fit) score tokens of slightly different bins.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_playbook.config import cli
from torchrl_playbook.io import read_json
from torchrl_playbook.pipeline import load_plan_folder
from torchrl_playbook.pipeline.plan import build_delta
from torchrl_playbook.planning.delta import DeltaConfig
from torchrl_playbook.training.trainer import load_checkpoint


@dataclass
class DeltaFitConfig:
    """Delta's in-sample fit on long and short episodes."""

    run_dirs: list[str] = field(default_factory=lambda: ["results/play_table/runs/seed0_pb30k_propose"])
    """maniskill_plan run folders with checkpoints/playbook.pt (the same in all) and checkpoints/delta.pt"""
    sequences: int = 4000
    """long-episode sequences scored (drawn among every start, the same for every folder)"""
    per_dim: bool = False
    """also, per state dimension: the NLL of its tokens in the states after a sequence's first (which have a
    state before them), and how often its bin is the same as in the state before"""
    seed: int = 0


def episode_bounds(episode: torch.Tensor) -> list[tuple[int, int]]:
    """(first row, end row) of each episode of consecutive rows with the same ``episode`` id."""
    cuts = torch.nonzero(torch.diff(episode, prepend=episode[:1] - 1)).squeeze(-1).tolist() + [len(episode)]
    return list(zip(cuts[:-1], cuts[1:]))


def _sequences(data, L: int, limit: int, generator: torch.Generator):
    """(states [N, L, D], plays [N, L], state_real, play_real) of the long episodes' sequences and of the short
    episodes (whole, then the ending state), as two tuples."""
    starts, short = [], []
    for a, b in episode_bounds(data["episode"]):
        (starts.extend(range(a, b - L + 1)) if b - a >= L else short.append((a, b)))
    starts = torch.tensor(starts)
    starts = starts[torch.randperm(len(starts), generator=generator)[:limit]]
    rows = starts.unsqueeze(1) + torch.arange(L)
    ones = torch.ones(len(starts), L, dtype=torch.bool)
    long = (data["observation"][rows], data["play_index"][rows], ones, ones)
    D = data["observation"].shape[-1]
    states = torch.zeros(len(short), L, D)
    plays = torch.zeros(len(short), L, dtype=torch.long)
    state_real = torch.zeros(len(short), L, dtype=torch.bool)
    play_real = torch.zeros(len(short), L, dtype=torch.bool)
    for i, (a, b) in enumerate(short):
        n = b - a
        states[i, :n], plays[i, :n] = data["observation"][a:b], data["play_index"][a:b]
        states[i, n:] = data["next", "observation"][b - 1]  # the ending state, then copies of it (not counted)
        state_real[i, : n + 1], play_real[i, :n] = True, True
    return long, (states, plays, state_real, play_real)


@torch.no_grad()
def _nll(delta, states, plays, state_real, play_real, batch: int = 256) -> tuple[float, float]:
    """Mean NLL of the real state tokens and of the real play tokens (each as a target)."""
    parts = [delta.token_nll(states[i : i + batch], plays[i : i + batch], state_real[i : i + batch],
                             play_real[i : i + batch]) for i in range(0, len(states), batch)]
    if not parts:  # no sequences of that kind (a folder without short episodes)
        return float("nan"), float("nan")
    return tuple(float(torch.cat([p[kind] for p in parts]).mean()) for kind in ("state", "play"))


@torch.no_grad()
def _per_dim(delta, states, plays, state_real, play_real, batch: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """[D] mean NLL of each state dimension's real tokens after the first state of each sequence, and [D] the
    share of those states whose bin in that dimension equals the state before's."""
    later = state_real.clone()
    later[:, 0] = False  # the first state has no state before it
    sums, counts = torch.zeros(delta.obs_dim), torch.zeros(delta.obs_dim)
    for i in range(0, len(states), batch):
        part = delta.token_nll(states[i : i + batch], plays[i : i + batch], later[i : i + batch],
                               play_real[i : i + batch])
        sums.index_add_(0, part["state_dim"], part["state"])
        counts.index_add_(0, part["state_dim"], torch.ones_like(part["state"]))
    bins = delta.discretizer.encode(states if delta.codec is None else delta.codec.encode(states.float()))
    pairs = state_real[:, 1:] & state_real[:, :-1]
    same = (bins[:, 1:] == bins[:, :-1])[pairs].float().mean(0)
    return sums / counts, same


def main(argv=None) -> None:
    cfg = cli(DeltaFitConfig, argv=argv, description=__doc__)
    torch.set_num_threads(1)
    first = Path(cfg.run_dirs[0])
    with tempfile.TemporaryDirectory() as tmp:
        config, playbook, state_play = load_plan_folder(first, tmp)
        data = state_play.storage[: state_play.num_windows]
        rows, dims = [], []
        for d in map(Path, cfg.run_dirs):
            c = read_json(d / "config.json")
            if c["playbook"] != config["playbook"] or c["data"] != config["data"] or c["seed"] != config["seed"]:
                raise ValueError(f"{d}: another playbook, data or seed than {first}; its Delta saw other data")
            delta = build_delta(DeltaConfig(**c["delta"]["model"]), state_play.num_plays, playbook)
            delta.load_state_dict(load_checkpoint(d / "checkpoints" / "delta.pt")["module"])
            delta.eval()
            long, short = _sequences(data, delta.max_transitions(), cfg.sequences,
                                     torch.Generator().manual_seed(cfg.seed))
            rows.append((d.name, c["delta"].get("pad_short", False), _nll(delta, *long), _nll(delta, *short),
                         len(long[0]), len(short[0])))
            if cfg.per_dim:
                dims.append((d.name, _per_dim(delta, *long), _per_dim(delta, *short)))
    print("| run folder | pad_short | long episodes: state / play NLL | short episodes: state / play NLL |")
    print("|---|---|---|---|")
    for name, pad, lg, sh, n_long, n_short in rows:
        print(f"| {name} | {pad} | {lg[0]:.3f} / {lg[1]:.3f} | {sh[0]:.3f} / {sh[1]:.3f} |")
    print(f"\n{rows[0][4]} long-episode sequences, {rows[0][5]} short episodes; nats per token")
    for name, (nll_long, same_long), (nll_short, same_short) in dims:
        print(f"\n{name}, per state dimension (states after the first of each sequence):\n")
        print("| dim | long: NLL | long: same bin as before | short: NLL | short: same bin as before |")
        print("|---|---|---|---|---|")
        for j in range(len(nll_long)):
            print(f"| {j} | {nll_long[j]:.2f} | {same_long[j]:.2f} | {nll_short[j]:.2f} | {same_short[j]:.2f} |")
        static = same_short > 0.99
        print(f"\nshort episodes, the {int(static.sum())} dimensions whose bin stays (same > 0.99): NLL "
              f"{nll_short[static].mean():.2f}; the others {nll_short[~static].mean():.2f}")


if __name__ == "__main__":
    main()
