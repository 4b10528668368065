"""How far a demonstration file's states lie from its normalizer's statistics, the inputs of the baselines' networks.

    python benchmarks/state_outliers.py datasets/PushCube-v1.h5 datasets/LiftPegUpright-v1.h5 datasets/PlayTable-v1.h5

Per file: each state and next state normalized as the baselines' networks see it (by the file's per-dimension mean
and standard deviation over its states, ``Demonstrations.obs_loc`` / ``obs_scale``), then the largest |z| over
every dimension, its 99.9% quantile, the share of transitions with some |z| above 10 (the default ``obs_clip``,
where the critics of CQL and IQL clip), and the dimensions reaching furthest with their scale. A state far out is
where a critic bootstrapping from it extrapolates (results/README.md, "Outlying states and the critics").
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
import tyro

from torchrl_playbook.config import DataConfig, cli
from torchrl_playbook.pipeline import Run, load_data


@dataclass
class StateOutliersConfig:
    """Which files to read."""

    files: tyro.conf.Positional[tuple[str, ...]] = ()
    """demonstration files (.h5, each beside its .json)"""
    max_episodes: Optional[int] = None
    """episodes read per file (None: all)"""
    clip: float = 10.0
    """the |z| counted as outlying"""
    top: int = 3
    """dimensions listed per file"""


def outlier_figures(observation: torch.Tensor, next_observation: torch.Tensor, loc: torch.Tensor,
                    scale: torch.Tensor, clip: float) -> dict:
    """|z| = |x - loc| / scale of states and next states [T, D]: the per-dimension maximum over both [D], the
    99.9% quantile of each transition's largest |z|, and the share of transitions with some |z| above ``clip``
    (in the state or the next state)."""
    z = torch.stack([(observation - loc) / scale, (next_observation - loc) / scale]).abs()  # [2, T, D]
    per_step = z.amax(dim=(0, 2))
    return dict(dim_max=z.amax(dim=(0, 1)), q999=float(per_step.quantile(0.999)),
                beyond=float((per_step > clip).float().mean()))


def main(argv=None) -> None:
    cfg = cli(StateOutliersConfig, argv=argv, description=__doc__.split("\n\n")[0])
    if not cfg.files:
        raise SystemExit("name at least one demonstration file (.h5)")
    for f in cfg.files:
        if not Path(f).exists():
            raise SystemExit(f"{f}: no such file")
    for f in cfg.files:
        with tempfile.TemporaryDirectory() as scratch:
            demos = load_data(DataConfig(files=(f,), max_episodes_per_file=cfg.max_episodes), Run(Path(scratch)),
                              horizon=1)
            data = demos.storage[: demos.num_steps]
            fig = outlier_figures(data["observation"], data["next", "observation"], demos.obs_loc, demos.obs_scale,
                                  cfg.clip)
        dim_max = fig["dim_max"]
        order = dim_max.argsort(descending=True)[: cfg.top].tolist()
        dims = ", ".join(f"dim {d}: {float(dim_max[d]):.1f} (scale {float(demos.obs_scale[d]):.1e})" for d in order)
        print(f"{f}: {demos.num_steps} transitions, max |z| {float(dim_max.max()):.1f}, 99.9% {fig['q999']:.1f}, "
              f"beyond {cfg.clip:g}: {100 * fig['beyond']:.2f}% of transitions; furthest: {dims}")


if __name__ == "__main__":
    main()
