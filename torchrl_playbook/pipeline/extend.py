"""The stages of continual play learning (sec. 4, App. H) on ManiSkill tasks: one task added per step.

1. :func:`train_extension`: :meth:`Playbook.extend` (every existing parameter frozen; new plays, primitives and an
   embedding branch), then loss (3) on the new task's windows mixed with the windows of the kept share of every
   earlier task's data (``checkpoints/{name}.pt``). ``finetune=True`` is the forgetting reference: the same
   growth, every parameter trained;
2. :func:`distill_embedding`: compression, the summed embedding models distilled into the original model's
   projection (grown to the new M), so the embedding stays one model while plays and primitives grow;
3. :class:`PaddedSelector`: an earlier task's play BC (over the plays that existed then) acting with the grown
   playbook: the plays added since get no probability.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_playbook.config import DataConfig, ExtensionConfig, PlaybookConfig, PlaybookTrainConfig, replace
from torchrl_playbook.data import Demonstrations
from torchrl_playbook.data.buffer import observation_moments, windows
from torchrl_playbook.io import atomic_save, write_json
from torchrl_playbook.modules import Playbook
from torchrl_playbook.modules.policy import PLAY_LOGITS
from torchrl_playbook.objectives import PlaybookLoss
from torchrl_playbook.objectives.playbook import KeptRows
from torchrl_playbook.pipeline.playbook_bc import build_playbook, reseed_hook
from torchrl_playbook.pipeline.run import Run
from torchrl_playbook.training import OfflineTrainer


class MixedSampler:
    """Batches of H-step windows from several demonstration sets, each set's share of a batch proportional to its
    number of steps (the new task's data and the kept old shares, sampled as one dataset), and at least one row
    for every set after the first (a kept share below one row per batch would otherwise never be sampled); the first set keeps at least one
row too, taken from the largest kept sets when their minimums fill the batch.

    Each batch carries ``"kept"`` ([B] bool, read by :class:`KeptRows`): True on the rows of every set after the
    first, and on the first set's windows whose start is True in ``explained`` ([num_steps] of ``demos[0]``,
    :func:`explained_windows`) when given."""

    def __init__(self, demos: list[Demonstrations], horizon: int, batch_size: int,
                 explained: torch.Tensor | None = None):
        if batch_size < len(demos):
            raise ValueError(f"batch_size {batch_size} cannot hold a row of each of the {len(demos)} sets")
        steps = torch.tensor([float(d.num_steps) for d in demos])
        counts = torch.floor(steps / steps.sum() * batch_size).long()
        counts[1:] = counts[1:].clamp_min(1)
        counts[0] = batch_size - int(counts[1:].sum())
        while counts[0] < 1:  # the kept sets' minimum rows took the new set's: it gives them back, largest first
            largest = 1 + int(counts[1:].argmax())
            counts[largest] -= 1
            counts[0] += 1
        self.parts = [(d.window_buffer(horizon, int(c)), int(c)) for d, c in zip(demos, counts)]
        self.first_rows = int(counts[0])  # a batch's rows [:first_rows] come from demos[0]
        if explained is not None and explained.shape != (demos[0].num_steps,):
            raise ValueError(f"explained holds {tuple(explained.shape)} flags, not one per stored step of the first "
                             f"set ({demos[0].num_steps})")
        self.explained = explained

    def sample(self):
        batches = [rb.sample() for rb, _ in self.parts]
        for i, b in enumerate(batches):
            if i == 0:  # the new data's rows
                flag = torch.zeros(b.shape, dtype=torch.bool) if self.explained is None else self.explained[b["index"]]
            else:
                flag = torch.ones(b.shape, dtype=torch.bool)
            b.set("kept", flag)
        return torch.cat(batches)


def window_nlls(playbook: Playbook, demos: Demonstrations, chunk: int = 4096) -> torch.Tensor:
    """[num_steps] the action NLL of the H-step window starting at each stored step under its nearest play
    (:meth:`PlaybookLoss.window_nll`, the playbook in eval mode); inf where no whole window starts."""
    H, n = playbook.horizon, demos.num_steps
    data = demos.storage[:n]
    episode = data["episode"]
    starts = torch.arange(max(n - H + 1, 0))
    starts = starts[episode[starts + H - 1] == episode[starts]]
    loss = PlaybookLoss(playbook, c3=0.0, c4=0.0)
    out = torch.full((n,), float("inf"))
    was_training = playbook.training
    playbook.eval()
    try:
        for part in starts.split(chunk):
            steps = (part.unsqueeze(1) + torch.arange(H)).reshape(-1)
            out[part] = loss.window_nll(windows(data[steps], H))
    finally:
        playbook.train(was_training)
    return out


def explained_windows(playbook: Playbook, new: Demonstrations, kept: list[Demonstrations], quantile: float
                      ) -> tuple[torch.Tensor, dict]:
    """Which of ``new``'s windows the (not yet extended) ``playbook`` already explains: [num_steps] True where the
    window starting there has an action NLL under its nearest play at most the ``quantile`` of the ``kept``
    windows' NLL (the windows of old data it was trained on); and the figures (threshold, share flagged)."""
    if not kept:
        raise ValueError("anchor_explained compares the step's windows with the kept old windows: no kept data")
    old = torch.cat([window_nlls(playbook, d) for d in kept])
    nll = window_nlls(playbook, new)
    if not old.isfinite().any() or not nll.isfinite().any():
        raise ValueError(f"anchor_explained: no whole {playbook.horizon}-step window in the "
                         f"{'kept' if not old.isfinite().any() else 'new'} data")
    threshold = float(torch.quantile(old[old.isfinite()], quantile))
    flags = nll <= threshold
    return flags, dict(quantile=quantile, threshold=threshold, share=float(flags.sum() / nll.isfinite().sum()),
                       windows=int(nll.isfinite().sum()))


