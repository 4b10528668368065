"""The discounted return the demonstrations give each step toward success, with success terminal or not.

    python benchmarks/success_returns.py --files datasets/PushCube-v1.h5 datasets/LiftPegUpright-v1.h5

ManiSkill's ``terminated`` is its success, and its normalized dense reward is positive at every step. Per file:
the mean dense reward off and at success; over the episodes that succeed, the mean return (discount ``--gamma``)
at the first step and at the step before the first success, with the first success terminal (what CQL and IQL
learned before ``BaselineConfig.success_ends``) and with the episode bootstrapped on past it (its recorded
steps, then the value of holding the success: reward 1 per step, 1 / (1 - gamma)). A terminal success that is
worth less than the steps before it makes reaching it a loss to the learner.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_playbook.config import cli
from torchrl_playbook.data import iter_episodes


@dataclass
class SuccessReturnsConfig:
    """Which files, which discount."""

    files: tuple[str, ...] = ("datasets/PushCube-v1.h5", "datasets/LiftPegUpright-v1.h5")
    gamma: float = 0.99


def returns(rewards: np.ndarray, gamma: float, tail: float = 0.0) -> np.ndarray:
    """Discounted return at every step of ``rewards``, ``tail`` the value after its last step."""
    out, acc = np.zeros(len(rewards)), tail
    for i in range(len(rewards) - 1, -1, -1):
        acc = rewards[i] + gamma * acc
        out[i] = acc
    return out


def main(argv=None) -> None:
    cfg = cli(SuccessReturnsConfig, argv=argv, description=__doc__.split("\n\n")[0])
    for f in cfg.files:
        off, at, terminal, bootstrapped = [], [], [], []
        for ep in iter_episodes(f):
            s, r = ep.success.astype(bool), ep.rewards.astype(np.float64)
            off.append(r[~s]), at.append(r[s])
            if not s.any() or not s.argmax():
                continue
            first = int(s.argmax())
            g = returns(r[: first + 1], cfg.gamma)  # success terminal: nothing after the first success
            h = returns(r, cfg.gamma, tail=1.0 / (1.0 - cfg.gamma))  # bootstrapped on, success then held
            terminal.append((g[0], g[first - 1], g[first]))
            bootstrapped.append((h[0], h[first - 1], h[first]))
        t, b = np.mean(terminal, 0), np.mean(bootstrapped, 0)
        print(f"{f}: reward off success {np.concatenate(off).mean():.2f}, at success {np.concatenate(at).mean():.2f}; "
              f"{len(terminal)} episodes, return at the first step / the step before success / at success: "
              f"success terminal {t[0]:.2f} / {t[1]:.2f} / {t[2]:.2f}, bootstrapped {b[0]:.1f} / {b[1]:.1f} / {b[2]:.1f}")


if __name__ == "__main__":
    main()
