"""The stages of Playbook+BC (sec 3, App. K), each resumable inside a :class:`~torchrl_playbook.pipeline.Run`:

1. :func:`load_data`: demonstration files -> an on-disk TorchRL storage (``buffers/demos``);
2. :func:`train_playbook`: eq. 3 + IB + VAE on H-step windows (``checkpoints/playbook.pt``);
3. :func:`convert`: the state-play data, one play per window (``buffers/state_play``, ``play_usage.json``);
4. :func:`train_play_bc`: a play selector per task, or one task-conditioned (``checkpoints/play_bc_*.pt``);
5. :func:`save_playbook_bc` / :func:`load_playbook_bc`: the policy's checkpoint (``checkpoints/playbook_bc.pt``);
6. :func:`playbook_bc_policy`: the TorchRL policy of one task, for ``evaluation.evaluate_task`` or a collector.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Callable, Optional

import torch

from torchrl_playbook.config import DataConfig, PlayBCTrainConfig, PlaybookTrainConfig, to_dict, resolve_files
from torchrl_playbook.data import Demonstrations, load_demonstrations
from torchrl_playbook.data.state_play import StatePlayData, convert as convert_demonstrations
from torchrl_playbook.envs import CONTROL_MODE, is_registered
from torchrl_playbook.io import atomic_save, write_json
from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.modules.policy import PlayBC, make_playbook_policy
from torchrl_playbook.objectives import PlayBCLoss, PlaybookLoss
from torchrl_playbook.pipeline.run import Run, remove_matching
from torchrl_playbook.training import OfflineTrainer

logger = logging.getLogger(__name__)

ACTION_DIM = 7  # of CONTROL_MODE


def load_data(cfg: DataConfig, run: Run, horizon: int, buffer: str = "demos") -> Demonstrations:
    """Stage 1: the demonstrations, with episodes shorter than ``horizon`` dropped; every file's JSON must name a
    registered ManiSkill task, state observations and ManiSkill's ``pd_ee_delta_pose`` control mode (unless
    ``cfg.ignore_control_mode``), checked before any episode is read. They are stored in ``buffers/{buffer}``:
    give each set of demonstrations a run keeps at once its own name (a second load into the same folder
    overwrites the first's storage)."""
    demos = load_demonstrations(resolve_files(cfg.files), obs_pad_to=cfg.obs_pad_to, action_dim=ACTION_DIM,
                                min_length=horizon, drop_short=True, scratch_dir=run.dir / "buffers" / buffer,
                                max_episodes_per_file=cfg.max_episodes_per_file, require_metadata=True,
                                control_mode=None if cfg.ignore_control_mode else CONTROL_MODE, obs_mode="state",
                                is_known_task=is_registered)
    logger.info("loaded %d episodes (%d steps) of %s", demos.num_episodes, demos.num_steps, demos.tasks)
    return demos


# what each stage leaves in the run folder, in stage order (buffers are rebuilt by every run)
STAGE_OUTPUTS = (("playbook", ("checkpoints/playbook.pt",)),
                 ("play_bc", ("checkpoints/play_bc*.pt", "checkpoints/playbook_bc.pt")),
                 ("eval", ("eval",)))


def _first_stale_stage(field: str, old: dict, new: dict) -> str:
    if field.startswith("eval."):
        return "eval"
    if field.startswith("play_bc."):
        return "play_bc"
    if field == "playbook.steps" and new.get(field, 0) > old.get(field, 0) and (
            new.get("playbook.reseed_until", 1.0) >= 1.0 or not new.get("playbook.reseed_every", 0)):
        # the playbook's checkpoint trains on to the new length; not when re-seeding stops at a share of the
        # steps, which moves with them (a fresh run would have re-seeded past the old length's cut-off)
        return "play_bc"
    return "playbook"


def remove_stale_outputs(run_dir: Path, changed: list[str], old: dict, new: dict) -> list[Path]:
    """What ``--force`` does to a Playbook+BC run folder: remove the outputs of the first stage a changed field
    affects and of every stage after it, so they are recomputed under the new config; returns what was removed."""
    stages = [name for name, _ in STAGE_OUTPUTS]
    first = min(stages.index(_first_stale_stage(f, old, new)) for f in changed)
    removed = remove_matching(run_dir, [p for _, patterns in STAGE_OUTPUTS[first:] for p in patterns])
    if removed:
        logger.warning("removed what the changed config makes stale: %s", ", ".join(map(str, removed)))
    return removed


def build_playbook(cfg: PlaybookTrainConfig, demos: Demonstrations) -> Playbook:
    """A playbook sized for ``demos``, with their normalization statistics."""
    pb = Playbook(dataclasses.replace(cfg.model, obs_dim=demos.obs_dim, action_dim=demos.action_dim))
    pb.set_normalization(demos.obs_loc, demos.obs_scale)
    return pb


def reseed_hook(loss: PlaybookLoss, every: int, last_step: float) -> Callable:
    """A trainer hook re-seeding the dead plays every ``every`` steps (0: never) up to ``last_step``, onto the
    batch's raw play vectors (:meth:`~torchrl_playbook.modules.plays.PlaySet.reseed_dead`; frozen plays stay)."""

    def reseed(step, batch, _):
        if every and step % every == 0 and step <= last_step:
            n = loss.reseed_dead_plays(batch)
            if n:
                logger.info("step %d: re-seeded %d dead plays", step, n)

    return reseed


def train_playbook(cfg: PlaybookTrainConfig, demos: Demonstrations, run: Run,
                   stop_at: Optional[int] = None) -> Playbook:
    """Stage 2: train (or resume) a playbook on ``demos``; returned in eval mode when training is complete.

    ``stop_at`` ends this call early at that step (the checkpoint is kept): training in several sittings.
    """
    pb = build_playbook(cfg, demos)
    loss = PlaybookLoss(pb, cfg.loss, compile=run.compile)
    rb = demos.window_buffer(cfg.horizon, cfg.batch_size)

    reseed = reseed_hook(loss, cfg.reseed_every, cfg.reseed_until * cfg.steps)
    trainer = OfflineTrainer("playbook", pb, loss, torch.optim.Adam(pb.parameters(), cfg.lr), rb.sample, cfg.steps,
                             checkpoint=run.dir / "checkpoints" / "playbook.pt", hooks=(reseed,), logger=run.logger,
                             progress=run.progress, checkpoint_every=min(1000, max(1, cfg.steps // 10)))
    trainer.run(stop_at=stop_at)
    if trainer.step >= cfg.steps:
        pb.eval()
    return pb


def convert(playbook: Playbook, demos: Demonstrations, run: Run, stride: Optional[int] = None,
            name: str = "state_play") -> StatePlayData:
    """Stage 3: the state-play data (``buffers/{name}``); the windows each task's data puts on each play go to
    ``play_usage.json`` (``{name}_usage.json`` for another ``name``)."""
    state_play = convert_demonstrations(playbook, demos, scratch_dir=run.dir / "buffers" / name, stride=stride)
    write_json({task: state_play.play_histogram(i).tolist() for i, task in enumerate(demos.tasks)},
               run.dir / ("play_usage.json" if name == "state_play" else f"{name}_usage.json"))
    return state_play


def _train_selector(cfg: PlayBCTrainConfig, state_play: StatePlayData, playbook: Playbook, run: Run,
                    task: Optional[int], name: str, normalizer=None) -> PlayBC:
    num_tasks = len(state_play.tasks) if task is None else 0
    bc = PlayBC(playbook.config.obs_dim, state_play.num_plays, num_tasks=num_tasks, hidden=cfg.hidden,
                normalizer=playbook.normalizer if normalizer is None else normalizer)
    rb = state_play.buffer(cfg.batch_size, task=task)
    trainer = OfflineTrainer(name, bc, PlayBCLoss(bc.td_module()), torch.optim.Adam(bc.net.parameters(), cfg.lr),
                             rb.sample, cfg.steps, checkpoint=run.dir / "checkpoints" / f"{name}.pt",
                             logger=run.logger, progress=run.progress)
    trainer.run()
    return bc.eval()


def train_play_bc(cfg: PlayBCTrainConfig, state_play: StatePlayData, playbook: Playbook, run: Run,
                  normalizer=None) -> dict[str, PlayBC]:
    """Stage 4: ``{task: selector}``, one selector per task, or one shared task-conditioned selector; states
    standardized by ``normalizer`` (default: the playbook's)."""
    if cfg.task_conditioned:
        bc = _train_selector(cfg, state_play, playbook, run, None, "play_bc", normalizer)
        return {task: bc for task in state_play.tasks}
    return {task: _train_selector(cfg, state_play, playbook, run, i, f"play_bc_{task}", normalizer)
            for i, task in enumerate(state_play.tasks)}


def save_playbook_bc(path: str | Path, config, playbook: Playbook, selectors: dict[str, PlayBC],
                     tasks: list[str]) -> None:
    """Stage 5: the whole policy in one file (``config`` is the run's, for :func:`load_playbook_bc`)."""
    atomic_save(dict(config=to_dict(config), playbook_config=playbook.config_dict(), playbook=playbook.state_dict(),
                     play_bc={k: v.state_dict() for k, v in selectors.items()}, tasks=tasks), path)


def load_playbook_bc(path: str | Path):
    """Load what :func:`save_playbook_bc` wrote (a run's ``checkpoints/playbook_bc.pt``).

    Returns ``(playbook, selectors, tasks, config)``: the playbook in eval mode, ``{task: PlayBC}`` and the run's
    config dict. ``playbook_bc_policy(playbook, selectors[task], tasks.index(task), env.action_spec)`` then acts.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint (run recipes/maniskill_bc.py first)")
    state = torch.load(path, weights_only=True)
    pb = Playbook(PlaybookConfig(**state["playbook_config"]))
    pb.load_state_dict(state["playbook"])
    pb.eval()
    bc_cfg = state["config"]["play_bc"]
    selectors = {}
    for task, sd in state["play_bc"].items():
        num_tasks = len(state["tasks"]) if bc_cfg["task_conditioned"] else 0
        bc = PlayBC(pb.config.obs_dim, pb.plays.num_plays, num_tasks=num_tasks, hidden=bc_cfg["hidden"],
                    normalizer=pb.normalizer)
        bc.load_state_dict(sd)
        selectors[task] = bc.eval()
    return pb, selectors, state["tasks"], state["config"]


def playbook_bc_policy(playbook: Playbook, bc: PlayBC, task_id: int, spec, replan_every: Optional[int] = None):
    """Stage 6: the Playbook+BC policy of one task: ``bc`` picks plays, ``playbook`` acts (a task-conditioned
    ``bc`` is told ``task_id``); ``replan_every`` as in :func:`~torchrl_playbook.modules.policy.make_playbook_policy`."""
    selector = bc.td_module(task=task_id) if bc.num_tasks else bc.td_module()
    return make_playbook_policy(playbook, selector, spec=spec, replan_every=replan_every)
