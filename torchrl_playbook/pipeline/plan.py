"""The stages of goal-conditioned play selection on ``PlayTable-v1`` (sec. 5.1, App. C, I), after
:func:`~torchrl_playbook.pipeline.train_playbook` and :func:`~torchrl_playbook.pipeline.convert`:

1. :func:`train_psi`: Psi, TorchRL's ``DiscreteIQLLoss`` over plays on goal-relabelled state-play windows
   (``checkpoints/psi.pt``);
2. :func:`train_gcbc`: Playbook+GCBC, play BC with the goal as an input, on hindsight goals
   (``checkpoints/gcbc.pt``);
3. :func:`selector_policy`: the playbook acting with one of them, a TorchRL policy reading ``observation`` and
   ``goal``, for :func:`torchrl_playbook.planning.evaluate_scenarios` or a collector;
4. :func:`train_gc_baseline` / :class:`BaselinePolicy`: the raw-action goal-conditioned baselines (GCBC,
   GC-IQL, GC-CQL from TorchRL's ``BCLoss``, ``IQLLoss``, ``CQLLoss``) on goal-relabelled transitions: the goal is
   concatenated to the state, the reward is 1 where the next state is the goal;
5. :func:`train_trajectory_model` / :func:`tt_iql_policy`: TT+IQL, a trajectory transformer over raw actions
   planned with beam search and scored by GC-IQL's value (:class:`GoalValue`); :class:`TTIQLPolicy`
   pickles it for evaluation workers.
"""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import RandomSampler

from torchrl_playbook.baselines import Baseline, BaselineConfig, action_spec, make_actor, make_baseline
from torchrl_playbook.checks import FieldError
from torchrl_playbook.config import (
    DataConfig, GCBCTrainConfig, PlaybookTrainConfig, PsiTrainConfig, TTTrainConfig, replace,
)
from torchrl_playbook.data import Demonstrations
from torchrl_playbook.data.goals import GoalRelabel, GoalReplayBuffer, goal_buffer
from torchrl_playbook.data.state_play import StatePlayData, padded_sequences
from torchrl_playbook.modules import Playbook
from torchrl_playbook.modules.policy import PlayBC, make_playbook_policy
from torchrl_playbook.objectives import PlayBCLoss, Psi
from torchrl_playbook.io import read_json
from torchrl_playbook.pipeline.playbook_bc import build_playbook, convert, load_data
from torchrl_playbook.pipeline.run import Run, remove_matching
from torchrl_playbook.planning.trajectory import TTPlanConfig
from torchrl_playbook.training import OfflineTrainer
from torchrl_playbook.training.trainer import load_checkpoint


def build_psi(model_cfg, num_plays: int, playbook: Playbook) -> Psi:
    """An untrained Psi over the first ``num_plays`` plays of ``playbook``, with its normalization."""
    weights = playbook.plays.weights_from_index(torch.arange(num_plays)).detach()
    return Psi(playbook.config.obs_dim, num_plays, model_cfg, normalizer=playbook.normalizer, play_weights=weights)


def build_delta(model_cfg, num_plays: int, playbook: Playbook):
    """An untrained Delta of the shapes :func:`train_delta` gives (its discretizer a placeholder), to load a
    checkpoint into."""
    from torchrl_playbook.planning.delta import Delta, LatentCodec

    codec = LatentCodec(playbook.normalizer, playbook.state_vae) if model_cfg.tokens == "latent" else None
    return Delta.fit(torch.zeros(2, playbook.config.obs_dim), num_plays, model_cfg, codec=codec)


def load_plan_folder(run_dir: str | Path, scratch: str | Path) -> tuple[dict, Playbook, StatePlayData]:
    """A ``recipes/maniskill_plan.py`` run folder, read only: its recorded config, its trained playbook (eval mode)
    and the state-play data that playbook converts from the folder's demonstrations, rebuilt under ``scratch``
    (buffers are rebuilt by every run, so this is the data the folder's Psi and GCBC trained on, and its Delta
    unless the folder was run with ``--delta.extra-files``)."""
    run_dir = Path(run_dir)
    ckpt = run_dir / "checkpoints" / "playbook.pt"
    for path in (run_dir / "config.json", ckpt):
        if not path.exists():
            raise FileNotFoundError(f"{path}: missing; {run_dir} is not a maniskill_plan run folder with a trained "
                                    "playbook")
    config = read_json(run_dir / "config.json")
    pb_cfg = replace(PlaybookTrainConfig(), config["playbook"])
    run = Run(dir=Path(scratch), progress=False)
    demos = load_data(DataConfig.from_dict(config["data"]), run, pb_cfg.horizon)
    playbook = build_playbook(pb_cfg, demos)
    playbook.load_state_dict(load_checkpoint(ckpt)["module"])
    playbook.eval()
    return config, playbook, convert(playbook, demos, run)


