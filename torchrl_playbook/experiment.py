"""Typed configs, factories and stages shared by the recipes and benchmarks.

A run lives in one folder: ``config.json``, ``checkpoints/`` (playbook, play BC per task), ``metrics/`` (the
TorchRL logger's output), ``eval/`` (per-task results and videos) and ``results.md``. Every stage resumes:
an interrupted run started again with the same ``--run-dir`` continues where it stopped.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

logger = logging.getLogger(__name__)

DEFAULT_FILES = ("datasets/PushCube-v1.h5", "datasets/LiftPegUpright-v1.h5")


@dataclass
class DataConfig:
    """Demonstrations."""

    files: tuple[str, ...] = DEFAULT_FILES
    """ManiSkill trajectory files (.h5 with a .json beside), one task each"""
    obs_pad_to: Optional[int] = None
    """zero-pad states to this size (default: the largest state of the files)"""
    max_episodes_per_file: Optional[int] = None
    """read at most this many episodes per file"""


@dataclass
class PlaybookTrainConfig:
    """The playbook and its training (sec 3)."""

    steps: int = 10_000
    """optimization steps"""
    batch_size: int = 128
    """windows per batch"""
    lr: float = 3e-4
    """Adam learning rate"""
    horizon: int = 10
    """window size H"""
    num_plays: int = 32
    """N"""
    num_primitives: int = 16
    """M"""
    hidden: int = 256
    """width of the embedding / VAE networks"""
    primitive_hidden: int = 64
    """width of each primitive"""
    action_latent_dim: int = 16
    """size of z^a"""
    state_latent_dim: int = 32
    """size of z^s"""
    c1: float = 1.0
    """codebook weight"""
    c2: float = 0.25
    """commitment weight"""
    c3: float = 0.1
    """IB weight (0: ablation beta)"""
    c4: float = 0.1
    """state-VAE weight"""
    ib_beta: float = 1e-2
    """KL penalty of the IB (0: ablation alpha)"""
    composite: Literal["product", "mixture"] = "product"
    """MCP product, or Gaussian mixture (ablation delta)"""
    fixed_one_hot: bool = False
    """fixed one-hot plays (ablation gamma; needs num_plays == num_primitives)"""
    reseed_every: int = 1000
    """steps between dead-play re-seeding (0: never)"""
    reseed_until: float = 1.0
    """fraction of the steps after which dead plays are no longer re-seeded, so the last ones settle (1.0: to the
    end, as in the measured tables)"""


@dataclass
class PlayBCTrainConfig:
    """The play selector of Playbook+BC."""

    steps: int = 3000
    """optimization steps per task"""
    batch_size: int = 256
    """state-play pairs per batch"""
    lr: float = 3e-4
    """Adam learning rate"""
    hidden: int = 256
    """width"""
    task_conditioned: bool = False
    """one selector for all tasks with a task id input, instead of one per task"""
    window_stride: Optional[int] = None
    """start a state-play window every this many steps (1..H; default H: non-overlapping, as in the paper)"""


@dataclass
class EvalConfig:
    """Evaluation in ManiSkill (success_once and success_at_end over full-length episodes)."""

    episodes: int = 100
    """episodes per task"""
    seed: int = 0
    """evaluation seed"""
    video: bool = True
    """record the first episode of each task to mp4"""
    video_size: int = 128
    """frame side in pixels (CPU rendering is slow)"""
    max_episode_steps: Optional[int] = None
    """override the tasks' registered episode length"""
    fresh_scene: bool = False
    """rebuild the scene before every episode (ManiSkill's reconfiguration_freq=1), so that no simulator state
    carries from one episode into the next; about 0.4 s more per episode on the CPU"""


@dataclass
class LoggerConfig:
    """TorchRL logger."""

    backend: Literal["csv", "wandb", "tensorboard"] = "csv"
    """logger type"""
    wandb_mode: Literal["offline", "online"] = "offline"
    """wandb mode (offline needs no account)"""
    project: str = "torchrl_playbook"
    """wandb project"""


