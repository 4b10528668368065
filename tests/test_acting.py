"""The playbook policy inside TorchRL collectors on a real ManiSkill env; checkpoints; the main recipe."""
import json
import subprocess
import sys
import time

import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_playbook.envs import ManiSkillEnv
from torchrl_playbook.modules import Playbook, PlaybookConfig
from torchrl_playbook.modules.policy import PlayBC, make_playbook_policy
from torchrl_playbook.config import PlaybookTrainConfig
from torchrl_playbook.pipeline import Run, load_playbook_bc, train_playbook

from conftest import ROOT

try:  # TorchRL >= 0.11 names; older releases call them SyncDataCollector / MultiSyncDataCollector
    from torchrl.collectors import Collector as SyncDataCollector, MultiSyncCollector as MultiSyncDataCollector
except ImportError:  # pragma: no cover
    from torchrl.collectors import MultiSyncDataCollector, SyncDataCollector

H = 3
EPISODE = 7


def _policy():
    torch.manual_seed(0)
    pb = Playbook(PlaybookConfig(obs_dim=35, action_dim=7, horizon=H, num_plays=6, num_primitives=4, hidden=32,
                                 primitive_hidden=16, ib_hidden=16, action_latent_dim=4, state_latent_dim=4))
    bc = PlayBC(35, 6, hidden=32)
    env = ManiSkillEnv("PushCube-v1", max_episode_steps=EPISODE)
    policy = make_playbook_policy(pb, bc.td_module(), spec=env.action_spec)
    env.close()
    return policy


def make_env():
    env = ManiSkillEnv("PushCube-v1", max_episode_steps=EPISODE)
    return TransformedEnv(env, _policy().make_tensordict_primer())


def _check_play_schedule(traj):
    """Within an episode plays change only every H steps; a new episode starts a new play."""
    left = traj["next", "play_steps_left"].reshape(-1).tolist()
    play = traj["play_index"].reshape(-1).tolist()
    truncated = traj["next", "truncated"].reshape(-1).tolist()
    t = 0
    for i in range(len(left)):
        assert left[i] == (H - 1) - (t % H), (i, left, truncated)
        if t % H:
            assert play[i] == play[i - 1]
        t = 0 if truncated[i] else t + 1
    assert any(truncated)


def test_policy_in_sync_collector():
    collector = SyncDataCollector(make_env, _policy(), frames_per_batch=2 * EPISODE + 3, total_frames=2 * EPISODE + 3)
    batch = next(iter(collector))
    collector.shutdown()
    assert (batch["action"].abs() <= 1).all()
    _check_play_schedule(batch.reshape(-1))


def test_collector_adds_the_play_state_primer_itself():
    """``auto_register_policy_transforms=True`` (TorchRL's default from 0.16): a bare env, and the collector
    finds the policy's primer, so plays are still held for H steps (without it, a new play every step)."""
    collector = SyncDataCollector(lambda: ManiSkillEnv("PushCube-v1", max_episode_steps=EPISODE), _policy(),
                                  frames_per_batch=2 * EPISODE + 3, total_frames=2 * EPISODE + 3,
                                  auto_register_policy_transforms=True)
    batch = next(iter(collector))
    collector.shutdown()
    _check_play_schedule(batch.reshape(-1))


@pytest.mark.slow
def test_policy_in_multisync_collector():
    collector = MultiSyncDataCollector([make_env, make_env], _policy(), frames_per_batch=4 * EPISODE,
                                       total_frames=4 * EPISODE, cat_results="stack")
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape[0] == 2  # one trajectory per worker process
    for worker in range(2):
        _check_play_schedule(batch[worker].reshape(-1))


