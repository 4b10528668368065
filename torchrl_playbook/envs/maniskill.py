"""ManiSkill3 tasks as a TorchRL ``EnvBase``.

TorchRL has no ManiSkill wrapper, and ``GymWrapper`` around ManiSkill's own vector env fails its batch-size
check, so this is a purpose-built environment: batch size ``[num_envs]``, state observations, end-effector
delta-pose actions by default, ``("next", "success")`` from ManiSkill's ``info`` and an optional zero-padding of
observations so that one network can serve several tasks.

The same class runs on the CPU simulator (``num_envs == 1``; use TorchRL's ``ParallelEnv`` for more) and on
ManiSkill's GPU simulator with many parallel environments when CUDA is present.
"""
from __future__ import annotations

import glob
import logging
import os
from typing import Optional

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded, Categorical
from torchrl.envs import EnvBase

logger = logging.getLogger(__name__)

#: Tasks this project has experts and defaults for; any other registered ManiSkill task may still be built.
TASKS = ("PushCube-v1", "LiftPegUpright-v1", "PullCube-v1", "PokeCube-v1", "PlayTable-v1")

_VULKAN_HELP = (
    "SAPIEN (the ManiSkill3 simulator) needs a Vulkan device even for state observations, and none was found. "
    "On a machine without a GPU install Mesa's CPU driver lavapipe, version 24.3 or newer: on Debian 13 "
    "`apt-get install mesa-vulkan-drivers libvulkan1`; on Debian 12 take `mesa-vulkan-drivers` from "
    "bookworm-backports (`bash scripts/setup.sh` does either). With an NVIDIA GPU install its Vulkan ICD."
)


class VulkanUnavailableError(RuntimeError):
    """Raised when SAPIEN cannot find a Vulkan device."""


def _vulkan_icds() -> list[str]:
    dirs = ["/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d"]
    files = [f for d in dirs for f in glob.glob(os.path.join(d, "*.json"))]
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        files.append(os.environ.get("VK_ICD_FILENAMES") or os.environ["VK_DRIVER_FILES"])
    return files


def check_vulkan() -> None:
    """Raise :class:`VulkanUnavailableError` with install instructions when no Vulkan driver is installed."""
    if not _vulkan_icds():
        raise VulkanUnavailableError(_VULKAN_HELP)


def default_backends(num_envs: int = 1) -> tuple[str, str]:
    """(sim_backend, render_backend): ManiSkill's GPU simulator for several envs when CUDA is present, else the CPU
    ones. One env stays on the CPU simulator even with CUDA: it is what the demonstrations were recorded in, and
    its tensordicts live on the CPU, where the pipeline's policies are."""
    if num_envs > 1 and torch.cuda.is_available():
        return "physx_cuda", "gpu"
    return "physx_cpu", "cpu"


CONTROL_MODE = "pd_ee_delta_pose"
"""the controller every env, expert and policy of this project uses (7-D end-effector deltas in [-1, 1])"""


def register_tasks() -> None:
    """Register ManiSkill's tasks and this project's own (``PlayTable-v1``) with gymnasium."""
    import mani_skill.envs  # noqa: F401
    import torchrl_playbook.envs.play_table  # noqa: F401


def is_registered(task: str) -> bool:
    """Whether ManiSkill (or anything registered with gymnasium beside it) knows ``task``."""
    import gymnasium as gym
    register_tasks()

    return task in gym.registry


def max_episode_steps(task: str) -> int:
    """The episode length a ManiSkill task was registered with (50 for the four tasks of this project)."""
    import gymnasium as gym
    register_tasks()

    spec = gym.spec(task)
    if spec.max_episode_steps is None:
        raise ValueError(f"task {task!r} has no registered max_episode_steps; pass max_episode_steps")
    return int(spec.max_episode_steps)