def _explained_flags(quantile: float, playbook: Playbook, new: Demonstrations, kept: list[Demonstrations],
                     folder: Path, name: str) -> torch.Tensor:
    """:func:`explained_windows`' flags, kept in ``{name}_explained.pt`` (figures in ``{name}_explained.json``) so a
    resumed step reads them instead of judging every window again; recomputed when the quantile or the data's
    size differ from the saved ones."""
    path = folder / f"{name}_explained.pt"
    if path.exists():
        saved = torch.load(path, weights_only=True)
        if saved["quantile"] == quantile and saved["flags"].shape == (new.num_steps,):
            return saved["flags"]
    flags, figures = explained_windows(playbook, new, kept, quantile)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(figures, folder / f"{name}_explained.json")  # first: saved flags always have their figures
    atomic_save(dict(quantile=quantile, flags=flags), path)
    print(f"{name}: {figures['share']:.2f} of the step's {figures['windows']} windows explained by the playbook "
          f"before it (NLL <= {figures['threshold']:.3f}, the kept windows' {quantile} quantile)")
    return flags


def kept_episodes(keep_old: float, num_episodes: int) -> int:
    """Episodes kept of an earlier step's ``num_episodes`` for later steps (``ExtensionConfig.keep_old``): at
    least one."""
    return max(1, math.ceil(keep_old * num_episodes))


def step_extension(cfg: ExtensionConfig, task: str, isolate_tasks) -> ExtensionConfig:
    """The extension settings of the step that adds ``task``: ``cfg``, isolated when ``task`` is one of
    ``isolate_tasks`` (``recipes/extend_playbook.py --isolate-tasks``)."""
    return dataclasses.replace(cfg, isolate=True) if task in isolate_tasks else cfg


