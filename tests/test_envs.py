"""ManiSkill3 tasks as TorchRL envs, on the real CPU simulator."""
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_playbook.envs import TASKS, ManiSkillEnv, VulkanUnavailableError
from torchrl_playbook.envs import maniskill as ms


@pytest.mark.parametrize("task", TASKS)
def test_specs_and_rollout(task):
    env = ManiSkillEnv(task, max_episode_steps=6)
    try:
        check_env_specs(env)
        assert env.action_dim == 7  # pd_ee_delta_pose
        rollout = env.rollout(8, break_when_any_done=False)
        assert rollout.batch_size == (1, 8)
        assert rollout["next", "success"].dtype == torch.bool
        assert all(env.action_spec.is_in(rollout["action"][:, t]) for t in range(8))
        # truncation at the requested length, then an automatic reset
        truncated = rollout["next", "truncated"].reshape(-1)
        assert truncated.nonzero().flatten().tolist() == [5]
        assert not rollout["next", "terminated"].any()  # ignore_terminations: ManiSkill's eval protocol
        assert torch.isfinite(rollout["next", "reward"]).all()
    finally:
        env.close()


def test_registered_episode_length():
    assert ms.max_episode_steps("PushCube-v1") == 50
    env = ManiSkillEnv("PushCube-v1")
    assert env.max_episode_steps == 50
    env.close()


def test_padding_and_seeding():
    env = ManiSkillEnv("LiftPegUpright-v1", obs_pad_to=48)
    try:
        env.set_seed(7)
        a = env.reset()["observation"]
        env.set_seed(7)
        b = env.reset()["observation"]
        env.set_seed(8)
        c = env.reset()["observation"]
        assert a.shape == (1, 48)
        assert torch.equal(a, b) and not torch.equal(a, c)
        # an unseeded reset follows the last seed, whatever else drew from torch's RNG in between
        after = []
        for other in (0, 1):
            env.set_seed(7)
            env.reset()
            torch.manual_seed(other)
            after.append(env.reset()["observation"])
        assert torch.equal(*after) and not torch.equal(after[0], a)
        assert (a[:, env.raw_obs_dim :] == 0).all() and a[:, : env.raw_obs_dim].abs().sum() > 0
        with pytest.raises(ValueError, match="smaller than"):
            ManiSkillEnv("LiftPegUpright-v1", obs_pad_to=4)
    finally:
        env.close()


def test_cpu_refuses_many_envs():
    if torch.cuda.is_available():
        pytest.skip("GPU simulator present")
    with pytest.raises(ValueError, match="ParallelEnv"):
        ManiSkillEnv("PushCube-v1", num_envs=4)


def test_one_env_stays_on_the_cpu_simulator_with_cuda(monkeypatch):
    """CUDA is faked (this machine has none): one env, as the recipes' evaluation builds it, keeps the CPU
    simulator whose tensordicts meet the CPU policies; several envs take ManiSkill's GPU simulator."""
    from torchrl_playbook.envs.maniskill import default_backends

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert default_backends() == default_backends(1) == ("physx_cpu", "cpu")
    assert default_backends(256) == ("physx_cuda", "gpu")


def test_missing_vulkan_is_a_clear_error(monkeypatch):
    # Mocked: this machine has a Vulkan driver; the test removes it from view.
    monkeypatch.setattr(ms, "_vulkan_icds", lambda: [])
    with pytest.raises(VulkanUnavailableError, match="mesa-vulkan-drivers"):
        ManiSkillEnv("PushCube-v1")


def test_success_reported_from_maniskill_info():
    """A scripted push reaches the goal; ("next", "success") must turn True, as ManiSkill's info says."""
    from torchrl_playbook.data.experts import PushCubeExpert
    import numpy as np

    env = ManiSkillEnv("PushCube-v1")
    try:
        env.set_seed(0)
        td = env.reset()
        expert = PushCubeExpert(env.unwrapped, np.random.default_rng(0), strategy="over")
        seen = []
        for _ in range(50):
            td["action"] = torch.from_numpy(expert.act())[None]
            td = env.step(td)
            seen.append(bool(td["next", "success"]))
            assert seen[-1] == bool(env.unwrapped.evaluate()["success"][0])
            td = td["next"].clone()
        assert any(seen)
    finally:
        env.close()