def train_psi(cfg: PsiTrainConfig, state_play: StatePlayData, playbook: Playbook, run: Run, name: str = "psi") -> Psi:
    """Stage 1: Psi on ``state_play`` with relabelled goals (``checkpoints/{name}.pt``); returned in eval mode."""
    psi = build_psi(cfg.model, state_play.num_plays, playbook)
    rb = goal_buffer(state_play, cfg.batch_size, p=cfg.goal_p, other_episode=cfg.other_episode)
    trainer = OfflineTrainer(name, psi, psi.loss_fn, torch.optim.Adam(psi.loss.parameters(), cfg.lr), rb.sample,
                             cfg.steps, checkpoint=run.dir / "checkpoints" / f"{name}.pt",
                             hooks=(lambda step, batch, td: psi.updater.step(),), logger=run.logger,
                             progress=run.progress, checkpoint_every=max(1, min(1000, cfg.steps // 10)))
    trainer.run()
    return psi.eval()


def train_gcbc(cfg: GCBCTrainConfig, state_play: StatePlayData, playbook: Playbook, run: Run) -> PlayBC:
    """Stage 2: a play selector of (state, goal), trained on the play each window used toward a goal drawn from
    the same episode's future (hindsight relabelling; no other-episode goals: they say nothing of the play)."""
    D = playbook.config.obs_dim
    bc = PlayBC(D, state_play.num_plays, goal_dim=D, hidden=cfg.hidden, normalizer=playbook.normalizer)
    rb = goal_buffer(state_play, cfg.batch_size, p=cfg.goal_p, other_episode=0.0)
    trainer = OfflineTrainer("gcbc", bc, PlayBCLoss(bc.td_module()), torch.optim.Adam(bc.net.parameters(), cfg.lr),
                             rb.sample, cfg.steps, checkpoint=run.dir / "checkpoints" / "gcbc.pt", logger=run.logger,
                             progress=run.progress)
    trainer.run()
    return bc.eval()


def selector_policy(playbook: Playbook, selector, spec, replan_every=None):
    """Stage 3: the playbook acting with a goal-conditioned ``selector``: a TensorDict module under the selector
    contract, or anything with ``td_module()`` giving one (:class:`~torchrl_playbook.planning.PsiGreedy`,
    :class:`~torchrl_playbook.planning.beam.BeamSearchPlanner`, a goal-conditioned :class:`PlayBC`); a selector
    with a ``context`` attribute gets that many earlier choices kept for it."""
    module = selector if isinstance(selector, TensorDictModuleBase) else selector.td_module()
    return make_playbook_policy(playbook, module, spec=spec, replan_every=replan_every,
                                context=getattr(selector, "context", 0))


class SelectorPolicy:
    """``make_policy(env)`` for :func:`~torchrl_playbook.planning.evaluate_scenarios`: :func:`selector_policy`
    with ``env``'s action spec. It pickles with its modules, so scenario evaluations can run in worker processes
    (``--scenarios.workers``)."""

    def __init__(self, playbook: Playbook, selector, replan_every=None):
        self.playbook, self.selector, self.replan_every = playbook, selector, replan_every

    def __call__(self, env):
        return selector_policy(self.playbook, self.selector, env.action_spec, self.replan_every)


# -- raw-action goal-conditioned baselines -------------------------------------------------------------------
class _GoalConcat:
    """Relabelled transitions -> the baselines' view: ``observation`` := [state, goal] (also under ``next``)."""

    def __init__(self, relabel: GoalRelabel):
        self.relabel = relabel

    def __call__(self, td: TensorDictBase, rows) -> TensorDictBase:
        td = self.relabel(td, rows)
        goal = td.get("goal")
        td.set("observation", torch.cat([td.get("observation"), goal], -1))
        td.set(("next", "observation"), torch.cat([td.get(("next", "observation")), goal], -1))
        return td


def _goal_view(demos: Demonstrations) -> Demonstrations:
    """``demos`` as the baselines see them: twice the state size, the normalization repeated for the goal."""
    return dataclasses.replace(demos, obs_dim=2 * demos.obs_dim, obs_loc=demos.obs_loc.repeat(2),
                               obs_scale=demos.obs_scale.repeat(2))


def check_goal_reward(cfg: BaselineConfig) -> None:
    """A goal-conditioned baseline learns from the relabelling's goal reward: ``reward="sparse"`` (the task's
    success as the reward) would overwrite it, so it is refused (:class:`FieldError` on ``reward``)."""
    if cfg.reward != "dense":
        raise FieldError(cfg, "reward", f"is {cfg.reward!r}: a goal-conditioned baseline's reward is the goal "
                         "relabelling's (1 at the goal), not the task's; leave it at its default")
    if cfg.success_ends is not None:
        raise FieldError(cfg, "success_ends", "does not apply: a goal-conditioned baseline's episodes end at its "
                         "goal (the relabelling's); leave it at its default")


def train_gc_baseline(method: str, cfg: BaselineConfig, demos: Demonstrations, run: Run, goal_p: float = 0.01,
                      other_episode: float = 0.1, match_params: int | None = None) -> Baseline:
    """Stage 4: ``method`` (``bc``, ``iql`` or ``cql``) on goal-relabelled transitions of ``demos`` (goal ``eta ~
    Geometric(goal_p)`` steps ahead; reward 1 and done at the goal); returned with its actor in eval mode."""
    check_goal_reward(cfg)
    view = _goal_view(demos)
    baseline = make_baseline(method, cfg, view, action_spec(demos.action_dim), match_params=match_params)
    relabel = _GoalConcat(GoalRelabel.over_steps(demos.storage, demos.num_steps, goal_p, other_episode))
    rb = GoalReplayBuffer(storage=demos.storage, sampler=RandomSampler(), batch_size=cfg.batch_size, relabel=relabel)
    optimizer = torch.optim.Adam(baseline.loss.parameters(), cfg.lr)
    trainer = OfflineTrainer(f"gc_{method}", baseline.loss, baseline.loss_fn(task_reward=False), optimizer, rb.sample,
                             cfg.steps,
                             checkpoint=run.dir / "checkpoints" / f"gc_{method}.pt", hooks=(baseline.hook(),),
                             logger=run.logger, progress=run.progress, checkpoint_every=max(1, cfg.steps // 10))
    trainer.run()
    baseline.actor.eval()
    return baseline


class GoalConditionedActor(TensorDictModuleBase):
    """An actor over [state, goal] as a policy of ``observation`` and ``goal`` (writes ``action``)."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor
        self.in_keys = ["observation", "goal"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        view = tensordict.select("observation", "goal").clone(False)
        view.set("observation", torch.cat([view.get("observation"), view.get("goal")], -1))
        tensordict.set("action", self.actor(view).get("action"))
        return tensordict


class BaselinePolicy:
    """``make_policy(env)`` of a trained :func:`train_gc_baseline` baseline: its actor rebuilt with ``env``'s
    action spec. It holds what rebuilding needs (the actor's weights, sizes, normalization), not TorchRL's loss,
    which does not pickle, so scenario evaluations can run in worker processes."""

    def __init__(self, baseline: Baseline, demos: Demonstrations):
        view = _goal_view(demos)
        self.sizes = (view.obs_dim, demos.action_dim, baseline.hidden, baseline.cfg.depth)
        self.obs_loc, self.obs_scale, self.tanh = view.obs_loc, view.obs_scale, baseline.tanh
        self.obs_clip = baseline.obs_clip
        self.state = {k: v.detach().clone() for k, v in baseline.actor.state_dict().items()}

    def __call__(self, env) -> GoalConditionedActor:
        actor = make_actor(*self.sizes, env.action_spec, self.obs_loc, self.obs_scale, tanh=self.tanh,
                           obs_clip=self.obs_clip)
        actor.load_state_dict(self.state)
        return GoalConditionedActor(actor.eval())


# what each stage of recipes/maniskill_plan.py leaves in its run folder, and what a changed field makes stale
PLAN_OUTPUTS = dict(playbook=("checkpoints/playbook.pt",), psi=("checkpoints/psi.pt",), gcbc=("checkpoints/gcbc.pt",),
                    delta=("checkpoints/delta.pt",))

SELECTOR_INPUTS = dict(psi_greedy={"psi"}, psi_policy={"psi"}, psi_bcq={"psi", "bcq_threshold"}, gcbc={"gcbc"},
                       gcbc_sample={"gcbc"}, beam={"psi", "delta", "beam"}, mcts={"psi", "delta", "mcts"})
"""the config heads each selector's evaluation (``eval/{selector}_k*.json``) depends on, besides the playbook"""

KEEPS_EVALUATIONS = ("scenarios.chains", "scenarios.cache_dir", "scenarios.scenarios")
"""config fields whose change alone stales no evaluation (each is kept per chain length, and an evaluation of the
first n scenarios is extended or cut to another number: :func:`~torchrl_playbook.planning.evaluate_scenarios`)"""


def remove_stale_plan_outputs(run_dir, changed: list[str], old: dict, new: dict) -> list:
    """What ``--force`` does to a planning run folder: a changed playbook, data or seed field makes everything
    stale; a Psi, GCBC or Delta field that checkpoint and the evaluations of the selectors that read it
    (:data:`SELECTOR_INPUTS`; beam search and MCTS read GCBC too where they are guided by it); a selector's own
    settings (``beam.*``, ``mcts.*``, ``bcq_threshold``) its evaluations only; any other field (the scenarios'
    budget, ``replan_every``) every evaluation. The chain lengths, the scenarios' folder and their number alone
    stale nothing: an evaluation is kept per chain length, and extended or cut to the number asked for. ``old``, ``new``: the recorded and the new config, flattened."""
    changed = [f for f in changed if f not in KEEPS_EVALUATIONS]
    if not changed:
        return []
    inputs = {name: set(heads) for name, heads in SELECTOR_INPUTS.items()}
    for name, field in (("beam", "beam.proposal"), ("mcts", "mcts.prior")):
        if "policy" in (old.get(field), new.get(field)):
            inputs[name].add("gcbc")
    stages, selectors = set(), set()
    for f in changed:
        head = f.split(".")[0]
        if head in ("playbook", "data", "seed", "run"):
            return remove_matching(run_dir, [p for paths in PLAN_OUTPUTS.values() for p in paths] + ["eval"])
        if head in ("psi", "gcbc", "delta"):
            stages.add(head)
        if head in ("psi", "gcbc", "delta", "beam", "mcts", "bcq_threshold"):
            selectors |= {name for name, heads in inputs.items() if head in heads}
        else:
            selectors |= set(inputs)
    patterns = [p for stage in stages for p in PLAN_OUTPUTS[stage]]
    patterns += [f"eval/{name}_k*.json*" for name in sorted(selectors)]
    return remove_matching(run_dir, patterns)


def train_delta(cfg, state_play: StatePlayData, run: Run, playbook: Playbook | None = None, name: str = "delta"):
    """Delta on ``state_play``'s sequences of ``cfg.model.transitions`` consecutive windows (with ``cfg.pad_short``,
    shorter episodes too: :func:`~torchrl_playbook.data.state_play.padded_sequences`; ``checkpoints/{name}.pt``);
    the discretizer is fitted on every stored window state, with ``pad_short`` the episodes' ending states too (on
    their state-VAE latents with ``cfg.model.tokens = "latent"``, which needs ``playbook``). Returned in eval mode."""
    from torchrl_playbook.planning.delta import Delta, LatentCodec

    L = cfg.model.transitions
    stored = state_play.storage[: state_play.num_windows]
    states = stored["observation"]
    if cfg.pad_short:  # the episodes' ending states are targets too: bin them with the rest
        states = torch.cat([states, stored["next", "observation"][stored["next", "done"].reshape(-1)]])
    codec = None
    if cfg.model.tokens == "latent":
        if playbook is None:
            raise ValueError("a Delta over state latents (delta.tokens = 'latent') needs the playbook's state VAE")
        codec = LatentCodec(playbook.normalizer, playbook.state_vae)
    delta = Delta.fit(states, state_play.num_plays, cfg.model, codec=codec)
    rb = state_play.sequence_buffer(L, cfg.batch_size, pad=cfg.pad_short)

    def loss_fn(batch):
        if cfg.pad_short:
            return TensorDict(loss_nll=delta.loss(*padded_sequences(batch)))
        batch = batch.reshape(-1, L)
        return TensorDict(loss_nll=delta.loss(batch["observation"], batch["play_index"]))

    return _train_transformer(name, delta, loss_fn, rb.sample, cfg, run)


def _train_transformer(name: str, model, loss_fn, sample, cfg, run: Run):
    """Delta's and TT+IQL's training loop (AdamW on the GPT, ``checkpoints/{name}.pt``); the model in eval mode."""
    trainer = OfflineTrainer(name, model, loss_fn, torch.optim.AdamW(model.gpt.parameters(), cfg.lr, weight_decay=0.1),
                             sample, cfg.steps, checkpoint=run.dir / "checkpoints" / f"{name}.pt", logger=run.logger,
                             progress=run.progress, checkpoint_every=max(1, min(500, cfg.steps // 10)))
    trainer.run()
    return model.eval()


class GoalValue(torch.nn.Module):
    """V(s, g) of a trained GC-IQL baseline as ``value(states [B, D], goals [B, D]) -> [B]``: a copy of the value
    network holding the parameters the loss trained (``value_network_params``, which the loss reads; put into the
    network before copying, so the copy holds them whether or not a TorchRL version shares them with the network).
    A plain module, it pickles (evaluation workers), where the loss does not."""

    def __init__(self, baseline: Baseline):
        super().__init__()
        loss = baseline.loss
        if not hasattr(loss, "value_network_params"):
            raise ValueError(f"{type(loss).__name__} has no value network: TT+IQL needs the iql baseline")
        with loss.value_network_params.to_module(loss.value_network):
            self.net = copy.deepcopy(loss.value_network)
        self.net.requires_grad_(False).eval()

    @torch.no_grad()
    def forward(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        td = TensorDict(observation=torch.cat([states, goals], -1), batch_size=states.shape[:1])
        return self.net(td).get("state_value").squeeze(-1)


def train_trajectory_model(cfg: TTTrainConfig, demos: Demonstrations, run: Run):
    """TT+IQL's transformer on ``demos``' windows of ``cfg.model.transitions`` steps (``checkpoints/tt.pt``); the
    discretizers are fitted on every stored state and action. Returned in eval mode."""
    from torchrl_playbook.planning.trajectory import TrajectoryModel

    L = cfg.model.transitions
    stored = demos.storage[: demos.num_steps]
    model = TrajectoryModel.fit(stored["observation"], stored["action"], cfg.model)
    rb = demos.window_buffer(L, cfg.batch_size)

    def loss_fn(batch):
        return TensorDict(loss_nll=model.loss(batch["window", "observation"], batch["action"]))

    return _train_transformer("tt", model, loss_fn, rb.sample, cfg, run)


def tt_iql_policy(model, baseline: Baseline | GoalValue, cfg: TTPlanConfig):
    """The TT+IQL policy (``observation``, ``goal`` -> ``action``), with ``make_tensordict_primer()``."""
    from torchrl_playbook.planning.trajectory import TTBeamPlanner, TTPolicy

    value = baseline if isinstance(baseline, GoalValue) else GoalValue(baseline)
    return TTPolicy(TTBeamPlanner(model, value, cfg))


class TTIQLPolicy:
    """``make_policy(env)`` of TT+IQL (:func:`tt_iql_policy`) that pickles: the transformer, GC-IQL's value as a
    :class:`GoalValue` and the planning settings, so scenario evaluations can run in worker processes."""

    def __init__(self, model, baseline: Baseline | GoalValue, cfg: TTPlanConfig):
        self.model, self.cfg = model, cfg
        self.value = baseline if isinstance(baseline, GoalValue) else GoalValue(baseline)

    def __call__(self, env):
        return tt_iql_policy(self.model, self.value, self.cfg)
