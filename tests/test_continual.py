"""Continual play learning stages on real (small) ManiSkill demonstrations: training an extension leaves every
frozen tensor and every old play's action distribution as it was; fine-tuning does not; old selectors ignore new
plays; distillation folds the branches into one projection."""
import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from torchrl_playbook.config import DataConfig, ExtensionConfig, PlaybookTrainConfig
from torchrl_playbook.modules.policy import PLAY_LOGITS
from torchrl_playbook.objectives import PlaybookLossConfig
from torchrl_playbook.pipeline import Run, load_data, train_playbook
from torchrl_playbook.pipeline.extend import (
    MixedSampler, PaddedSelector, distill_embedding, summed_logits, train_extension,
)

from conftest import ROOT


def _setup(tmp_path, push_demos):
    run = Run(dir=tmp_path, progress=False)
    cfg = PlaybookTrainConfig(steps=30, batch_size=16)
    cfg = PlaybookTrainConfig(model=type(cfg.model)(horizon=4, num_plays=6, num_primitives=4, hidden=32,
                                                    primitive_hidden=16, ib_hidden=16, action_latent_dim=4,
                                                    state_latent_dim=4), steps=30, batch_size=16, reseed_every=0)
    demos = load_data(DataConfig(files=(str(push_demos),)), run, 4)
    torch.manual_seed(0)
    return run, cfg, demos, train_playbook(cfg, demos, run)


def _composites(pb, plays, obs):
    S = obs.shape[0]
    index = torch.arange(plays)[:, None].expand(plays, S)
    td = TensorDict(observation=obs.expand(plays, S, obs.shape[-1]), play_weights=pb.plays.weights_from_index(index),
                    batch_size=[plays, S])
    with torch.no_grad():
        pb.composite_actor().get_dist(td)
    return td["loc"].clone(), td["scale"].clone()


@pytest.mark.parametrize("finetune, isolate", [(False, False), (True, False), (False, True)])
def test_training_an_extension_changes_no_frozen_tensor(tmp_path, push_demos, finetune, isolate):
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    obs = demos.storage[:20]["observation"]
    before = {n: p.detach().clone() for n, p in pb.named_parameters()}
    loc0, scale0 = _composites(pb, 6, obs)
    ext = ExtensionConfig(new_plays=2, new_primitives=1, steps=25, batch_size=16, reseed_every=5,  # re-seeding too
                          isolate=isolate)
    train_extension(ext, pb, demos, [demos], run, "step1", PlaybookLossConfig(), finetune=finetune)
    plays = pb.plays.plays.detach()
    if isolate:  # trained, the new plays still weigh the old primitives exactly 0
        assert torch.equal(plays[6:, :4], torch.zeros(2, 4)) and (plays[6:, 4:] > 0).all()
    else:
        assert (plays[6:, :4] > 0).all()
    after = dict(pb.named_parameters())
    changed = {n for n in before if not torch.equal(before[n], after[n].detach())}
    if finetune:
        assert changed  # the forgetting reference moves what was learned
        assert not torch.equal(_composites(pb, 6, obs)[0], loc0)
    else:
        assert not changed  # every tensor that existed is bit for bit what it was
        loc, scale = _composites(pb, 6, obs)
        assert torch.equal(loc, loc0) and torch.equal(scale, scale0)  # the old plays act as before
        new = [n for n in after if n not in before]
        assert new and pb.plays.num_plays == 8 and pb.primitives.num_primitives == 5


def test_isolation_needs_new_primitives():
    with pytest.raises(ValueError, match="isolate.*new_primitives >= 1"):
        ExtensionConfig(new_primitives=0, isolate=True)


@pytest.mark.parametrize("every, expected", [(5, [5, 10, 15, 20, 25]), (0, [])])
def test_an_extension_reseeds_its_dead_plays(tmp_path, push_demos, monkeypatch, every, expected):
    """``reseed_every`` re-seeds dead new plays on the base training's schedule (off by default: measured
    harmful for extension) and never moves a frozen play."""
    from torchrl_playbook.modules.plays import PlaySet

    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    steps, real = [], PlaySet.reseed_dead
    monkeypatch.setattr(PlaySet, "reseed_dead", lambda self, w, *a, **k: steps.append(len(steps)) or real(self, w))
    frozen = pb.plays.free.detach().clone()
    ext = ExtensionConfig(new_plays=3, new_primitives=1, steps=25, batch_size=16, reseed_every=every)
    train_extension(ext, pb, demos, [], run, "step1", PlaybookLossConfig())
    assert len(steps) == len(expected)
    assert torch.equal(pb.plays.free, frozen)  # re-seeding moves new plays only


