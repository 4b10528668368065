"""The run folder every recipe writes into, and the timing of its stages.

A run lives in one folder: ``config.json``, ``checkpoints/``, ``buffers/`` (on-disk replay buffers),
``metrics/`` (the TorchRL logger's output), ``eval/`` (per-task results and videos), ``timings.json`` and
``results.md``. Started again with the same folder, a run resumes every stage; started with another config,
it stops before any work and names the fields that differ (``--force`` resumes anyway and records the new one).
"""
from __future__ import annotations

import importlib.util
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import torch
from torchrl.record.loggers import Logger, get_logger

from torchrl_playbook.config import LoggerConfig, RunConfig, to_dict
from torchrl_playbook.io import check_config, write_json
from torchrl_playbook.training import seed_everything

logger = logging.getLogger(__name__)

# fields of a recipe's config that change how a run is shown or stored, never its results
NOT_RESULTS = ("run", "logger")


@dataclass
class Run:
    """An open run folder: where stages write, the logger they log to, and how long each took."""

    dir: Path
    logger: Optional[Logger] = None
    progress: bool = True
    timings: dict = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time a stage: its wall time lands in ``timings[f"{name}_s"]``."""
        logger.info("stage %s", name)
        start = time.time()
        yield
        self.timings[f"{name}_s"] = time.time() - start

    def log(self, key: str, value: float, step: int = 0) -> None:
        if self.logger is not None:
            self.logger.log_scalar(key, value, step=step)

    def write_timings(self, total_s: float) -> None:
        self.timings["total_s"] = total_s
        write_json(self.timings, self.dir / "timings.json", indent=1)


def make_logger(cfg: LoggerConfig, run_dir: Path, exp_name: str) -> Logger:
    needs = {"wandb": "wandb", "tensorboard": "tensorboard"}.get(cfg.backend)
    if needs and importlib.util.find_spec(needs) is None:
        raise ImportError(f"--logger.backend {cfg.backend} needs the {needs!r} package: pip install -e '.[{needs}]'")
    kwargs = {}
    if cfg.backend == "wandb":
        kwargs["wandb_kwargs"] = dict(mode=cfg.wandb_mode, project=cfg.project, dir=str(run_dir))
    return get_logger(cfg.backend, logger_name=str(run_dir / "metrics"), experiment_name=exp_name, **kwargs)


def open_run(config, name: str, seed: int, run: RunConfig, logger_cfg: Optional[LoggerConfig] = None) -> Run:
    """Create or resume the run folder of ``config`` (a recipe's whole config), refusing a changed config; then
    set torch's threads, seed every RNG and open the logger."""
    if run.threads:
        torch.set_num_threads(run.threads)
    run_dir = Path(run.run_dir or f"runs/{name}__{seed}__{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    record = config if isinstance(config, dict) else to_dict(config)
    check_config(run_dir / "config.json", record, ignore=NOT_RESULTS, force=run.force)
    seed_everything(seed)
    log = make_logger(logger_cfg, run_dir, name) if logger_cfg is not None else None
    return Run(dir=run_dir, logger=log, progress=run.progress)
