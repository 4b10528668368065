"""Environments: ManiSkill3 tasks as TorchRL ``EnvBase`` s."""
from torchrl_playbook.envs.maniskill import (
    TASKS,
    ManiSkillEnv,
    VulkanUnavailableError,
    CONTROL_MODE,
    check_vulkan,
    is_registered,
    make_env,
    max_episode_steps,
)

__all__ = ["CONTROL_MODE", "TASKS", "ManiSkillEnv", "VulkanUnavailableError", "check_vulkan", "is_registered", "make_env",
           "max_episode_steps"]