def test_an_extension_trains_in_training_mode(tmp_path, push_demos):
    """The playbook arrives in eval mode from its training; the extension's steps must count play usage (what
    re-seeding reads), as the base training does."""
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    assert not pb.training
    usage = pb.plays.usage.clone()
    ext = ExtensionConfig(new_plays=3, new_primitives=1, steps=10, batch_size=16, reseed_every=0)
    train_extension(ext, pb, demos, [], run, "step1", PlaybookLossConfig())
    grown = torch.cat([usage * 6 / 9, usage.new_full((3,), 1 / 9)])
    assert not torch.allclose(pb.plays.usage, grown)  # counted over the 10 steps
    assert not pb.training  # returned in eval mode


@pytest.mark.parametrize("frozen_latent, finetune, sampled", [("mean", False, False), ("sample", False, True),
                                                               ("mean", True, True)])
def test_a_frozen_action_encoder_gives_its_mean_latent(tmp_path, push_demos, frozen_latent, finetune, sampled):
    """While an extension trains, the frozen action encoder runs in eval mode (z^a its mean) by default; with
    ``frozen_latent="sample"``, or when fine-tuning (nothing frozen), z^a is sampled as in the base training."""
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    seen = []
    pb.embedding.action_encoder.register_forward_hook(lambda m, i, o: seen.append(m.training))
    latents = []
    pb.embedding.register_forward_hook(lambda m, i, o: latents.append(torch.equal(o[1], o[2])))  # z^a == its loc
    ext = ExtensionConfig(new_plays=2, new_primitives=1, steps=4, batch_size=16, frozen_latent=frozen_latent)
    train_extension(ext, pb, demos, [], run, "step1", PlaybookLossConfig(), finetune=finetune)
    assert seen and set(seen) == {sampled}
    assert latents and set(latents) == {not sampled}


def test_only_wholly_frozen_modules_leave_training_mode(tmp_path, push_demos):
    """During an extension step the plays (their new block trains, and they count usage) and the primitives (a new
    group) stay in training mode; the frozen state VAE, IB model and original embedding parts run in eval mode."""
    from torchrl_playbook.pipeline.extend import frozen_modules_to_eval

    _, _, _, pb = _setup(tmp_path, push_demos)
    pb.extend(2, 1)
    pb.train()
    named = frozen_modules_to_eval(pb)
    assert {"state_vae", "latent_mapping", "embedding.action_encoder", "embedding.state_encoder",
            "embedding.projection", "primitives.hidden", "primitives.out"} <= set(named)
    assert pb.plays.training and pb.primitives.training and pb.embedding.training
    assert pb.embedding.branches[0].training and pb.primitives.extra[0].training
    assert not pb.state_vae.training and not pb.embedding.action_encoder.training
    pb.train()
    assert "embedding.action_encoder" not in frozen_modules_to_eval(pb, keep_training=pb.embedding.action_encoder)
    assert pb.embedding.action_encoder.training and pb.embedding.action_encoder.net.training


def test_mixed_batches_take_each_share_by_its_steps(tmp_path, push_demos):
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    small = load_data(DataConfig(files=(str(push_demos),), max_episodes_per_file=1), run, 4, buffer="small")
    sampler = MixedSampler([demos, small], 4, 60)
    batch = sampler.sample()
    expected_small = int(60 * small.num_steps / (demos.num_steps + small.num_steps))
    assert batch.batch_size == (60,) and sampler.parts[1][1] == expected_small
    assert demos.num_episodes > small.num_episodes == 1  # two stores side by side, neither overwriting the other
    assert demos.storage[: demos.num_steps]["episode"].max() == demos.num_episodes - 1
    # a kept set under one row per batch by its steps still gets one: it is sampled at every step
    sampler = MixedSampler([demos, small], 4, 4)
    assert int(4 * small.num_steps / (demos.num_steps + small.num_steps)) == 0
    assert [c for _, c in sampler.parts] == [3, 1] and sampler.first_rows == 3
    assert sampler.sample()[3:]["episode"].max() == 0  # the last row is the one-episode set's
    # a small new set beside a large kept one and two small ones: every set keeps a row, the new one too
    sampler = MixedSampler([small, demos, small, small], 4, 4)
    assert [c for _, c in sampler.parts] == [1, 1, 1, 1] and sampler.first_rows == 1
    assert sampler.sample()["kept"].tolist() == [False, True, True, True]


