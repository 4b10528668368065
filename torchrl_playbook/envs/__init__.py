"""Environments: ManiSkill3 tasks as TorchRL ``EnvBase`` s."""
from torchrl_playbook.envs.maniskill import (
    TASKS,
    ManiSkillEnv,
    VulkanUnavailableError,
    check_vulkan,
    make_env,
    max_episode_steps,
)

__all__ = ["TASKS", "ManiSkillEnv", "VulkanUnavailableError", "check_vulkan", "make_env", "max_episode_steps"]