def test_one_forward_acts_for_a_parallel_env_of_cpu_envs():
    """A ``ParallelEnv`` of ManiSkill CPU envs (episodes of 5 and 7 steps, so they reset apart): one batched
    forward per step, each env's play state its own across partial resets (plays sampled, so a play chosen for
    the wrong env shows), and each env's composite the one the policy gives it alone."""
    from functools import partial

    from torchrl.envs import ParallelEnv

    policy = _policy()
    make = partial(ManiSkillEnv, "PushCube-v1")
    env = TransformedEnv(ParallelEnv(2, [partial(make, max_episode_steps=5), partial(make, max_episode_steps=7)]),
                         policy.make_tensordict_primer())
    collector = SyncDataCollector(env, policy, frames_per_batch=2 * 16, total_frames=2 * 16)
    batch = next(iter(collector)).reshape(2, -1)
    collector.shutdown()
    assert batch["next", "truncated"].reshape(2, -1).sum(1).tolist() == [3, 2]  # 16 steps: resets at 5, 7 apart
    for i in range(2):
        _check_play_schedule(batch[i])
    # each step again on its own, its play held (play_steps_left >= 1): the same composite as in the batch
    rows = batch.select("observation", "play_index").reshape(-1, 1)
    rows.set("play_steps_left", torch.ones(rows.shape[0], 1, 1, dtype=torch.long))
    with torch.no_grad():
        alone = torch.stack([policy(rows[j].clone())["loc"] for j in range(rows.shape[0])])
    torch.testing.assert_close(alone.reshape(2, -1, 7), batch["loc"], rtol=1e-5, atol=1e-6)


def _tiny_playbook_config(**train):
    model = PlaybookConfig(horizon=5, num_plays=4, num_primitives=3, hidden=16, primitive_hidden=8,
                           action_latent_dim=3, state_latent_dim=3)
    return PlaybookTrainConfig(model=model, **train)


def test_training_resumes_exactly(tmp_path):
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.training import seed_everything
    from test_data import _episode, _write

    path = _write(tmp_path / "d.h5", [_episode(30, obs_dim=6, seed=i) for i in range(6)])
    cfg = _tiny_playbook_config(steps=20, batch_size=16, reseed_every=7)

    def run(run_dir, stop_at=None):
        seed_everything(0)
        demos = load_demonstrations(path, min_length=5, scratch_dir=run_dir / "demos")
        if stop_at is not None:  # the interrupted run: stops after stop_at steps, its checkpoint on disk
            train_playbook(cfg, demos, Run(run_dir, progress=False), stop_at=stop_at)
            assert torch.load(run_dir / "checkpoints" / "playbook.pt", weights_only=True)["step"] == stop_at
            seed_everything(123)  # a new process: whatever RNG state it starts with
            demos = load_demonstrations(path, min_length=5, scratch_dir=run_dir / "demos2")
        pb = train_playbook(cfg, demos, Run(run_dir, progress=False))
        return pb.state_dict(), torch.load(run_dir / "checkpoints" / "playbook.pt", weights_only=True)

    straight, _ = run(tmp_path / "a")
    resumed, checkpoint = run(tmp_path / "b", stop_at=9)
    assert checkpoint["step"] == 20 and checkpoint["history"]  # it went on from step 9 to the end
    for k in straight:
        torch.testing.assert_close(resumed[k], straight[k], rtol=0, atol=0, msg=k)


def test_trainer_flushes_subnormals_only_while_training():
    """Subnormal floats are zero inside the training loop (they made CQL 4-5x slower on CPU) and are back after."""
    from tensordict import TensorDict
    from torchrl_playbook.training import OfflineTrainer

    tiny = torch.tensor(1e-39)  # subnormal in float32
    seen = []
    w = torch.nn.Parameter(torch.ones(()))

    def loss_fn(batch):
        seen.append(float(tiny * 1.0))
        return TensorDict({"loss_w": (w - 1) ** 2}, [])

    for flush in (True, False):
        seen.clear()
        OfflineTrainer("t", torch.nn.ParameterList([w]), loss_fn, torch.optim.SGD([w], 0.1), lambda: None, 2,
                       progress=False, flush_denormal=flush).run()
        assert seen == ([0.0, 0.0] if flush else [float(tiny), float(tiny)])
        assert float(tiny * 1.0) > 0


def test_trainer_rates_count_the_steps_each_row_covers():
    """A last row of fewer than log_every steps reports its own steps over its own wall time."""
    from tensordict import TensorDict
    from torchrl_playbook.training import OfflineTrainer

    w = torch.nn.Parameter(torch.zeros(()))
    history = OfflineTrainer("t", torch.nn.ParameterList([w]), lambda b: TensorDict({"loss_w": (w - 1) ** 2}, []),
                             torch.optim.SGD([w], 0.1), lambda: None, 7, log_every=5, progress=False).run()
    assert [r["step"] for r in history] == [5, 7]
    for r, steps in zip(history, (5, 2)):
        assert r["steps_per_s"] * r["wall_s"] == pytest.approx(steps)


