"""Typed configs of every stage, their presets, and the command line that reads them (tyro).

Each model has one config, defined beside the model (:class:`~torchrl_playbook.modules.PlaybookConfig`,
:class:`~torchrl_playbook.objectives.PlaybookLossConfig`, :class:`~torchrl_playbook.baselines.BaselineConfig`);
the stage configs here embed them without a prefix, so ``--playbook.num-plays`` sets ``PlaybookConfig.num_plays``
and ``--playbook.c3`` sets ``PlaybookLossConfig.c3``. Presets are named partial configs applied before the
command line (:func:`cli`), so flags given after ``--preset`` override them.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Optional, Sequence, TypeVar

import tyro

from torchrl_playbook.checks import FieldError, check_range, check_tree, deferred, positive, run_checks
from torchrl_playbook.evaluation import EPISODE_SEED_BASE, EPISODE_SEED_STRIDE
from torchrl_playbook.modules.playbook import PlaybookConfig
from torchrl_playbook.objectives.playbook import PlaybookLossConfig
from torchrl_playbook.objectives.psi import PsiConfig
from torchrl_playbook.planning.beam import BeamConfig
from torchrl_playbook.planning.delta import DeltaConfig
from torchrl_playbook.planning.mcts import MCTSConfig
from torchrl_playbook.planning.trajectory import TTPlanConfig

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FILES = ("datasets/PushCube-v1.h5", "datasets/LiftPegUpright-v1.h5")

MAX_EVAL_SEED = (2**32 - EPISODE_SEED_BASE) // EPISODE_SEED_STRIDE - 1  # ManiSkill seeds are uint32
_Flat = tyro.conf.arg(name="")  # embed a model's config without a prefix of its own


@dataclass
class DataConfig:
    """Demonstrations."""

    files: tuple[str, ...] = DEFAULT_FILES
    """ManiSkill trajectory files (.h5 with a .json beside), one task each"""
    obs_pad_to: Optional[int] = None
    """zero-pad states to this size (default: the largest state of the files)"""
    max_episodes_per_file: Optional[int] = None
    """read at most this many episodes per file"""
    ignore_control_mode: bool = False
    """train on files whose JSON names another control mode than pd_ee_delta_pose (the run still acts in it)"""

    @classmethod
    def from_dict(cls, d: dict) -> "DataConfig":
        """The config a run recorded (``config["data"]``), from any version of it."""
        known = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        return cls(**dict(d, files=tuple(d["files"])))

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if not self.files:
            raise FieldError(self, "files", "must name at least one demonstration file")
        positive(self, "obs_pad_to", "max_episodes_per_file", optional=True)


@dataclass
class PlaybookTrainConfig:
    """The playbook (sec 3): its model, its loss and their optimization."""

    model: Annotated[PlaybookConfig, _Flat] = field(default_factory=PlaybookConfig)
    loss: Annotated[PlaybookLossConfig, _Flat] = field(default_factory=PlaybookLossConfig)
    steps: int = 10_000
    """optimization steps"""
    batch_size: int = 128
    """windows per batch"""
    lr: float = 3e-4
    """Adam learning rate"""
    reseed_every: int = 1000
    """steps between dead-play re-seeding (0: never)"""
    reseed_until: float = 1.0
    """fraction of the steps after which dead plays are no longer re-seeded, so the last ones settle (1.0: to the
    end, as in the measured tables)"""

    @property
    def horizon(self) -> int:
        return self.model.horizon

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "steps", "batch_size")
        check_range(self, "lr", 0, lo_open=True)
        check_range(self, "reseed_every", 0, integer=True)
        check_range(self, "reseed_until", 0, 1)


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

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "steps", "batch_size", "hidden")
        positive(self, "window_stride", optional=True)
        check_range(self, "lr", 0, lo_open=True)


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

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "episodes", "video_size")
        positive(self, "max_episode_steps", optional=True)
        check_range(self, "seed", 0, MAX_EVAL_SEED, integer=True)


@dataclass
class LoggerConfig:
    """TorchRL logger."""

    backend: Literal["csv", "wandb", "tensorboard"] = "csv"
    """logger type"""
    wandb_mode: Literal["offline", "online"] = "offline"
    """wandb mode (offline needs no account)"""
    project: str = "torchrl_playbook"
    """wandb project"""

    def __post_init__(self):
        run_checks(self)


@dataclass
class RunConfig:
    """Where a run lives, how it is shown, and its threads (which do change results: the config guard compares
    them)."""

    run_dir: Optional[str] = None
    """run folder (default runs/{name}__{seed}__{time}); an existing one is resumed"""
    force: bool = False
    """resume a run folder even though its config.json differs: what the changes make stale (the stages from the
    first one a changed flag affects) is removed and recomputed, and the new config is recorded"""
    threads: Optional[int] = None
    """torch CPU threads (default: torch's choice); set one per process when jobs share the cores"""
    progress: bool = True
    """progress bars on a terminal (periodic log lines otherwise)"""
    compile: bool = False
    """torch.compile the playbook loss's NLL term (eager if compiling fails); the same loss within float
    tolerance, a 14% faster step at one thread after about 34 s of compiling (results/README.md#loss-speed)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "threads", optional=True)


MAIN_JOB_STEPS = 16_000
"""The main job's playbook steps (and Table 18's, every method): what keeps ``recipes/maniskill_bc.py`` within
15 minutes on 2 CPU cores with a margin (the wide model: 876 s, 18,000 took 910 s; the narrow: 817 s). The
learning curve still rises at 30,000 steps
(results/README.md#learning-curve-of-the-main-job), so the time, not a plateau, sets it."""


MAIN_JOB_PRIMITIVE_HIDDEN, MAIN_JOB_IB_NEGATIVES = 32, 8
"""The main job's (and Table 18's) narrow model: primitives half as wide and 8 IB negatives, a step near 1.5x a
same-width BC's instead of 2.4x. Chosen on validation episodes by a rule fixed beforehand
(results/README.md#both-models-at-one-commit-and-on-validation-episodes); ``--preset wide`` gives the sizes every
table before it was trained at (``PlaybookConfig``'s and ``PlaybookLossConfig``'s own defaults)."""


def main_job_playbook() -> PlaybookTrainConfig:
    return PlaybookTrainConfig(model=PlaybookConfig(primitive_hidden=MAIN_JOB_PRIMITIVE_HIDDEN),
                               loss=PlaybookLossConfig(ib_negatives=MAIN_JOB_IB_NEGATIVES), steps=MAIN_JOB_STEPS)


@dataclass
class PlaybookBCConfig:
    """Train a playbook on demonstrations, convert them, train play BC, evaluate in ManiSkill."""

    data: DataConfig = field(default_factory=DataConfig)
    playbook: PlaybookTrainConfig = field(default_factory=main_job_playbook)
    play_bc: PlayBCTrainConfig = field(default_factory=PlayBCTrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    run: Annotated[RunConfig, _Flat] = field(default_factory=RunConfig)
    seed: int = 0
    """training seed"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        check_window_stride(self)


def check_window_stride(cfg) -> None:
    """``cfg.play_bc.window_stride`` fits ``cfg.playbook``'s window; checked before hours of training, not at the
    conversion after them."""
    stride, H = cfg.play_bc.window_stride, cfg.playbook.horizon
    if stride is not None and not 1 <= stride <= H:
        raise FieldError(cfg, "play_bc.window_stride", f"must be in 1..--playbook.horizon={H}, got {stride}")


@dataclass
class PsiTrainConfig:
    """Psi, the goal-conditioned distance over plays (sec. 5.1, Table 11), on goal-relabelled state-play data."""

    model: Annotated[PsiConfig, _Flat] = field(default_factory=PsiConfig)
    steps: int = 20_000
    """optimization steps (the paper: 1e6)"""
    batch_size: int = 128
    """windows per batch"""
    lr: float = 3e-4
    """Adam learning rate"""
    goal_p: float = 0.1
    """geometric success probability of the goal distance, per window"""
    other_episode: float = 0.1
    """share of goals from another episode (reward 0)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "steps", "batch_size")
        check_range(self, "lr", 0, lo_open=True)
        check_range(self, "goal_p", 0, 1, lo_open=True)
        check_range(self, "other_episode", 0, 1)


@dataclass
class GCBCTrainConfig:
    """Playbook+GCBC (App. I): a play selector conditioned on the goal, trained on hindsight goals."""

    steps: int = 5000
    """optimization steps"""
    batch_size: int = 256
    """windows per batch"""
    lr: float = 3e-4
    """Adam learning rate"""
    hidden: int = 256
    """width"""
    goal_p: float = 0.1
    """geometric success probability of the goal distance, per window"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "steps", "batch_size", "hidden")
        check_range(self, "lr", 0, lo_open=True)
        check_range(self, "goal_p", 0, 1, lo_open=True)


@dataclass
class ScenarioConfig:
    """The sub-task chain scenarios of ``PlayTable-v1`` (``torchrl_playbook.planning.scenarios``)."""

    chains: tuple[int, ...] = (2, 3)
    """chain lengths k (hidden sub-tasks per goal), each in 1..4"""
    scenarios: int = 100
    """scenarios per chain length"""
    budget_per_subtask: int = 80
    """steps an episode may take per goal sub-task (the scripted expert needs 11-35)"""
    cache_dir: Optional[str] = None
    """where the scenarios are kept (default: the run folder's scenarios/); they depend on nothing but k and n"""
    workers: int = 1
    """processes the scenarios of a selector's evaluation run in, each with its own env at ``--threads`` (default:
    torch's count; with several workers on few cores pass ``--threads 1``); the outcomes equal one process's at
    that thread count"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "scenarios", "budget_per_subtask", "workers")
        if not self.chains or any(not 1 <= k <= 4 for k in self.chains):
            raise FieldError(self, "chains", f"each chain length must be in 1..4, got {self.chains}")


@dataclass
class DeltaTrainConfig:
    """Delta, the trajectory transformer over state-play sequences (sec. 5.1, App. D)."""

    model: Annotated[DeltaConfig, _Flat] = field(default_factory=DeltaConfig)
    steps: int = 3000
    """optimization steps"""
    batch_size: int = 32
    """sequences per batch"""
    lr: float = 6e-4
    """AdamW learning rate"""
    pad_short: bool = False
    """Delta: also train on episodes shorter than a sequence, whole, with the state each ended in, right-padded and
    the padding masked out of the loss (by default only episodes of ``transitions`` windows or more are sampled)"""
    extra_files: tuple[str, ...] = ()
    """Delta: more play data for Delta alone, demonstration files of the same task converted by the trained
    playbook and trained on with ``--data.files``' (the playbook, Psi and GCBC train on ``--data.files`` only)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "steps", "batch_size")
        check_range(self, "lr", 0, lo_open=True)
        self.extra_files = tuple(self.extra_files)


@dataclass
class TTTrainConfig(DeltaTrainConfig):
    """TT+IQL (the raw-action planning baseline): the trajectory transformer over (state, action) steps, trained
    on the demonstrations' windows as Delta is, and its beam search (:mod:`torchrl_playbook.planning.trajectory`)."""

    model: Annotated[DeltaConfig, _Flat] = field(default_factory=lambda: DeltaConfig(transitions=6))
    """the transformer (Delta's sizes); ``transitions`` counts steps per training sequence here"""
    plan: TTPlanConfig = field(default_factory=TTPlanConfig)

    def check(self) -> None:
        super().check()
        if self.pad_short:
            raise FieldError(self, "pad_short", "TT+IQL pads episode ends itself (demonstration windows): Delta only")
        if self.extra_files:
            raise FieldError(self, "extra_files", "TT+IQL trains on --data.files' demonstrations: Delta only")
        if self.model.tokens != "state":
            raise FieldError(self, "tokens", "TT+IQL tokenizes states and actions themselves: must be 'state'")
        if self.plan.horizon + 1 > self.model.transitions:
            raise FieldError(self, "plan.horizon", f"{self.plan.horizon} steps ahead need model.transitions >= "
                             f"{self.plan.horizon + 1}, got {self.model.transitions}")


ANCHORED_EXTENSION = dict(anchor_old=1.0, mean_distance=True, kept_on_old_plays=True)
"""The three :class:`ExtensionConfig` options that keep old tasks' windows on their own plays through every step
(docs/continual.md), the extension recipes' ``--preset anchored``. The default stays the paper's extension (its
distillation phase optional, :class:`ExtensionConfig`), which every measured table ran."""


@dataclass
class ExtensionConfig:
    """One continual play learning step (sec. 4.1). Table 13 of the paper adds 4 plays and 2 primitives per step to a
    playbook of N 64, M 32, trains 2e5 steps per step and distills 1e5; here the base playbook is N 32, M 16, a step
    adds 8 plays and 4 primitives, trains 5,000 steps and distills only with ``distill_steps`` (CPU budget)."""

    new_plays: int = 8
    """plays added per step"""
    new_primitives: int = 4
    """primitives added per step"""
    steps: int = 5000
    """optimization steps per step"""
    batch_size: int = 128
    """windows per batch (new data and kept old data together)"""
    lr: float = 3e-4
    """Adam learning rate"""
    keep_old: float = 0.01
    """share of every earlier task's episodes kept for later steps"""
    distill_steps: int = 0
    """compression after each step: steps distilling the summed embedding into one (0: no compression)"""
    own_statistics: bool = True
    """the additions (and the new task's play BC) standardize states with the statistics of the data they train on,
    not with the first task's"""
    base_input_clip: Optional[float] = None
    """bound the standardized inputs of the networks frozen at each step to +-this (a new task's states can lie
    thousands of std out under the statistics they were trained with); None: unbounded"""
    isolate: bool = False
    """the new plays weigh the earlier primitives exactly 0: their composites use the step's new primitives only
    (for a new task whose states the frozen primitives never saw; needs new_primitives >= 1)"""
    frozen_latent: Literal["mean", "sample"] = "mean"
    """z^a of the frozen action encoder while a step trains: its mean (frozen networks run deterministically), or
    a sample as in the base training (it then only adds noise to the frozen part of w)"""
    reseed_every: int = 0
    """steps between re-seeding the step's dead new plays onto its data, as the base playbook's training does
    (0: never; measured harmful here: each re-seeding moves windows onto untrained plays, results/README.md)"""
    anchor_old: float = 0.0
    """weight of a term keeping the kept old windows' raw play vector w where the playbook before the step put it
    (and 0 on the step's new primitives, where every older play is 0), so old tasks' windows stay on their plays
    (0: off)"""
    kept_on_old_plays: bool = False
    """quantize the kept old windows among the plays that existed before the step only, so they neither choose nor
    train (nor, at the start, place) the step's new plays"""
    mean_distance: bool = False
    """once some plays are isolated, the nearest play by the squared distance per primitive it weighs rather than
    its sum (a sum over an isolated play's few primitives makes it nearest to most windows of every task)"""
    anchor_explained: Optional[float] = None
    """treat the step's own windows that the playbook before the step already explains as kept old rows (the
    anchor term, and with ``kept_on_old_plays`` quantization among the old plays): those whose action NLL under
    their nearest old play is at most this quantile of the kept old windows' NLL, e.g. 0.5 (the median); for a
    step whose data repeats earlier sub-tasks (the play table's). None: the kept rows only"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "new_plays", "steps", "batch_size")
        check_range(self, "new_primitives", 0, integer=True)
        check_range(self, "distill_steps", 0, integer=True)
        check_range(self, "reseed_every", 0, integer=True)
        check_range(self, "anchor_old", 0)
        check_range(self, "lr", 0, lo_open=True)
        check_range(self, "keep_old", 0, 1, lo_open=True)
        if self.base_input_clip is not None:
            check_range(self, "base_input_clip", 0, lo_open=True)
        if self.anchor_explained is not None:
            check_range(self, "anchor_explained", 0, 1)
            if not self.anchor_old and not self.kept_on_old_plays:
                raise FieldError(self, "anchor_explained", "gives the step's explained windows the kept rows' "
                                 "treatment: needs anchor_old > 0 or kept_on_old_plays")
        if self.isolate and not self.new_primitives:
            raise FieldError(self, "isolate", "isolated plays compose only the step's new primitives: needs "
                             "new_primitives >= 1, got 0")


PLAY_TABLE_FILES = ("datasets/PlayTable-v1.h5",)
SELECTORS = ("psi_greedy", "psi_policy", "psi_bcq", "gcbc", "gcbc_sample", "beam", "mcts")


@dataclass
class PlanConfig:
    """Train a playbook on play data, convert it, train goal-conditioned selectors, evaluate sub-task chains."""

    data: DataConfig = field(default_factory=lambda: DataConfig(files=PLAY_TABLE_FILES))
    playbook: PlaybookTrainConfig = field(default_factory=PlaybookTrainConfig)
    psi: PsiTrainConfig = field(default_factory=PsiTrainConfig)
    gcbc: GCBCTrainConfig = field(default_factory=GCBCTrainConfig)
    delta: DeltaTrainConfig = field(default_factory=DeltaTrainConfig)
    beam: BeamConfig = field(default_factory=BeamConfig)
    mcts: MCTSConfig = field(default_factory=MCTSConfig)
    scenarios: ScenarioConfig = field(default_factory=ScenarioConfig)
    selectors: tuple[Literal[SELECTORS], ...] = ("psi_greedy", "gcbc")  # type: ignore[valid-type]
    """play selectors to evaluate: psi_greedy (argmax of Psi's Q), psi_policy (Psi's IQL actor over plays), psi_bcq
    (argmax Q among the plays Psi's actor supports), gcbc (goal-conditioned play BC), gcbc_sample (the same, its
    play drawn from its probabilities), beam (beam search with Delta and Psi), mcts (MCTS with the one planning
    set {Delta, Psi})"""
    bcq_threshold: float = 0.3
    """psi_bcq: a play is supported where its probability under Psi's actor is at least this times the most
    probable play's (discrete BCQ's value)"""
    replan_every: Optional[int] = None
    """steps a chosen play is held before the selector chooses again (default: the playbook's window H)"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    run: Annotated[RunConfig, _Flat] = field(default_factory=RunConfig)
    seed: int = 0
    """training seed"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        if not self.selectors:
            raise FieldError(self, "selectors", "must name at least one selector")
        positive(self, "replan_every", optional=True)
        check_range(self, "bcq_threshold", 0, 1)


PLAN_PRESETS = {
    "default": dict(),
    # the paper's Delta (Tables 7 and 10) and beam search (App. D.1: 64 beams, 8 plays ahead)
    "paper": dict(delta=dict(model=dict(layers=4, heads=4, embed=128, transitions=11)), beam=dict(width=64, horizon=8)),
    "smoke": dict(playbook=dict(steps=60, batch_size=32, reseed_every=20), psi=dict(steps=50, batch_size=32),
                  gcbc=dict(steps=50, batch_size=32), delta=dict(steps=20, batch_size=4),
                  beam=dict(width=4, horizon=2), mcts=dict(iterations=3, depth=2), scenarios=dict(chains=(1,), scenarios=2, budget_per_subtask=10),
                  data=dict(max_episodes_per_file=30)),
}


PLAYBOOK_BC_PRESETS = {
    "default": dict(),
    # Table 18's settings (Tables 9/18 of the paper): H 10, batch 128, lr 3e-4, 3e5 steps, N 32 / M 16.
    "paper": dict(playbook=dict(steps=300_000, batch_size=128, lr=3e-4,
                                model=dict(horizon=10, num_plays=32, num_primitives=16, state_latent_dim=64,
                                           action_latent_dim=32, primitive_hidden=PlaybookConfig().primitive_hidden),
                                loss=dict(ib_negatives=PlaybookLossConfig().ib_negatives)),
                  play_bc=dict(steps=50_000)),
    # the sizes of every table before the main job became narrow: primitives 64 wide, 32 IB negatives
    "wide": dict(playbook=dict(model=dict(primitive_hidden=PlaybookConfig().primitive_hidden),
                               loss=dict(ib_negatives=PlaybookLossConfig().ib_negatives))),
    # the default since it was chosen (kept so older commands still name it)
    "narrow": dict(playbook=dict(model=dict(primitive_hidden=MAIN_JOB_PRIMITIVE_HIDDEN),
                                 loss=dict(ib_negatives=MAIN_JOB_IB_NEGATIVES))),
    # a minute-long end-to-end run, for smoke tests
    "smoke": dict(playbook=dict(steps=60, batch_size=32, reseed_every=20), play_bc=dict(steps=50, batch_size=64),
                  eval=dict(episodes=2, max_episode_steps=12, video_size=64),
                  data=dict(max_episodes_per_file=40)),
}

C = TypeVar("C")


def replace(cfg: C, values: dict) -> C:
    """``dataclasses.replace`` that descends into nested configs: ``replace(cfg, {"playbook": {"steps": 5}})``."""
    changes = {}
    for name, value in values.items():
        current = getattr(cfg, name)
        changes[name] = replace(current, value) if isinstance(value, dict) and dataclasses.is_dataclass(current) \
            else value
    return dataclasses.replace(cfg, **changes)


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def cli(config_type: type[C], presets: Optional[dict] = None, argv: Optional[Sequence[str]] = None,
        description: Optional[str] = None, default: Optional[C] = None, prog: Optional[str] = None) -> C:
    """Read ``config_type`` from the command line: ``--preset NAME`` (when ``presets`` are given) picks the
    defaults, every other flag is tyro's and overrides them."""
    argv = list(sys.argv[1:] if argv is None else argv)
    with deferred():  # checked once whole, so that an error names the flag
        default = default if default is not None else config_type()
        if presets:
            pre = argparse.ArgumentParser(add_help=False)
            pre.add_argument("--preset", default="default", choices=sorted(presets))
            known, argv = pre.parse_known_args(argv)
            default = replace(default, presets[known.preset])
            if description:
                description += f"\n\n--preset {{{','.join(sorted(presets))}}} picks the defaults (default: 'default')."
        cfg = tyro.cli(config_type, default=default, args=argv, description=description, prog=prog)
    try:
        check_tree(cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return cfg


def resolve_files(files, root: Path = ROOT) -> list[Path]:
    """Relative paths are taken from the working directory, then from the repository root."""
    out = []
    for f in files:
        p = Path(f)
        out.append(p if p.is_absolute() or p.exists() else root / p)
    return out
