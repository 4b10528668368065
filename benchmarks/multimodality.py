"""How multi-modal is a demonstration file where it matters: in the same states, do strategies act differently?

    python benchmarks/multimodality.py datasets/PushCube-v1.h5 datasets/LiftPegUpright-v1.h5

A single-Gaussian policy pi(a|s) is only hurt by several strategies where their states overlap: once a
strategy's states are its own, the state tells the policy which mode it is in. For a sample of demonstration
steps this finds the k nearest states (normalized per dimension) in *other* episodes and reports, per phase of
the episode (step t):

* ``mixed``: the fraction of those neighbours that follow a different strategy (0: the state identifies the
  strategy; the chance level is printed beside it);
* ``gap``: mean action distance to different-strategy neighbours over that to same-strategy neighbours, over
  the steps that have both (1: the strategies act alike there; > 1: they disagree, so their average is a
  different action);
* ``avg_err``: how far the average of the neighbours' actions lies from the step's own action, over the
  same for same-strategy neighbours only: what averaging the modes costs a unimodal regressor.

Strategies come from each episode's ``strategy`` in the file's JSON (written by ``torchrl_playbook.data.collect``).
"""
from __future__ import annotations

import json
import sys
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import torch
import tyro

from torchrl_playbook.config import cli
from torchrl_playbook.data import load_demonstrations, read_metadata


@dataclass
class MultimodalityConfig:
    """Which files to analyse, and how."""

    files: tyro.conf.Positional[tuple[str, ...]] = tyro.MISSING
    """demonstration files (.h5 with a .json beside), one or more"""
    samples: int = 1000
    """sampled steps per phase"""
    k: Annotated[int, tyro.conf.arg(aliases=("-k",))] = 10
    """nearest neighbours"""
    seed: int = 0
    """seed of the sampled steps"""
    json: Optional[str] = None
    """also write the rows here"""


PHASES = ((0, 1), (1, 3), (3, 8), (8, 15), (15, 10_000))


def load(path: str):
    """Per step of ``path``: observation, action, strategy, step in episode, episode."""
    with tempfile.TemporaryDirectory() as tmp:
        demos = load_demonstrations(path, scratch_dir=tmp)
        steps = demos.storage[: demos.num_steps]
        strategies = demos.episode_field("strategy")
        if any(s is None for s in strategies):
            raise SystemExit(f"{path}: some episodes have no 'strategy' in the JSON; made by another tool?")
        ep = steps["episode"].numpy()
        return (steps["observation"].numpy(), steps["action"].numpy(), np.array(strategies)[ep],
                steps["step_count"].numpy(), ep)


def analyse(path: str, samples: int, k: int, seed: int) -> list[dict]:
    obs, act, strat, step, ep = load(path)
    x = torch.as_tensor((obs - obs.mean(0)) / (obs.std(0) + 1e-6), dtype=torch.float32)
    a = torch.as_tensor(act, dtype=torch.float32)
    ep_t = torch.as_tensor(ep)
    codes = {s: i for i, s in enumerate(sorted(set(strat)))}
    st = torch.as_tensor([codes[s] for s in strat])
    rng = np.random.default_rng(seed)
    rows = []
    for lo, hi in PHASES:
        idx = np.flatnonzero((step >= lo) & (step < hi))
        if len(idx) == 0:
            continue
        idx = torch.as_tensor(rng.choice(idx, min(samples, len(idx)), replace=False))
        d = torch.cdist(x[idx], x)
        d[ep_t[idx, None] == ep_t[None]] = float("inf")  # neighbours from other episodes only
        nn_ = d.topk(k, largest=False).indices
        other = st[nn_] != st[idx, None]
        dist = (a[nn_] - a[idx, None]).norm(dim=-1)
        both = other.any(1) & (~other).any(1)
        # ratio of means over the sample, not a mean of ratios: same-strategy actions can coincide exactly
        d_other = ((dist * other).sum(1) / other.sum(1).clamp(min=1))[both]
        d_same = ((dist * ~other).sum(1) / (~other).sum(1).clamp(min=1))[both]
        same = ~other
        avg_all = (a[nn_].mean(1) - a[idx]).norm(dim=-1)
        avg_same = ((a[nn_] * same[..., None]).sum(1) / same.sum(1, keepdim=True).clamp(min=1) - a[idx]).norm(dim=-1)
        has_same = same.any(1)
        counts = Counter(strat[idx.numpy()])
        chance = 1 - sum((c / len(idx)) ** 2 for c in counts.values())
        rows.append(dict(task=read_metadata(path)["env_info"]["env_id"], steps=(f"{lo}" if hi == lo + 1 else f"{lo}-{hi - 1}") if hi < 10_000
                         else f"{lo}+", n=len(idx), mixed=float(other.float().mean()), chance=float(chance),
                         gap=float(d_other.mean() / d_same.mean().clamp(min=1e-6)) if both.any() else float("nan"),
                         avg_err=float(avg_all[has_same].mean() / avg_same[has_same].mean().clamp(min=1e-6))))
    return rows


def main(argv=None) -> None:
    cfg = cli(MultimodalityConfig, argv=argv, description=__doc__.split("\n\n")[0])
    if not cfg.files:  # tyro reads a variable-length positional as zero or more values
        print("error: the following arguments are required: files (see --help)", file=sys.stderr)
        raise SystemExit(2)
    rows = [r for f in cfg.files for r in analyse(f, cfg.samples, cfg.k, cfg.seed)]
    print("| task | steps | sampled | mixed (chance) | gap | avg_err |\n| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['task']} | {r['steps']} | {r['n']} | {r['mixed']:.2f} ({r['chance']:.2f}) | {r['gap']:.2f} | "
              f"{r['avg_err']:.2f} |")
    if cfg.json:
        Path(cfg.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