def test_dead_plays_are_not_reseeded_after_reseed_until(tmp_path, monkeypatch):
    from torchrl_playbook.data import load_demonstrations
    from torchrl_playbook.modules.plays import PlaySet
    from test_data import _episode, _write

    calls, real = [], PlaySet.reseed_dead  # the real re-seeding, counted
    monkeypatch.setattr(PlaySet, "reseed_dead", lambda self, w, *a, **k: calls.append(len(calls)) or real(self, w, *a, **k))
    path = _write(tmp_path / "d.h5", [_episode(30, obs_dim=6, seed=i) for i in range(4)])
    cfg = _tiny_playbook_config(steps=40, batch_size=8, reseed_every=10, reseed_until=0.5)
    train_playbook(cfg, load_demonstrations(path, min_length=5, scratch_dir=tmp_path / "rb"),
                   Run(tmp_path, progress=False))
    assert len(calls) == 2  # steps 10 and 20; not 30 and 40


def test_main_recipe_smoke(tmp_path):
    """The one end-to-end run of the default test set: the main recipe on the shipped data, resumed, refused
    under a changed config."""
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "recipes" / "maniskill_bc.py"), "--preset", "smoke", "--run-dir", str(run_dir),
           "--no-progress"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    for task in ("PushCube-v1", "LiftPegUpright-v1"):
        assert f"| {task} |" in out.stdout
        result = json.loads((run_dir / "eval" / f"{task}.json").read_text())
        assert result["episodes"] == 2 and len(result["success_once_per_episode"]) == 2
        assert (run_dir / "eval" / f"{task}_seed0_ep0.mp4").stat().st_size > 0
        assert (run_dir / "checkpoints" / f"play_bc_{task}.pt").exists()
    assert (run_dir / "metrics").exists()
    # the saved playbook + play BC + config load back into a policy that acts in the env
    pb, selectors, tasks, config = load_playbook_bc(run_dir / "checkpoints" / "playbook_bc.pt")
    trained = torch.load(run_dir / "checkpoints" / "playbook.pt", weights_only=True)["module"]
    assert all(torch.equal(v, trained[k]) for k, v in pb.state_dict().items())
    assert tasks == ["PushCube-v1", "LiftPegUpright-v1"] and config["playbook"]["steps"] == 60
    env = ManiSkillEnv("PushCube-v1", obs_pad_to=pb.config.obs_dim, max_episode_steps=3)
    rollout = env.rollout(3, make_playbook_policy(pb, selectors["PushCube-v1"].td_module(), spec=env.action_spec))
    env.close()
    assert rollout["action"].shape == (1, 3, 7) and (rollout["play_index"] == rollout["play_index"][:, :1]).all()
    # a second run on the same folder resumes: nothing is retrained or re-evaluated, the table is the same
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0
    table = lambda s: [line for line in s.splitlines() if line.startswith("| ")]  # noqa: E731
    assert table(again.stdout) == table(out.stdout)
    # the same folder under another config: refused before any work, naming the field, exit status 2
    changed = subprocess.run(cmd + ["--playbook.steps", "61"], capture_output=True, text=True, timeout=600)
    assert changed.returncode == 2 and "playbook.steps: 60 -> 61" in changed.stderr, changed.stderr[-2000:]