@pytest.mark.slow
def test_video_recording(tmp_path):
    import imageio.v3 as iio

    from torchrl_playbook.evaluation import evaluate

    env = ManiSkillEnv("PushCube-v1", max_episode_steps=4, render_size=64)
    try:
        result = evaluate(lambda td: td.set("action", torch.zeros(1, 7)), env, 2, video_dir=tmp_path, progress=False)
        assert len(result.videos) == 1
        frames = iio.imread(result.videos[0])
        assert frames.shape[0] == 5 and frames.shape[1:3] == (64, 64)
        assert frames.std() > 0  # a rendered scene, not a blank image
    finally:
        env.close()


def _expert_rollout(env, seed, steps=30):
    import numpy as np

    from torchrl_playbook.data.experts import EXPERTS

    env.set_seed(seed)
    td = env.reset()
    expert = EXPERTS[env.task](env.unwrapped, np.random.default_rng(seed))
    obs = [td["observation"]]
    for _ in range(steps):
        td["action"] = torch.from_numpy(expert.act())[None]
        td = env.step(td)["next"].clone()
        obs.append(td["observation"])
    return torch.cat(obs)


def test_fresh_scene_episode_does_not_depend_on_earlier_ones():
    """ManiSkill's reconfiguration_freq=1 (EvalConfig.fresh_scene) makes an episode after another equal to the same
    episode in a new env; without it this pair differs (mani-skill 3.0.1, CPU), see the generator's ``exact``."""
    new = ManiSkillEnv("PushCube-v1", reconfiguration_freq=1)
    try:
        alone = _expert_rollout(new, 1000005)
    finally:
        new.close()
    env = ManiSkillEnv("PushCube-v1", reconfiguration_freq=1)
    try:
        _expert_rollout(env, 1000000)
        after = _expert_rollout(env, 1000005)
    finally:
        env.close()
    assert torch.equal(after, alone)


def test_evaluate_task_reuses_its_cache_only_under_the_same_protocol(tmp_path):
    """A cached summary is returned for the same episodes and length; more episodes or another length evaluate
    again (a table's cell would otherwise report the cached, other condition)."""
    from tensordict.nn import TensorDictModule

    from torchrl_playbook.config import EvalConfig
    from torchrl_playbook.evaluation import evaluate_task

    built = []

    def make_policy(env):
        built.append(env)
        return TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 7), ["observation"], ["action"])

    def run(**kw):
        cfg = EvalConfig(**dict(dict(episodes=1, max_episode_steps=2, video=False), **kw))
        return evaluate_task(make_policy, "PushCube-v1", None, cfg, tmp_path, progress=False)

    first = run()
    stamp = (tmp_path / "PushCube-v1.json").stat().st_mtime_ns
    assert run() == first and len(built) == 1  # from the cache: no policy built, the file untouched
    assert (tmp_path / "PushCube-v1.json").stat().st_mtime_ns == stamp
    assert run(episodes=2)["episodes"] == 2 and len(built) == 2
    assert run(episodes=2, max_episode_steps=3)["protocol"]["max_episode_steps"] == 3 and len(built) == 3
    assert run(episodes=2, max_episode_steps=3, fresh_scene=True)["protocol"]["fresh_scene"] and len(built) == 4


def test_evaluate_counts_the_successes_maniskill_reports():
    """``evaluate`` on the real CPU env, driven by the scripted PushCube-v1 expert (it reads the simulator, so it
    stands in for a trained policy): every episode succeeds, and the last episode's success at its end is what
    ManiSkill's own ``evaluate()`` says of the final state."""
    import numpy as np
    from tensordict.nn import TensorDictModuleBase

    from torchrl_playbook.data.experts import PushCubeExpert
    from torchrl_playbook.evaluation import evaluate

    env = ManiSkillEnv("PushCube-v1", max_episode_steps=50)

    class Expert(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["action"]

        def __init__(self):
            super().__init__()
            self.expert = None

        def forward(self, td):
            if int(env.unwrapped.elapsed_steps[0]) == 0:  # a new episode: a new plan
                self.expert = PushCubeExpert(env.unwrapped, np.random.default_rng(0))
            td["action"] = torch.from_numpy(self.expert.act())[None]
            return td

    try:
        result = evaluate(Expert(), env, episodes=2, seed=0, progress=False)
        assert result.success_once == [True, True]
        assert result.success_at_end[-1] == bool(env.unwrapped.evaluate()["success"][0])
    finally:
        env.close()
