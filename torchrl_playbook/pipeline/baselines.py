"""The stages of an offline baseline (BC, CQL, IQL): train on one task's transitions, then act."""
from __future__ import annotations

import torch

from torchrl_playbook.baselines import Baseline, BaselineConfig, action_spec, make_actor, make_baseline
from torchrl_playbook.data import Demonstrations
from torchrl_playbook.pipeline.run import Run
from torchrl_playbook.training import OfflineTrainer


def train_baseline(method: str, cfg: BaselineConfig, demos: Demonstrations, run: Run,
                   match_params: int | None = None, name: str | None = None) -> tuple[Baseline, float]:
    """Train (or resume) ``method`` on ``demos`` (``checkpoint.pt`` in the run folder); returns the baseline (its
    actor in eval mode) and the training wall time of all its steps (from the checkpointed log, so a resumed or
    already finished run reports its whole training)."""
    baseline = make_baseline(method, cfg, demos, action_spec(demos.action_dim), match_params=match_params)
    optimizer = torch.optim.Adam(baseline.loss.parameters(), cfg.lr)
    trainer = OfflineTrainer(name or method, baseline.loss, baseline.loss_fn(), optimizer,
                             demos.step_buffer(cfg.batch_size).sample, cfg.steps,
                             checkpoint=run.dir / "checkpoint.pt", hooks=(baseline.hook(),), logger=run.logger,
                             progress=run.progress, checkpoint_every=max(1, cfg.steps // 10))
    trainer.run()
    baseline.actor.eval()
    # rows logged before "wall_s" existed: their rate was log_every over the interval's wall time
    return baseline, sum(r.get("wall_s", trainer.log_every / r["steps_per_s"]) for r in trainer.history)


def baseline_policy(baseline: Baseline, demos: Demonstrations, spec):
    """The trained actor of ``baseline``, rebuilt with ``spec`` (an env's action spec) for acting in that env."""
    actor = make_actor(demos.obs_dim, demos.action_dim, baseline.hidden, baseline.cfg.depth, spec, demos.obs_loc,
                       demos.obs_scale, tanh=baseline.tanh)
    actor.load_state_dict(baseline.actor.state_dict())
    return actor.eval()