def test_a_killed_run_logs_each_step_once_and_a_bad_checkpoint_names_itself(tmp_path):
    """Rows reach the logger only once a checkpoint holds their step, so a run killed between checkpoints and
    resumed logs every step once; a checkpoint that does not load says which file and what to do."""
    from tensordict import TensorDict
    from torchrl.record.loggers import CSVLogger
    from torchrl_playbook.training import OfflineTrainer

    w = torch.nn.Parameter(torch.zeros(()))

    def trainer(logger, hooks=()):
        return OfflineTrainer("t", torch.nn.ParameterList([w]), lambda b: TensorDict({"loss_w": (w - 1) ** 2}, []),
                              torch.optim.SGD([w], 0.1), lambda: None, 30, checkpoint=tmp_path / "ckpt.pt",
                              checkpoint_every=10, log_every=5, hooks=hooks, logger=logger, progress=False)

    def kill_at_17(step, batch, loss_td):
        if step == 17:
            raise KeyboardInterrupt  # a kill between the checkpoints of steps 10 and 20

    logger = CSVLogger("run", log_dir=str(tmp_path / "metrics"))
    with pytest.raises(KeyboardInterrupt):
        trainer(logger, (kill_at_17,)).run()
    trainer(CSVLogger("run", log_dir=str(tmp_path / "metrics"))).run()
    steps = [int(line.split(",")[0]) for line in
             (tmp_path / "metrics" / "run" / "scalars" / "t" / "loss.csv").read_text().split()]
    assert steps == [5, 10, 15, 20, 25, 30]
    # a checkpoint overdue by time is written off the step grid: the kill loses only the step it interrupts
    (tmp_path / "ckpt.pt").unlink()
    timed = trainer(None, (kill_at_17,))
    timed.checkpoint_seconds = 0.0
    with pytest.raises(KeyboardInterrupt):
        timed.run()
    assert torch.load(tmp_path / "ckpt.pt", weights_only=True)["step"] == 16  # 17 raised before its save
    (tmp_path / "ckpt.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="ckpt.pt: not a loadable checkpoint .*delete it to train this stage"):
        trainer(None).run()


def test_a_resumed_run_logs_into_the_same_wandb_run(tmp_path, monkeypatch):
    """wandb (offline) is given one id per run folder, kept in it, so a killed and resumed run's metrics land in the
    run it started instead of a new one per process."""
    from torchrl_playbook.config import LoggerConfig
    from torchrl_playbook.pipeline.run import make_logger

    monkeypatch.setenv("WANDB_SILENT", "true")
    ids = []
    for _ in range(2):  # the first process, then the resumed one
        log = make_logger(LoggerConfig(backend="wandb"), tmp_path / "run", "playbook_bc")
        ids.append(log.experiment.id)
        log.experiment.finish()
    other = make_logger(LoggerConfig(backend="wandb"), tmp_path / "other", "playbook_bc")
    assert ids[0] == ids[1] == (tmp_path / "run" / "metrics" / "wandb_id").read_text() != other.experiment.id
    other.experiment.finish()


def test_a_resumed_folder_reports_the_wall_time_of_all_its_runs(tmp_path):
    """timings.json sums each stage over the processes that ran in the folder (a resumed main job used to report
    only its last sitting, its training ~0 s), written as each stage ends, with the last process's own beside. A
    process refused before its config was recorded (after its data stage) is not one of them."""
    import json

    from torchrl_playbook.config import RunConfig
    from torchrl_playbook.pipeline import open_run
    from torchrl_playbook.pipeline.run import wall_time

    cfg = {"a": 1}
    refused = open_run(cfg, "t", 0, RunConfig(run_dir=str(tmp_path / "run"), progress=False))
    with refused.stage("data"):
        time.sleep(0.01)
    assert not (tmp_path / "run" / "timings.json").exists()  # then refused for its data: no config.json either
    for sitting, seconds in enumerate((0.2, 0.05)):
        run = open_run(cfg, "t", 0, RunConfig(run_dir=str(tmp_path / "run"), progress=False))
        with run.stage("data"):
            pass
        run.record_config()
        with run.stage("playbook"):
            time.sleep(seconds)
        on_disk = json.loads((tmp_path / "run" / "timings.json").read_text())
        assert on_disk["processes"] == sitting + 1 and on_disk["this_process"]["playbook_s"] >= seconds
        run.write_timings(seconds + 0.01)
    total = json.loads((tmp_path / "run" / "timings.json").read_text())
    assert total["playbook_s"] >= 0.25 and total["total_s"] == pytest.approx(0.27)
    assert total["this_process"]["total_s"] == pytest.approx(0.06) and total == dict(run.total_timings,
                                                                                       this_process=run.timings)
    assert wall_time(run.total_timings, {"playbook_s": "playbook"}).endswith("summed over the 2 runs in this folder")


def test_a_policy_called_without_its_play_state_warns_once():
    """Without the primer's play_steps_left every call chooses anew (a new play each step of a rollout): said once,
    not silently; with the state it holds the play and says nothing."""
    import warnings

    from tensordict import TensorDict

    policy = _policy()
    bare = TensorDict(observation=torch.randn(3, 35), batch_size=[3])
    with pytest.warns(UserWarning, match="no play_steps_left .*make_tensordict_primer"):
        policy(bare.clone())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy(bare.clone())  # once per policy
        held = _policy()(bare.clone().update(dict(play_index=torch.zeros(3, dtype=torch.long),
                                                  play_steps_left=torch.ones(3, 1, dtype=torch.long))))
    assert (held["play_index"] == 0).all()