def test_an_old_selector_never_picks_a_new_play():
    from tensordict.nn import TensorDictModule

    sel = TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=[PLAY_LOGITS])
    padded = PaddedSelector(sel, 7)
    td = padded(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
    logits = td[PLAY_LOGITS]
    assert logits.shape == (5, 7) and torch.isinf(logits[:, 4:]).all()
    assert torch.equal(logits[:, :4], sel(TensorDict(observation=td["observation"], batch_size=[5]))[PLAY_LOGITS])
    assert (torch.distributions.Categorical(logits=logits).sample((50,)) < 4).all()


def test_distillation_folds_the_branches_into_one_projection(tmp_path, push_demos):
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    ext = ExtensionConfig(new_plays=2, new_primitives=1, steps=25, batch_size=16)
    train_extension(ext, pb, demos, [], run, "step1", PlaybookLossConfig())
    rb = demos.window_buffer(4, 64)
    batch = rb.sample()
    teacher = summed_logits(pb, batch["observation"], batch["action"]).detach()
    plays_before = {n: p.clone() for n, p in pb.named_parameters() if n.startswith(("plays", "primitives"))}
    projection_before = [p.clone() for p in pb.embedding.projection.parameters()]
    fit = distill_embedding(pb, rb.sample, steps=200, lr=3e-3)
    assert len(pb.embedding.branches) == 0 and pb.embedding.num_outputs == 5
    # the whole projection is fitted, not only its last layer (extend froze the original one)
    hidden_after = list(pb.embedding.projection.parameters())[:-2]
    assert hidden_after and all(not torch.equal(a, b) for a, b in zip(hidden_after, projection_before))
    student = summed_logits(pb, batch["observation"], batch["action"]).detach()
    assert torch.nn.functional.mse_loss(student, teacher) < 0.5 * teacher.var()
    assert 0 <= fit["same_play"] <= 1
    assert all(torch.equal(p, plays_before[n]) for n, p in pb.named_parameters() if n in plays_before)


def test_finetuning_after_a_distillation_trains_every_parameter(tmp_path, push_demos):
    """The fine-tuning reference trains every parameter at every step, the projection a distillation left frozen
    included (a resumed step, whose projection is loaded trainable, then trains the same parameter list)."""
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    ext = ExtensionConfig(new_plays=2, new_primitives=1, steps=3, batch_size=16)
    train_extension(ext, pb, demos, [], run, "step1", PlaybookLossConfig(), finetune=True)
    distill_embedding(pb, demos.window_buffer(4, 16).sample, steps=2)
    before = [p.clone() for p in pb.embedding.projection.parameters()]
    train_extension(ext, pb, demos, [], run, "step2", PlaybookLossConfig(), finetune=True)
    assert all(p.requires_grad for p in pb.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(pb.embedding.projection.parameters(), before))


@pytest.mark.slow
def test_extend_recipe_smoke_and_resume(tmp_path, capsys):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "recipes" / "extend_playbook.py"), "--preset", "smoke", "--run-dir",
           str(run_dir), "--no-progress", "--threads", "1", "--extension.distill-steps", "10",
           "--isolate-tasks", "LiftPegUpright-v1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "| step 1 (+LiftPegUpright-v1) |" in out.stdout and "| init | " in out.stdout
    usage = json.loads((run_dir / "continual_usage.json").read_text())
    assert usage["plays_per_step"] == [32, 34] and abs(sum(usage["usage"]["step1"]["PushCube-v1"]) - 1) < 1e-6
    support = torch.load(run_dir / "checkpoints" / "step1.pt", weights_only=False)["module"]["plays.support"]
    assert torch.equal(support[32:, :16], torch.zeros(2, 16)) and torch.equal(support[:32], torch.ones(32, 17))
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and again.stdout.splitlines()[-5:-1] == out.stdout.splitlines()[-5:-1]
    # killed after step 1's distillation, before its selector's first checkpoint: the resumed run trains the same
    # selector bit for bit (the distilled checkpoint carries the RNGs the distillation left)
    selector = run_dir / "checkpoints" / "play_bc_LiftPegUpright-v1.pt"
    first = torch.load(selector, weights_only=True)["module"]
    selector.unlink()
    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    second = torch.load(selector, weights_only=True)["module"]
    assert all(torch.equal(second[k], v) for k, v in first.items())
    # the run's grown playbook rebuilt from its folder (benchmarks/play_assignment.py): every window on some play
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import play_assignment

    play_assignment.main(play_assignment.AssignmentConfig(run_dir=str(run_dir), step=1, windows=40))
    # the grown playbook rebuilt from the folder is the one the run went on with (distilled, step 1 isolated)
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.pipeline.extend import load_grown_playbook

    demos = [load_demonstrations([ROOT / "datasets" / f"{t}.h5"], obs_pad_to=35, action_dim=7, min_length=5,
                                 drop_short=True, max_episodes_per_file=5, scratch_dir=tmp_path / t)
             for t in ("PushCube-v1", "LiftPegUpright-v1")]
    pb, sizes = load_grown_playbook(run_dir, 1, demos)
    saved = torch.load(run_dir / "checkpoints" / "step1_distilled.pt", weights_only=True)["model"]
    assert sizes == [32, 34] and not pb.training and pb.state_dict().keys() == saved.keys()
    assert all(torch.equal(v, saved[k]) for k, v in pb.state_dict().items())
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line.startswith("| PushCube-v1 |")
            or line.startswith("| LiftPegUpright-v1 |")]
    assert len(rows) == 2
    for row in rows:  # four distances, each splitting the windows between the base plays and step 1's
        for cell in row[1:5]:
            assert abs(sum(float(x) for x in cell.split(" / ")) - 1) < 0.01, row


