"""The stages of an offline baseline (BC, CQL, IQL): train on one task's transitions, then act."""
from __future__ import annotations

import torch

from torchrl_playbook.baselines import Baseline, BaselineConfig, action_spec, make_actor, make_baseline
from torchrl_playbook.data import Demonstrations, TrajectoryFileError
from torchrl_playbook.data.trajectories import json_path, read_metadata
from torchrl_playbook.pipeline.run import Run
from torchrl_playbook.training import OfflineTrainer


def train_baseline(method: str, cfg: BaselineConfig, demos: Demonstrations, run: Run,
                   match_params: int | None = None, name: str | None = None) -> tuple[Baseline, float]:
    """Train (or resume) ``method`` on ``demos`` (``checkpoint.pt`` in the run folder); returns the baseline (its
    actor in eval mode) and the training wall time of all its steps (from the checkpointed log, so a resumed or
    already finished run reports its whole training)."""
    baseline = make_baseline(method, cfg, demos, action_spec(demos.action_dim), match_params=match_params)
    if baseline.uses_targets and cfg.reward == "dense":
        check_dense_rewards(demos)
    optimizer = torch.optim.Adam(baseline.loss.parameters(), cfg.lr)
    trainer = OfflineTrainer(name or method, baseline.loss, baseline.loss_fn(), optimizer,
                             demos.step_buffer(cfg.batch_size).sample, cfg.steps,
                             checkpoint=run.dir / "checkpoint.pt", hooks=(baseline.hook(),), logger=run.logger,
                             progress=run.progress, checkpoint_every=max(1, cfg.steps // 10))
    trainer.run()
    baseline.actor.eval()
    # rows logged before "wall_s" existed: their rate was log_every over the interval's wall time
    return baseline, sum(r.get("wall_s", trainer.log_every / r["steps_per_s"]) for r in trainer.history)


def check_dense_rewards(demos: Demonstrations) -> None:
    """The files' rewards must be ManiSkill's normalized dense reward, the scale the TD targets are tuned for: a file
    recorded under another ``reward_mode``, or without rewards (the loader then puts success in their place), is
    refused naming the file, before training (the loader records the episodes it read without rewards)."""
    for path in demos.files:
        mode = read_metadata(path).get("env_info", {}).get("env_kwargs", {}).get("reward_mode")
        if mode not in (None, "normalized_dense"):
            raise TrajectoryFileError(f"{json_path(path)}: env_info.env_kwargs.reward_mode is {mode!r}, but the "
                                      "baselines learn from ManiSkill's 'normalized_dense' reward; record the file "
                                      "with it, or pass --baseline.reward sparse (success as the reward)")
        missing = demos.without_rewards.get(path, [])
        if missing:
            raise TrajectoryFileError(f"{path}: traj_{missing[0]} has no rewards (and {len(missing) - 1} more "
                                      "episodes), which the dense reward needs; pass --baseline.reward sparse")


def baseline_policy(baseline: Baseline, demos: Demonstrations, spec):
    """The trained actor of ``baseline``, rebuilt with ``spec`` (an env's action spec) for acting in that env."""
    actor = make_actor(demos.obs_dim, demos.action_dim, baseline.hidden, baseline.cfg.depth, spec, demos.obs_loc,
                       demos.obs_scale, tanh=baseline.tanh, obs_clip=baseline.obs_clip)
    actor.load_state_dict(baseline.actor.state_dict())
    return actor.eval()