@dataclass
class PlaybookBCConfig:
    """Train a playbook on demonstrations, convert them, train play BC, evaluate in ManiSkill."""

    data: DataConfig = field(default_factory=DataConfig)
    playbook: PlaybookTrainConfig = field(default_factory=PlaybookTrainConfig)
    play_bc: PlayBCTrainConfig = field(default_factory=PlayBCTrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    seed: int = 0
    """training seed"""
    run_dir: Optional[str] = None
    """run folder (default runs/playbook_bc__{seed}__{time}); an existing one is resumed"""
    threads: Optional[int] = None
    """torch CPU threads (default: torch's choice)"""
    progress: bool = True
    """progress bars"""


PRESETS = {
    "default": dict(),
    # Table 18's settings (Tables 9/18 of the paper): H 10, batch 128, lr 3e-4, 3e5 steps, N 32 / M 16.
    "paper": dict(playbook=dict(steps=300_000, batch_size=128, lr=3e-4, horizon=10, num_plays=32, num_primitives=16,
                                state_latent_dim=64, action_latent_dim=32), play_bc=dict(steps=50_000)),
    # a minute-long end-to-end run, for smoke tests
    "smoke": dict(playbook=dict(steps=60, batch_size=32, reseed_every=20), play_bc=dict(steps=50, batch_size=64),
                  eval=dict(episodes=2, max_episode_steps=12, video_size=64),
                  data=dict(max_episodes_per_file=40)),
}


def apply_preset(cfg: PlaybookBCConfig, preset: str) -> PlaybookBCConfig:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    for section, values in PRESETS[preset].items():
        setattr(cfg, section, dataclasses.replace(getattr(cfg, section), **values))
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def resolve_files(files, root: Optional[Path] = None) -> list[Path]:
    """Relative paths are taken from the working directory, then from the repository root."""
    root = root or Path(__file__).resolve().parents[1]
    out = []
    for f in files:
        p = Path(f)
        out.append(p if p.is_absolute() or p.exists() else root / p)
    return out


# -- factories -----------------------------------------------------------------------------------------------
def make_logger(cfg: LoggerConfig, run_dir: Path, exp_name: str):
    from torchrl.record.loggers import get_logger

    import importlib.util

    needs = {"wandb": "wandb", "tensorboard": "tensorboard"}.get(cfg.backend)
    if needs and importlib.util.find_spec(needs) is None:
        raise ImportError(f"--logger.backend {cfg.backend} needs the {needs!r} package: pip install -e '.[{needs}]'")
    kwargs = {}
    if cfg.backend == "wandb":
        kwargs["wandb_kwargs"] = dict(mode=cfg.wandb_mode, project=cfg.project, dir=str(run_dir))
    return get_logger(cfg.backend, logger_name=str(run_dir / "metrics"), experiment_name=exp_name, **kwargs)


def make_demonstrations(cfg: DataConfig, run_dir: Path, horizon: int):
    from torchrl_playbook.data import load_demonstrations

    return load_demonstrations(resolve_files(cfg.files), obs_pad_to=cfg.obs_pad_to, action_dim=7, min_length=horizon,
                               drop_short=True, scratch_dir=run_dir / "buffers" / "demos",
                               max_episodes_per_file=cfg.max_episodes_per_file)


def make_playbook(cfg: PlaybookTrainConfig, demos):
    from torchrl_playbook.modules import Playbook, PlaybookConfig

    pb = Playbook(PlaybookConfig(
        obs_dim=demos.obs_dim, action_dim=demos.action_dim, horizon=cfg.horizon, num_plays=cfg.num_plays,
        num_primitives=cfg.num_primitives, hidden=cfg.hidden, primitive_hidden=cfg.primitive_hidden,
        action_latent_dim=cfg.action_latent_dim, state_latent_dim=cfg.state_latent_dim, composite=cfg.composite,
        fixed_one_hot=cfg.fixed_one_hot,
    ))
    pb.set_normalization(demos.obs_loc, demos.obs_scale)
    return pb


# -- stages --------------------------------------------------------------------------------------------------
def train_playbook(cfg: PlaybookTrainConfig, demos, run_dir: Path, log=None, progress: bool = True,
                   stop_at: Optional[int] = None):
    """Train (or resume) a playbook on ``demos``; returns (playbook, trainer).

    ``stop_at`` ends this call early at that step (the checkpoint is kept): training in several sittings.
    """
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.training import OfflineTrainer

    pb = make_playbook(cfg, demos)
    loss = PlaybookLoss(pb, c1=cfg.c1, c2=cfg.c2, c3=cfg.c3, c4=cfg.c4, ib_beta=cfg.ib_beta)
    rb = demos.window_buffer(cfg.horizon, cfg.batch_size)

    def reseed(step, batch, _):
        if cfg.reseed_every and step % cfg.reseed_every == 0 and step <= cfg.reseed_until * cfg.steps:
            n = loss.reseed_dead_plays(batch)
            if n:
                logger.info("step %d: re-seeded %d dead plays", step, n)

    trainer = OfflineTrainer("playbook", pb, loss, torch.optim.Adam(pb.parameters(), cfg.lr), rb.sample, cfg.steps,
                             checkpoint=run_dir / "checkpoints" / "playbook.pt", hooks=(reseed,), logger=log,
                             progress=progress, checkpoint_every=min(1000, max(1, cfg.steps // 10)))
    trainer.run(stop_at=stop_at)
    return pb, trainer


def train_play_bc(cfg: PlayBCTrainConfig, state_play, obs_dim: int, normalizer, run_dir: Path, task: Optional[int],
                  log=None, progress: bool = True, name: str = "play_bc"):
    """Train (or resume) a play selector on the state-play data (of one task, or all with a task input)."""
    from torchrl_playbook.modules.policy import PlayBC
    from torchrl_playbook.objectives import PlayBCLoss
    from torchrl_playbook.training import OfflineTrainer

    num_tasks = len(state_play.tasks) if task is None else 0
    bc = PlayBC(obs_dim, state_play.num_plays, num_tasks=num_tasks, hidden=cfg.hidden, normalizer=normalizer)
    rb = state_play.buffer(cfg.batch_size, task=task)
    loss = PlayBCLoss(bc.td_module())
    trainer = OfflineTrainer(name, bc, loss, torch.optim.Adam(bc.net.parameters(), cfg.lr), rb.sample, cfg.steps,
                             checkpoint=run_dir / "checkpoints" / f"{name}.pt", logger=log, progress=progress)
    trainer.run()
    return bc, trainer


def seen_initial_states(demos, task: str, cfg: EvalConfig) -> int:
    """How many of the evaluation episodes start from a state (ManiSkill seed) a demonstration of ``task`` started
    from; warns when there are any, since those episodes are not held out."""
    from torchrl_playbook.evaluation import episode_seeds

    seen = demos.episode_seeds(task)
    n = sum(s in seen for s in episode_seeds(cfg.episodes, cfg.seed))
    if n:
        logger.warning("%s: %d of the %d evaluation episodes (eval seed %d) start where a demonstration in %s "
                       "started; they are not held out (generate data with another --seed, or evaluate with "
                       "another seed)", task, n, cfg.episodes, cfg.seed, ", ".join(map(str, demos.files)))
    return n


def evaluate_policy(make_policy, task: str, obs_dim: int, cfg: EvalConfig, out_dir: Path, progress: bool = True,
                    demos=None):
    """Evaluate ``make_policy(env)`` on ``task``; results are cached as ``out_dir/{task}.json``.

    With ``demos`` the summary also counts ``seen_initial_states``: episodes that start where a demonstration did.
    """
    from torchrl_playbook.envs import ManiSkillEnv
    from torchrl_playbook.evaluation import evaluate

    cached = out_dir / f"{task}.json"
    if cached.exists():
        return json.loads(cached.read_text())
    seen = seen_initial_states(demos, task, cfg) if demos is not None else None
    extra = dict(reconfiguration_freq=1) if cfg.fresh_scene else {}
    env = ManiSkillEnv(task, obs_pad_to=obs_dim, render_size=cfg.video_size, max_episode_steps=cfg.max_episode_steps,
                       **extra)
    try:
        result = evaluate(make_policy(env), env, cfg.episodes, cfg.seed, video_dir=out_dir if cfg.video else None,
                          progress=progress)
    finally:
        env.close()
    summary = result.summary()
    summary.update(success_once_per_episode=result.success_once, success_at_end_per_episode=result.success_at_end,
                   episode_seeds=result.episode_seeds, videos=result.videos)
    if seen is not None:
        summary["seen_initial_states"] = seen
    out_dir.mkdir(parents=True, exist_ok=True)
    cached.write_text(json.dumps(summary))
    return summary


def load_playbook_bc(path: str | Path):
    """Load what :func:`run_playbook_bc` saved in ``checkpoints/playbook_bc.pt``.

    Returns ``(playbook, selectors, tasks, config)``: the playbook in eval mode, ``{task: PlayBC}`` and the run's
    config dict. ``make_playbook_policy(playbook, selectors[task].td_module(), spec)`` then acts.
    """
    from torchrl_playbook.modules import Playbook, PlaybookConfig
    from torchrl_playbook.modules.policy import PlayBC

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint (run recipes/maniskill_bc.py first)")
    state = torch.load(path, weights_only=False)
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


def playbook_bc_policy(pb, bc, task_id: int, spec, replan_every: int | None = None):
    """The Playbook+BC policy of one task: ``bc`` picks plays, ``pb`` acts (a task-conditioned ``bc`` is told
    ``task_id``); ``replan_every`` as in :func:`~torchrl_playbook.modules.policy.make_playbook_policy`."""
    from torchrl_playbook.modules.policy import make_playbook_policy

    policy = make_playbook_policy(pb, bc.td_module(), spec=spec, replan_every=replan_every)
    if bc.num_tasks:
        return lambda td: policy(td.set("task", torch.full(td.batch_size, task_id)))
    return policy


def results_table(rows: list[dict]) -> str:
    lines = ["| task | success_once (mean ± std) | success_at_end (mean ± std) | episodes | wall time (s) |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        once, end = np.asarray(r["success_once_per_episode"], float), np.asarray(r["success_at_end_per_episode"], float)
        lines.append(f"| {r['task']} | {once.mean():.2f} ± {once.std():.2f} | {end.mean():.2f} ± {end.std():.2f} | "
                     f"{r['episodes']} | {r['wall_time_s']:.0f} |")
    return "\n".join(lines)


def run_playbook_bc(cfg: PlaybookBCConfig) -> dict:
    """The whole Playbook+BC pipeline; returns per-task evaluation summaries and timings."""
    from torchrl_playbook.data.state_play import convert
    from torchrl_playbook.training import atomic_save, seed_everything

    stride = cfg.play_bc.window_stride
    if stride is not None and not 1 <= stride <= cfg.playbook.horizon:
        # checked before hours of playbook training, not at the conversion after them
        raise ValueError(f"play_bc.window_stride must be in 1..playbook.horizon={cfg.playbook.horizon}, got {stride}")
    t_start = time.time()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir or f"runs/playbook_bc__{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    seed_everything(cfg.seed)
    log = make_logger(cfg.logger, run_dir, "playbook_bc")
    timings = {}

    t = time.time()
    demos = make_demonstrations(cfg.data, run_dir, cfg.playbook.horizon)
    timings["load_s"] = time.time() - t
    logger.info("loaded %d episodes (%d steps) of %s", demos.num_episodes, demos.num_steps, demos.tasks)

    t = time.time()
    pb, _ = train_playbook(cfg.playbook, demos, run_dir, log, cfg.progress)
    pb.eval()
    timings["playbook_s"] = time.time() - t

    t = time.time()
    state_play = convert(pb, demos, scratch_dir=run_dir / "buffers" / "state_play", stride=stride)
    usage = {task: state_play.play_histogram(i).tolist() for i, task in enumerate(demos.tasks)}
    (run_dir / "play_usage.json").write_text(json.dumps(usage))
    timings["convert_s"] = time.time() - t

    t = time.time()
    selectors = {}
    if cfg.play_bc.task_conditioned:
        bc, _ = train_play_bc(cfg.play_bc, state_play, demos.obs_dim, pb.normalizer, run_dir, None, log, cfg.progress)
        selectors = {task: bc for task in demos.tasks}
    else:
        for i, task in enumerate(demos.tasks):
            selectors[task], _ = train_play_bc(cfg.play_bc, state_play, demos.obs_dim, pb.normalizer, run_dir, i, log,
                                               cfg.progress, name=f"play_bc_{task}")
    timings["play_bc_s"] = time.time() - t
    atomic_save(dict(config=to_dict(cfg), playbook_config=pb.config_dict(), playbook=pb.state_dict(),
                     play_bc={k: v.state_dict() for k, v in selectors.items()}, tasks=demos.tasks),
                run_dir / "checkpoints" / "playbook_bc.pt")

    rows = []
    for task in demos.tasks:
        t = time.time()
        bc = selectors[task]
        bc.eval()
        task_id = demos.task_id(task)

        def make_policy(env, bc=bc, task_id=task_id):
            return playbook_bc_policy(pb, bc, task_id, env.action_spec)

        summary = evaluate_policy(make_policy, task, demos.obs_dim, cfg.eval, run_dir / "eval", cfg.progress,
                                  demos=demos)
        rows.append(summary)
        if log is not None:
            log.log_scalar(f"eval/{task}/success_once", summary["success_once"], step=0)
            log.log_scalar(f"eval/{task}/success_at_end", summary["success_at_end"], step=0)
    timings["eval_s"] = sum(r["wall_time_s"] for r in rows)
    timings["total_s"] = time.time() - t_start
    table = results_table(rows)
    (run_dir / "results.md").write_text(table + "\n")
    (run_dir / "timings.json").write_text(json.dumps(timings, indent=1))
    return dict(rows=rows, table=table, timings=timings, run_dir=str(run_dir), play_usage=usage)
