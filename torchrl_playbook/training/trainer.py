"""An offline training loop with checkpoints that resume exactly.

:class:`OfflineTrainer` samples a replay buffer, optimizes a loss, logs through a TorchRL logger and saves a
checkpoint (modules, optimizer, step and every RNG state) every ``checkpoint_every`` steps and at least every
``checkpoint_seconds`` of training, atomically. A run
started again with the same checkpoint path continues from the last checkpoint and, because the RNG states
are restored, ends with the same parameters as a run that was never interrupted.
"""
from __future__ import annotations

import logging
import os
import random
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_playbook.io import atomic_save
from torchrl_playbook.objectives import total_loss
from torchrl_playbook.progress import Progress

logger = logging.getLogger(__name__)


def rng_state() -> dict:
    """Every RNG's state in tensors and plain containers, so checkpoints load with ``weights_only=True``."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return dict(torch=torch.get_rng_state(), python=random.getstate(),
                numpy=dict(name=name, keys=torch.from_numpy(keys.astype(np.int64)), pos=int(pos),
                           has_gauss=int(has_gauss), cached=float(cached)))


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    if isinstance(n, tuple):  # checkpoints written before RNG states were stored as tensors
        np.random.set_state(n)
    else:
        np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    random.setstate(state["python"])


# what a checkpoint written before RNG states were tensors needs beyond weights_only's defaults: numpy arrays
_OLD_CHECKPOINT_GLOBALS = [np._core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def load_checkpoint(path: str | os.PathLike) -> dict:
    """``torch.load(path, weights_only=True)``; checkpoints of earlier versions hold a numpy RNG state, whose array
    type is allowed for them (still no arbitrary code)."""
    with torch.serialization.safe_globals(_OLD_CHECKPOINT_GLOBALS):
        return torch.load(path, weights_only=True)


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


class OfflineTrainer:
    """Optimize ``loss_fn(batch) -> TensorDict of loss_* terms and metrics`` on batches of ``sample()``.

    Args:
        name: metric namespace and progress-bar label (``"playbook"`` logs ``playbook/loss_nll`` ...).
        module: everything whose ``state_dict`` is checkpointed (an ``nn.Module`` or ``nn.ModuleDict``).
        loss_fn: the loss (e.g. a TorchRL ``LossModule``).
        optimizer: over the trainable parameters.
        sample: returns the next batch (e.g. ``replay_buffer.sample``).
        steps: total optimization steps.
        checkpoint: file of the checkpoint; when it exists the run resumes from it.
        checkpoint_every: steps between checkpoints.
        checkpoint_seconds: also checkpoint once this long has passed since the last one, so a kill loses at most
            that much training however slow a step is (a CQL step on one core is about half a second); None: by
            steps only.
        hooks: ``hook(step, batch, loss_td)`` called after every step (e.g. dead-play reseeding, target updates).
        logger: a TorchRL logger (``torchrl.record.loggers``) or None.
        flush_denormal: flush subnormal floats to zero while training (CPU): on x86 CPUs arithmetic on subnormals
            is many times slower, and a CQL configuration produced them after a few hundred steps
            (``benchmarks/loss_speed.py --no-flush-denormal`` compares).
    """

    def __init__(self, name: str, module: nn.Module, loss_fn: Callable[[TensorDictBase], TensorDictBase],
                 optimizer: torch.optim.Optimizer, sample: Callable[[], TensorDictBase], steps: int, *,
                 checkpoint: Optional[str | os.PathLike] = None, checkpoint_every: int = 1000,
                 checkpoint_seconds: Optional[float] = 300.0, log_every: int = 100,
                 grad_clip: Optional[float] = 10.0, hooks: tuple = (), logger=None,
                 progress: bool = True, flush_denormal: bool = True):
        self.flush_denormal = flush_denormal
        self.name, self.module, self.loss_fn, self.optimizer = name, module, loss_fn, optimizer
        self.sample, self.steps = sample, steps
        self.checkpoint = Path(checkpoint) if checkpoint else None
        self.checkpoint_every, self.log_every, self.grad_clip = checkpoint_every, log_every, grad_clip
        self.checkpoint_seconds = checkpoint_seconds
        self.hooks, self.logger, self.progress = hooks, logger, progress
        self.step = 0
        self.history: list[dict] = []
        self._unlogged: list[dict] = []  # rows waiting for the next checkpoint (see _flush_log)

    def state_dict(self) -> dict:
        return dict(step=self.step, module=self.module.state_dict(), optimizer=self.optimizer.state_dict(),
                    rng=rng_state(), history=self.history)

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state["module"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = state["step"]
        self.history = state.get("history", [])
        set_rng_state(state["rng"])

    def save(self) -> None:
        if self.checkpoint is not None:
            atomic_save(self.state_dict(), self.checkpoint)
        self._flush_log()

    def maybe_resume(self) -> bool:
        if self.checkpoint is not None and self.checkpoint.exists():
            try:
                state = load_checkpoint(self.checkpoint)
            except Exception as err:  # a checkpoint is written atomically; one that does not load is not ours
                first_line = str(err).strip().splitlines()[0] if str(err).strip() else ""
                raise RuntimeError(f"{self.checkpoint}: not a loadable checkpoint ({type(err).__name__}: "
                                   f"{first_line}); delete it to train this stage from the start") from err
            self.load_state_dict(state)
            logger.info("%s: resumed from %s at step %d", self.name, self.checkpoint, self.step)
            return True
        return False

    def _flush_log(self) -> None:
        """Send the rows of the steps a checkpoint now holds to the logger. Logged only once checkpointed, a step
        reaches the logs once even when a run is killed and resumed from an earlier checkpoint."""
        if self.logger is not None:
            for row in self._unlogged:
                for k, v in row.items():
                    if k != "step":
                        self.logger.log_scalar(f"{self.name}/{k}", v, step=row["step"])
        self._unlogged.clear()

    def run(self, stop_at: Optional[int] = None) -> list[dict]:
        """Train to ``steps`` (or stop early at ``stop_at``, e.g. to test resuming); returns the logged history."""
        self.maybe_resume()
        end = self.steps if stop_at is None else min(stop_at, self.steps)
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        bar = Progress(self.steps, self.name, initial=self.step, unit="step", enabled=self.progress)
        if self.flush_denormal:
            torch.set_flush_denormal(True)
        try:
            self._loop(end, params, bar)
        finally:
            if self.flush_denormal:
                torch.set_flush_denormal(False)  # torch's default; it has no getter to restore another state
            bar.close()
        return self.history

    def _loop(self, end: int, params: list, bar) -> None:
        t0, step0 = time.perf_counter(), self.step
        saved_at = time.monotonic()
        while self.step < end:
            batch = self.sample()
            loss_td = self.loss_fn(batch)
            loss = total_loss(loss_td)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
            self.optimizer.step()
            self.step += 1
            for hook in self.hooks:
                hook(self.step, batch, loss_td)
            if self.step % self.log_every == 0 or self.step == end:
                row = {k: float(v.detach()) for k, v in loss_td.items() if v.numel() == 1}
                row["loss"] = float(loss.detach())
                # the steps since the last row: fewer than log_every at the end, or after resuming off the grid
                row["wall_s"] = time.perf_counter() - t0
                row["steps_per_s"] = (self.step - step0) / max(row["wall_s"], 1e-9)
                t0, step0 = time.perf_counter(), self.step
                self.history.append(dict(step=self.step, **row))
                self._unlogged.append(self.history[-1])
                bar.set_postfix(loss=f"{row['loss']:.3f}")
            overdue = self.checkpoint_seconds is not None and time.monotonic() - saved_at >= self.checkpoint_seconds
            if self.step % self.checkpoint_every == 0 or self.step == end or overdue:
                self.save()
                saved_at = time.monotonic()
            bar.update(1)