def test_force_on_the_extension_recipe_removes_what_a_change_makes_stale(tmp_path, monkeypatch):
    """``recipes/extend_playbook.py --force`` resumes under a changed config after removing the outputs the change
    makes stale (it used to remove nothing, reusing a playbook trained under the old flags)."""
    import importlib.util

    from torchrl_playbook.pipeline import open_run

    spec = importlib.util.spec_from_file_location("extend_playbook", ROOT / "recipes" / "extend_playbook.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe
    spec.loader.exec_module(recipe)
    names = ["checkpoints/playbook.pt", "checkpoints/step1.pt", "checkpoints/step1_distilled.pt",
             "checkpoints/play_bc_PushCube-v1.pt", "checkpoints/play_bc_LiftPegUpright-v1.pt", "eval/step0/a.json"]

    def left_after(*changed):
        run_dir = tmp_path / "_".join(changed)
        for name in names:
            (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
            (run_dir / name).write_text("x")
        recipe.remove_stale_outputs(run_dir, list(changed), {}, {})
        return [n for n in names if (run_dir / n).exists()]

    assert left_after("eval.episodes") == names[:5]
    assert left_after("play_bc.steps") == names[:3]
    assert left_after("extension.steps") == left_after("isolate_tasks") == left_after("finetune") == names[:1]
    assert left_after("playbook.lr") == left_after("seed") == left_after("run.threads") == []
    # the recipe hands it to its run folder
    seen = {}

    def opened(*args, on_force=None, **kwargs):
        seen["on_force"] = on_force
        raise KeyboardInterrupt

    monkeypatch.setattr(recipe, "open_run", opened)
    with pytest.raises(KeyboardInterrupt):
        recipe.main(recipe.ExtendConfig(data_dir=str(ROOT / "datasets")))
    assert seen["on_force"] is recipe.remove_stale_outputs and open_run is not opened


def test_the_anchor_starts_at_a_quarter_per_new_primitive(tmp_path, push_demos):
    """A step starts every window at w = 0.5 on its new primitives and unchanged on the old ones (the branch's old
    rows start at 0, the frozen action encoder gives its mean): the anchor is 0.25 per new primitive, and its
    gradient reaches the step's new parameters only."""
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.objectives.playbook import KeptRows, total_loss
    from torchrl_playbook.pipeline.extend import PlayVectorOf, frozen_modules_to_eval

    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    before = PlayVectorOf(pb)
    new = pb.extend(2, 3)
    pb.train()
    frozen_modules_to_eval(pb)
    sampler = MixedSampler([demos, demos], 4, 16)
    loss = PlaybookLoss(pb, PlaybookLossConfig(), c3=0.0, c4=0.0, kept=KeptRows(sampler.first_rows, before, 2.0))
    out = loss(sampler.sample())
    assert sampler.first_rows == 8
    assert out["loss_anchor"].item() == pytest.approx(2.0 * 0.25 * 3, rel=1e-5)
    total_loss(out).backward()
    trainable = {id(p) for p in new}
    assert all(p.grad is None or not p.grad.any() for p in pb.parameters() if id(p) not in trainable)
    assert not any(p.requires_grad for p in before.parameters())
    assert not any(k.startswith("anchor") for k in loss.state_dict())  # the reference is no part of the loss's state


def test_the_anchor_keeps_old_windows_off_the_new_primitives(tmp_path, push_demos):
    """Trained with ``anchor_old``, the kept old windows' w on the step's new primitives falls from 0.5 toward the
    older plays' 0; without it, the same step drives it up (here, old and new data being one file, to 1)."""
    result = {}
    for anchor in (0.0, 1.0):
        run, cfg, demos, pb = _setup(tmp_path / str(anchor), push_demos)
        old = MixedSampler([demos], 4, 64).sample()
        ext = ExtensionConfig(new_plays=2, new_primitives=2, steps=60, batch_size=16, lr=3e-3, anchor_old=anchor)
        torch.manual_seed(1)
        train_extension(ext, pb, demos, [demos], run, "step1", PlaybookLossConfig())
        with torch.no_grad():
            w, *_ = pb.embedding(pb.normalizer(old["observation"]), old["action"])
        result[anchor] = w[:, 4:].mean().item()
    assert result[1.0] < 0.4 and result[0.0] > 0.6, result



def test_explained_windows_follow_the_old_playbooks_nll_and_reach_the_batches(tmp_path, push_demos):
    """``--extension.anchor-explained``: every window's NLL under the playbook before the step, looked up by its
    storage index, is the loss's own per-window NLL of a sampled batch; the share flagged follows the quantile
    of the kept windows' NLL; the sampler marks exactly the flagged windows and every kept row."""
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.pipeline.extend import explained_windows, window_nlls

    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    nll = window_nlls(pb, demos)
    lengths = demos.episode_lengths
    assert int(nll.isfinite().sum()) == int((lengths - 3).clamp_min(0).sum())  # H = 4: every whole window once
    batch = demos.window_buffer(4, 32).sample()
    pb.eval()
    assert torch.allclose(nll[batch["index"]], PlaybookLoss(pb, c3=0.0, c4=0.0).window_nll(batch), atol=1e-5)
    assert not torch.allclose(nll[batch["index"]], nll[batch["index"].flip(0)])  # windows differ
    small = load_data(DataConfig(files=(str(push_demos),), max_episodes_per_file=2), run, 4, buffer="small")
    shares = {q: explained_windows(pb, demos, [small], q)[1]["share"] for q in (0.0, 0.5, 1.0)}
    assert 0.0 < shares[0.0] < shares[0.5] < shares[1.0] and shares[0.5] < 0.9
    flags, _ = explained_windows(pb, demos, [small], 0.5)
    sampler = MixedSampler([demos, small], 4, 64, flags)
    out = sampler.sample()
    first = sampler.first_rows
    assert torch.equal(out["kept"][:first], flags[out["index"][:first]]) and out["kept"][first:].all()
    assert 0 < int(out["kept"][:first].sum()) < first
    assert not MixedSampler([demos, small], 4, 64).sample()["kept"][:first].any()


def test_a_resumed_step_reads_its_explained_flags(tmp_path, push_demos, monkeypatch):
    """The flags are judged once per step and saved with their quantile; a resumed step reads them, another
    quantile judges again."""
    from torchrl_playbook.pipeline import extend

    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    small = load_data(DataConfig(files=(str(push_demos),), max_episodes_per_file=2), run, 4, buffer="small")
    folder = tmp_path / "checkpoints"
    flags = extend._explained_flags(0.5, pb, demos, [small], folder, "step1")
    assert torch.equal(flags, extend.explained_windows(pb, demos, [small], 0.5)[0])
    assert json.loads((folder / "step1_explained.json").read_text())["quantile"] == 0.5
    judged = []
    real = extend.explained_windows
    monkeypatch.setattr(extend, "explained_windows", lambda *a: judged.append(a[-1]) or real(*a))
    assert torch.equal(extend._explained_flags(0.5, pb, demos, [small], folder, "step1"), flags) and not judged
    other = extend._explained_flags(0.9, pb, demos, [small], folder, "step1")
    assert judged == [0.9] and int(other.sum()) > int(flags.sum())
    torch.save(dict(quantile=0.9, flags=other[:-1]), folder / "step1_explained.pt")  # saved for other data
    assert torch.equal(extend._explained_flags(0.9, pb, demos, [small], folder, "step1"), other)
    assert judged == [0.9, 0.9]


def test_explained_windows_get_the_kept_rows_treatment(tmp_path, push_demos):
    """A step's own windows flagged as explained are quantized among the old plays and anchored, as kept rows:
    trained so (quantile 1 of the kept episode's NLL: most windows of the step's data, which repeats the base's
    task), the step's windows move off the step's new primitives; with the kept rows alone (1 of 6 episodes, the
    step's own windows free), the same step drives them up."""
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.objectives.playbook import KeptRows

    result = {}
    for explained in (None, 1.0):
        run, cfg, demos, pb = _setup(tmp_path / str(explained), push_demos)
        small = load_data(DataConfig(files=(str(push_demos),), max_episodes_per_file=1), run, 4, buffer="small")
        probe = MixedSampler([demos], 4, 64).sample()
        n_old = pb.plays.num_plays
        ext = ExtensionConfig(new_plays=2, new_primitives=2, steps=60, batch_size=16, lr=3e-3, anchor_old=1.0,
                              kept_on_old_plays=True, anchor_explained=explained)
        torch.manual_seed(1)
        train_extension(ext, pb, demos, [small], run, "step1", PlaybookLossConfig())
        with torch.no_grad():
            w, *_ = pb.embedding(pb.normalizer(probe["observation"]), probe["action"])
        result[explained] = w[:, -2:].mean().item()
        if explained is not None:  # a flagged row among the new data's rows is kept to the old plays
            batch = probe.clone()
            batch.set("kept", torch.arange(64) % 2 == 0)
            enc = PlaybookLoss(pb, c3=0.0, c4=0.0, kept=KeptRows(64, old_plays=n_old)).encode(batch)
            assert (enc["index"][::2] < n_old).all()
    assert result[1.0] < 0.4 < 0.5 < result[None], result  # every window starts at 0.5 there


def test_kept_windows_on_old_plays_give_the_new_plays_no_gradient(tmp_path, push_demos):
    """``KeptRows.old_plays`` (``--extension.kept-on-old-plays``): kept rows are quantized among the plays before
    the step, so a batch of kept rows alone sends the step's new plays no gradient; without it, the isolated new
    plays (nearest to most windows at the start of a step) take them and are trained on them."""
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.objectives.playbook import KeptRows, total_loss
    from torchrl_playbook.pipeline.extend import frozen_modules_to_eval

    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    n_old = pb.plays.num_plays
    pb.extend(2, 2, isolate=True)
    pb.train()
    frozen_modules_to_eval(pb)
    batch = demos.window_buffer(4, 64).sample()
    grads, taken = {}, {}
    for on in (False, True):
        loss = PlaybookLoss(pb, PlaybookLossConfig(), c3=0.0, c4=0.0,
                            kept=KeptRows(0, old_plays=n_old if on else None))  # every row a kept one
        pb.zero_grad()
        taken[on] = int((loss.encode(batch)["index"] >= n_old).sum())
        total_loss(loss(batch)).backward()
        grads[on] = float(pb.plays.extra[-1].grad.abs().sum())
    assert taken[True] == 0 and grads[True] == 0.0
    assert taken[False] > 0 and grads[False] > 0.0

    # a kept row acts with a frozen old play, so its NLL sends its w no (straight-through) gradient; new rows do
    loss = PlaybookLoss(pb, PlaybookLossConfig(), c3=0.0, c4=0.0, kept=KeptRows(8, old_plays=n_old))
    enc = loss.encode(batch)
    enc["w"].retain_grad()
    loss.nll_loss(batch, enc)[0].backward()
    assert not enc["w"].grad[8:].any() and enc["w"].grad[:8].abs().sum(-1).gt(0).all()

    # re-seeding a dead new play draws from the new rows only (here the batch's first 8)
    loss = PlaybookLoss(pb, PlaybookLossConfig(), c3=0.0, c4=0.0, kept=KeptRows(8, old_plays=n_old))
    pb.plays.usage.zero_()
    assert loss.reseed_dead_plays(batch) == 2
    with torch.no_grad():
        w = loss.encode(batch)["w"]
    new = pb.plays.plays[n_old:, -2:]
    gap = (new.unsqueeze(1) - w[:, -2:].unsqueeze(0)).abs().amax(-1)  # [2 plays, 64 rows]
    assert (gap[:, :8].min(-1).values < 1e-4).all()


@pytest.mark.parametrize("name, config", [("extend_playbook", "ExtendConfig"),
                                          ("extend_play_table", "ExtendPlanConfig")])
def test_the_anchored_preset_turns_on_the_three_options_and_flags_still_win(name, config):
    """``--preset anchored`` of both extension recipes is the three options together and keeps the recipe's own
    step settings (the play table's 15,000 steps); the default stays the paper's extension (every option off),
    and a flag after the preset overrides it."""
    import importlib.util

    from torchrl_playbook.config import cli

    spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / f"{name}.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe  # its dataclasses look their module up
    spec.loader.exec_module(recipe)
    cls = getattr(recipe, config)
    default = cli(cls, recipe.PRESETS, argv=[]).extension
    assert (default.anchor_old, default.mean_distance, default.kept_on_old_plays) == (0.0, False, False)
    anchored = cli(cls, recipe.PRESETS, argv=["--preset", "anchored"]).extension
    assert (anchored.anchor_old, anchored.mean_distance, anchored.kept_on_old_plays) == (1.0, True, True)
    assert anchored.steps == default.steps and anchored.new_plays == default.new_plays
    assert default.steps == (15000 if name == "extend_play_table" else 5000)
    weaker = cli(cls, recipe.PRESETS, argv=["--preset", "anchored", "--extension.anchor-old", "10"])
    assert weaker.extension.anchor_old == 10.0 and weaker.extension.kept_on_old_plays


def test_the_extension_recipe_refuses_a_task_conditioned_selector(capsys):
    """Each step's data holds one task, and its selector is that task's own: ``--play-bc.task-conditioned`` is
    refused with the config (it used to load step 0's selector at step 1 and fail on its size)."""
    import importlib.util

    from torchrl_playbook.checks import FieldError
    from torchrl_playbook.config import PlayBCTrainConfig

    spec = importlib.util.spec_from_file_location("extend_playbook", ROOT / "recipes" / "extend_playbook.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe
    spec.loader.exec_module(recipe)
    with pytest.raises(FieldError, match="ExtendConfig.play_bc.task_conditioned does not apply"):
        recipe.ExtendConfig(play_bc=PlayBCTrainConfig(task_conditioned=True))
    from torchrl_playbook.config import cli

    with pytest.raises(SystemExit):  # the command line names the flag itself
        cli(recipe.ExtendConfig, recipe.PRESETS, argv=["--play-bc.task-conditioned"])
    assert "--play-bc.task-conditioned does not apply here" in capsys.readouterr().err
    # the play-table extension has no distillation stage: the flag is refused, not ignored
    spec = importlib.util.spec_from_file_location("extend_play_table", ROOT / "recipes" / "extend_play_table.py")
    table = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = table
    spec.loader.exec_module(table)
    with pytest.raises(FieldError, match="distill_steps is not run here"):
        table.ExtendPlanConfig(extension=ExtensionConfig(distill_steps=10))


def test_a_growth_standardizes_with_the_pooled_statistics_of_its_data(tmp_path, push_demos):
    """``own_statistics`` (the default): the new networks see (s - mean) / std of the new and kept data pooled
    (float64, population std), a constant dimension unscaled; the base networks keep the playbook's statistics."""
    run, cfg, demos, pb = _setup(tmp_path, push_demos)
    small = load_data(DataConfig(files=(str(push_demos),), max_episodes_per_file=1), run, 4, buffer="small")
    base = pb.normalizer.loc.clone(), pb.normalizer.scale.clone()
    train_extension(ExtensionConfig(new_plays=2, new_primitives=1, steps=2, batch_size=16), pb, demos, [small], run,
                    "step1", PlaybookLossConfig())
    obs = torch.cat([d.storage[: d.num_steps]["observation"] for d in (demos, small)]).double()
    mean, std = obs.mean(0), obs.std(0, unbiased=False)
    std[std < 1e-6] = 1.0
    s = obs[:50].float()
    seen = pb.primitives.extra[0].restandardize(pb.normalizer(s))
    torch.testing.assert_close(seen.double(), (s.double() - mean) / std, rtol=1e-4, atol=1e-4)
    assert torch.equal(pb.normalizer.loc, base[0]) and torch.equal(pb.normalizer.scale, base[1])