def load_grown_playbook(run_dir: Path, step: int, demos: list[Demonstrations]) -> tuple[Playbook, list[int]]:
    """The playbook of a ``recipes/extend_playbook.py`` or ``recipes/extend_play_table.py`` run after ``step`` (0:
    the base playbook), rebuilt from the run's ``config.json`` and checkpoint (``checkpoints/step{step}_distilled.pt``
    where the run distilled, the playbook it went on with; else ``step{step}.pt``), in eval mode, and the number of
    plays after each step. ``demos``: every step's demonstrations, in the run's order."""
    run_dir = Path(run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    pb = build_playbook(PlaybookTrainConfig(model=PlaybookConfig(**cfg["playbook"]["model"])), demos[0])
    fields = {f.name for f in dataclasses.fields(ExtensionConfig)}
    ext, sizes = ExtensionConfig(**{k: v for k, v in cfg["extension"].items() if k in fields}), [pb.plays.num_plays]
    for k in range(1, step + 1):
        e = step_extension(ext, (cfg.get("tasks") or cfg["steps"])[k], cfg.get("isolate_tasks", []))
        # the checkpoint holds every buffer's values (the restandardization's included)
        pb.extend(e.new_plays, e.new_primitives, base_input_clip=e.base_input_clip, isolate=e.isolate)
        sizes.append(pb.plays.num_plays)
    ckpt = run_dir / "checkpoints"
    if step and (ckpt / f"step{step}_distilled.pt").exists():
        state = torch.load(ckpt / f"step{step}_distilled.pt", weights_only=True)["model"]
    else:
        state = torch.load(ckpt / (f"step{step}.pt" if step else "playbook.pt"), weights_only=True)["module"]
    pb.load_state_dict(state)
    return pb.eval(), sizes


def read_play_table_data(run_dir: Path, scratch: Path) -> tuple[dict, list[Path], list[Demonstrations]]:
    """A ``recipes/extend_play_table.py`` run folder for a benchmark: its recorded config, every step's play file and
    their demonstrations (buffers under ``scratch``, so nothing is written to the run). Raises SystemExit naming
    ``--run-dir`` when the folder holds no such run."""
    from torchrl_playbook.envs.play_table import step_file
    from torchrl_playbook.pipeline.playbook_bc import load_data

    run_dir = Path(run_dir)
    config = json.loads((run_dir / "config.json").read_text()) if (run_dir / "config.json").exists() else {}
    if not {"steps", "psi", "mcts"} <= set(config):
        raise SystemExit(f"--run-dir: {run_dir / 'config.json'} is not a recipes/extend_play_table.py run")
    H = replace(PlaybookTrainConfig(), config["playbook"]).horizon
    files = [step_file(config["data_dir"], s) for s in config["steps"]]
    scratch_run = Run(dir=Path(scratch))
    demos = [load_data(DataConfig(files=(str(f),), max_episodes_per_file=config["episodes"][i]), scratch_run, H,
                       buffer=f"demos_step{i}") for i, f in enumerate(files)]
    return config, files, demos


def read_play_table_run(run_dir: Path, scratch: Path) -> tuple[dict, list[Path], list[Demonstrations], list[dict]]:
    """:func:`read_play_table_data` and the run's cached 1-chain scenarios."""
    config, files, demos = read_play_table_data(run_dir, scratch)
    scen = config["scenarios"]
    cache = Path(scen["cache_dir"] or Path(run_dir) / "scenarios")  # where the recipe put them
    scenarios = torch.load(cache / f"k1_n{scen['scenarios']}.pt", weights_only=True)["scenarios"]
    return config, files, demos, scenarios


def load_planning_set(run_dir: Path, step: int, demos: list[Demonstrations]):
    """Step ``step``'s planning set of a ``recipes/extend_play_table.py`` run, read from its checkpoints
    (``psi_step{step}.pt``, ``delta_step{step}.pt``) and built on that step's grown playbook
    (:func:`load_grown_playbook`); nothing is trained. Returns ``(playbook, psi, delta)``, in eval mode."""
    from torchrl_playbook.config import DeltaConfig
    from torchrl_playbook.objectives.psi import PsiConfig
    from torchrl_playbook.pipeline.plan import build_delta, build_psi
    from torchrl_playbook.training.trainer import load_checkpoint

    cfg = json.loads((Path(run_dir) / "config.json").read_text())
    playbook, sizes = load_grown_playbook(run_dir, step, demos)
    psi = build_psi(PsiConfig(**cfg["psi"]["model"]), sizes[-1], playbook)
    delta = build_delta(DeltaConfig(**cfg["delta"]["model"]), sizes[-1], playbook)
    for name, module in (("psi", psi), ("delta", delta)):
        path = Path(run_dir) / "checkpoints" / f"{name}_step{step}.pt"
        state = load_checkpoint(path) if path.exists() else {}
        if state.get("step", 0) < cfg[name]["steps"]:
            raise FileNotFoundError(f"{path}: step {step}'s {name} is not trained to its {cfg[name]['steps']} steps; "
                                    f"run the recipe on {run_dir} first")
        module.load_state_dict(state["module"])
    return playbook, psi.eval(), delta.eval()


def train_extension(cfg: ExtensionConfig, playbook: Playbook, new: Demonstrations, kept: list[Demonstrations],
                    run: Run, name: str, loss_cfg, finetune: bool = False) -> Playbook:
    """Grow ``playbook`` (in place) by ``cfg.new_plays`` / ``cfg.new_primitives`` and train the growth on ``new``
    plus the ``kept`` old data (with ``cfg.own_statistics``, the growth standardizes states with the pooled
    statistics of that data). Resumes from ``checkpoints/{name}.pt``; returned in eval mode."""
    path = run.dir / "checkpoints" / f"{name}.pt"
    explained = None
    if cfg.anchor_explained is not None:  # judged by the playbook before the step, so before extend
        explained = _explained_flags(cfg.anchor_explained, playbook, new, kept, run.dir / "checkpoints", name)
    stats = observation_moments([new, *kept]) if cfg.own_statistics else None
    before = PlayVectorOf(playbook) if cfg.anchor_old and kept else None
    old_plays = playbook.plays.num_plays
    params = playbook.extend(cfg.new_plays, cfg.new_primitives, freeze=not finetune, obs_stats=stats,
                             base_input_clip=cfg.base_input_clip, isolate=cfg.isolate)
    if cfg.mean_distance:
        playbook.plays.mean_distance.fill_(True)
    if finetune:  # every parameter, also one an earlier step's distillation left frozen
        params = list(playbook.requires_grad_(True).parameters())
    sampler = MixedSampler([new, *kept], playbook.horizon, cfg.batch_size, explained)
    rows = None  # a batch's "kept" rows: the kept old windows (and the explained ones)
    if kept and (before is not None or cfg.kept_on_old_plays):
        rows = KeptRows(sampler.first_rows, before, cfg.anchor_old,
                        old_plays if cfg.kept_on_old_plays else None)
    # the frozen IB model and state VAE carry no gradient: their terms are left out (c3 = c4 = 0)
    loss = PlaybookLoss(playbook, loss_cfg, compile=run.compile, kept=rows,
                        **({} if finetune else dict(c3=0.0, c4=0.0)))
    playbook.train()  # a trained playbook comes in eval mode: plays would count no usage
    if not finetune:
        keep = playbook.embedding.action_encoder if cfg.frozen_latent == "sample" else None
        frozen_modules_to_eval(playbook, keep_training=keep)
    trainer = OfflineTrainer(name, playbook, loss, torch.optim.Adam(params, cfg.lr), sampler.sample, cfg.steps,
                             checkpoint=path, logger=run.logger, progress=run.progress,
                             hooks=(reseed_hook(loss, cfg.reseed_every, cfg.steps),),
                             checkpoint_every=max(1, min(1000, cfg.steps // 10)))
    trainer.run()
    return playbook.eval()


class PlayVectorOf(nn.Module):
    """A frozen copy of a playbook's state normalizer and embedding: raw observations and action windows to the raw
    play vector w it gives them (eval mode, no gradient), the reference of the anchor term (:class:`KeptRows`).

    A step starts every window at w = 0.5 on its new primitives, 0.25 per new primitive from every older play, and
    nothing in loss (3) brings an old window back once the VQ assignment has put it on a new play; anchoring the
    kept old windows to the playbook before the step is what the kept old data is for in FOSTER-style boosting:
    the summed model reproduces the old one on old data (and every older play is exactly 0 on the new primitives).
    """

    def __init__(self, playbook: Playbook):
        super().__init__()
        self.normalizer = copy.deepcopy(playbook.normalizer)
        self.embedding = copy.deepcopy(playbook.embedding)
        self.requires_grad_(False).eval()

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.embedding(self.normalizer(observation), action)[0]


def frozen_modules_to_eval(module: torch.nn.Module, keep_training: torch.nn.Module | None = None) -> list[str]:
    """Put every submodule whose parameters are all frozen in eval mode, as frozen layers usually run (a frozen
    encoder's sample only adds noise), except ``keep_training`` and what it holds; returns their names. A module
    holding a trainable parameter anywhere below it (the play set with its new block, the primitives with their
    new group) stays in training mode: the plays count their usage there."""
    skip = set() if keep_training is None else {id(m) for m in keep_training.modules()}
    named = []
    for name, m in module.named_modules():
        params = list(m.parameters())
        if id(m) in skip or not params or any(p.requires_grad for p in params):
            continue
        m.eval()
        named.append(name)
    return named


def summed_logits(playbook: Playbook, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The extended embedding's logits [..., M] (the original projection's, zero-padded, plus every branch's): the
    embedding's w is their sigmoid. The original encoder sees its bounded input (``base_input_clip``), the
    branches the state itself, as in the embedding's forward."""
    emb = playbook.embedding
    obs = playbook.normalizer(observation)
    z_loc, _ = emb.action_encoder(action.flatten(-2))
    logits = emb.projection(torch.cat([emb.state_encoder(emb.bounded(obs)), z_loc], -1))
    total = nn.functional.pad(logits, (0, emb.num_outputs - logits.shape[-1]))
    for b in emb.branches:
        out = b(obs, action)
        total = total + nn.functional.pad(out, (0, emb.num_outputs - out.shape[-1]))
    return total


def distill_embedding(playbook: Playbook, sample, steps: int, lr: float = 1e-3) -> dict:
    """Replace the extended embedding's branches by one projection over the original encoders' features, fitted
    to the summed logits (mean squared error) on ``sample()`` batches of windows; returns the fit's figures on a
    last batch: the logits' error and how often both pick the same play."""
    emb = playbook.embedding
    teacher = copy.deepcopy(playbook).eval()
    M = emb.num_outputs
    old = emb.projection
    # every layer trains: extend() froze the original projection, and a copy keeps requires_grad
    student = copy.deepcopy(old).requires_grad_(True)
    last_old = old[-1]
    last = nn.Linear(last_old.in_features, M)
    with torch.no_grad():  # start from the original projection on its dimensions, zero on the new ones
        last.weight.zero_(), last.bias.zero_()
        last.weight[: last_old.out_features] = last_old.weight
        last.bias[: last_old.out_features] = last_old.bias
    student[-1] = last
    opt = torch.optim.Adam(student.parameters(), lr)

    def features(batch):
        obs = emb.bounded(playbook.normalizer(batch["observation"]))  # what the student's encoder sees when acting
        z_loc, _ = emb.action_encoder(batch["action"].flatten(-2))
        return torch.cat([emb.state_encoder(obs), z_loc], -1).detach()

    for _ in range(steps):
        batch = sample()
        with torch.no_grad():
            target = summed_logits(teacher, batch["observation"], batch["action"])
        loss = nn.functional.mse_loss(student(features(batch)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    emb.projection = student.requires_grad_(False)
    emb.branches = nn.ModuleList()
    batch = sample()
    with torch.no_grad():
        t_w = torch.sigmoid(summed_logits(teacher, batch["observation"], batch["action"]))
        s_w = torch.sigmoid(summed_logits(playbook, batch["observation"], batch["action"]))
        _, t_play, _ = teacher.plays(t_w)
        _, s_play, _ = playbook.plays(s_w)
    return dict(mse=float(nn.functional.mse_loss(s_w.logit(1e-6), t_w.logit(1e-6))),
                same_play=float((t_play == s_play).float().mean()))


class PaddedSelector(TensorDictModuleBase):
    """An earlier step's play selector (``play_logits`` over its N plays) for a playbook grown to ``num_plays``:
    the plays added since get logit -inf."""

    def __init__(self, selector: TensorDictModuleBase, num_plays: int):
        super().__init__()
        self.selector, self.num_plays = selector, num_plays
        self.in_keys, self.out_keys = list(selector.in_keys), [PLAY_LOGITS]

    def forward(self, td):
        logits = self.selector(td.clone(False)).get(PLAY_LOGITS)
        pad = logits.new_full((*logits.shape[:-1], self.num_plays - logits.shape[-1]), float("-inf"))
        td.set(PLAY_LOGITS, torch.cat([logits, pad], -1))
        return td