class ManiSkillEnv(EnvBase):
    """A ManiSkill3 task as a batched TorchRL environment.

    Args:
        task: a registered ManiSkill3 env id, e.g. ``"PushCube-v1"``.
        num_envs: parallel environments; more than one needs the GPU simulator.
        control_mode: ManiSkill controller, ``"pd_ee_delta_pose"`` by default (7-D, in [-1, 1]).
        obs_pad_to: zero-pad observations to this size (``None``: the task's own size).
        max_episode_steps: episode length; ``None`` takes the task's registration.
        ignore_terminations: when True (ManiSkill's evaluation protocol) episodes run to ``max_episode_steps``
            and success does not end them; when False ``terminated`` is ManiSkill's ``success | fail``.
        reward_mode: ManiSkill reward mode, ``"normalized_dense"`` by default.
        sim_backend, render_backend: ``None``: :func:`default_backends` (the GPU ones for ``num_envs > 1`` when
            CUDA is present, else the CPU ones).
        render_size: side in pixels of the frames :meth:`render` returns (CPU rendering costs ~0.7 s per 512^2
            frame, so keep this small).
        device: where the tensordicts live; defaults to ManiSkill's own device.

    Keys: ``observation`` ([*B, D]), ``action`` ([*B, A]), ``("next", "reward")``, ``done``, ``terminated``,
    ``truncated`` and ``success`` ([*B, 1]).
    """

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        *,
        control_mode: str = CONTROL_MODE,
        obs_pad_to: Optional[int] = None,
        max_episode_steps: Optional[int] = None,
        ignore_terminations: bool = True,
        reward_mode: str = "normalized_dense",
        sim_backend: Optional[str] = None,
        render_backend: Optional[str] = None,
        render_size: int = 128,
        device: Optional[torch.device | str] = None,
        **maniskill_kwargs,
    ):
        import gymnasium as gym
        register_tasks()

        check_vulkan()
        default_sim, default_render = default_backends(num_envs)
        sim_backend = sim_backend or default_sim
        render_backend = render_backend or default_render
        if num_envs > 1 and sim_backend == "physx_cpu":
            raise ValueError(
                f"num_envs={num_envs} needs ManiSkill's GPU simulator (sim_backend='physx_cuda'); on the CPU "
                "build one env per process and combine them with torchrl.envs.ParallelEnv"
            )
        if task not in gym.registry:
            raise ValueError(f"unknown ManiSkill task {task!r}; known: {', '.join(TASKS)} (and other ManiSkill ids)")
        self.task = task
        self.control_mode = control_mode
        self.ignore_terminations = ignore_terminations
        self.max_episode_steps = max_episode_steps or globals()["max_episode_steps"](task)
        self.make_kwargs = dict(
            num_envs=num_envs,
            obs_mode="state",
            control_mode=control_mode,
            reward_mode=reward_mode,
            sim_backend=sim_backend,
            render_backend=render_backend,
            render_mode="rgb_array",
            human_render_camera_configs=dict(width=render_size, height=render_size),
            # an unseeded reset draws its episode seed from the last seed's RNG; without this, ManiSkill places
            # the objects with the process's torch RNG, which the policy and the sampler draw from too
            **{"enhanced_determinism": True, **maniskill_kwargs},
        )
        try:
            env = gym.make(task, **self.make_kwargs)
        except RuntimeError as err:  # SAPIEN's own message is a bare Vulkan error
            if "vulkan" in str(err).lower() or "render device" in str(err).lower():
                raise VulkanUnavailableError(f"{_VULKAN_HELP}\n(SAPIEN said: {err})") from err
            raise
        self._env = env.unwrapped  # time limits and auto-reset are handled here, the TorchRL way
        ms_device = torch.device(self._env.device)
        super().__init__(device=device or ms_device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs

        self.raw_obs_dim = int(self._env.single_observation_space.shape[-1])
        self.obs_dim = obs_pad_to or self.raw_obs_dim
        if self.obs_dim < self.raw_obs_dim:
            raise ValueError(f"obs_pad_to={obs_pad_to} is smaller than {task}'s observation size {self.raw_obs_dim}")
        act_space = self._env.single_action_space
        self.action_dim = int(act_space.shape[-1])
        B = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*B, self.obs_dim), dtype=torch.float32, device=self.device),
            success=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            shape=B,
            device=self.device,
        )
        self.action_spec = Bounded(
            low=torch.as_tensor(act_space.low, dtype=torch.float32).expand(*B, self.action_dim),
            high=torch.as_tensor(act_space.high, dtype=torch.float32).expand(*B, self.action_dim),
            shape=(*B, self.action_dim),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            shape=B,
            device=self.device,
        )
        self._next_seed: Optional[int] = None

    # -- helpers -------------------------------------------------------------------------------------------
    @property
    def unwrapped(self):
        """The ManiSkill ``BaseEnv`` (for privileged state: experts, debugging)."""
        return self._env

    def _obs(self, obs: torch.Tensor) -> torch.Tensor:
        obs = torch.as_tensor(obs, dtype=torch.float32).reshape(self.num_envs, self.raw_obs_dim)
        if self.obs_dim > self.raw_obs_dim:
            obs = torch.nn.functional.pad(obs, (0, self.obs_dim - self.raw_obs_dim))
        return obs.to(self.device)

    def _col(self, x, dtype) -> torch.Tensor:
        return torch.as_tensor(x, dtype=dtype).reshape(self.num_envs, 1).to(self.device)

    # -- EnvBase -------------------------------------------------------------------------------------------
    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        options = {}
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs)
            if not mask.all():
                options["env_idx"] = torch.nonzero(mask).flatten().to(self._env.device)
        seed, self._next_seed = self._next_seed, None
        obs, info = self._env.reset(seed=seed, options=options)
        out = TensorDict(
            observation=self._obs(obs),
            success=torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device),
            done=torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device),
            terminated=torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device),
            truncated=torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device),
            batch_size=self.batch_size,
            device=self.device,
        )
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().to(self._env.device)  # rollouts outside no_grad
        obs, reward, terminated, _, info = self._env.step(action)
        success = self._col(info.get("success", torch.zeros(self.num_envs, dtype=torch.bool)), torch.bool)
        truncated = self._col(self._env.elapsed_steps >= self.max_episode_steps, torch.bool)
        if self.ignore_terminations:
            terminated = torch.zeros_like(truncated)
        else:
            terminated = self._col(terminated, torch.bool)
        return TensorDict(
            observation=self._obs(obs),
            reward=self._col(reward, torch.float32),
            success=success,
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: Optional[int]) -> None:
        # ManiSkill seeds at reset: the next reset uses this seed, later ones episode seeds drawn from it
        # (enhanced_determinism)
        self._next_seed = None if seed is None else int(seed)

    def render(self) -> torch.Tensor:
        """RGB frames of the render camera, uint8 ``[num_envs, H, W, 3]``."""
        frame = self._env.render()
        frame = torch.as_tensor(frame)
        if frame.ndim == 3:
            frame = frame.unsqueeze(0)
        return frame[..., :3].to(torch.uint8).cpu()

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            self._env.close()
        finally:
            super().close(raise_if_closed=raise_if_closed)


def make_env(task: str, **kwargs) -> ManiSkillEnv:
    """Build :class:`ManiSkillEnv` (kept as the one factory recipes call, so defaults live in one place)."""
    return ManiSkillEnv(task, **kwargs)
