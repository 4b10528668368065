"""Demonstrations: scripted experts, ManiSkill trajectory files, TorchRL replay buffers."""
from torchrl_playbook.data.buffer import Demonstrations, load_demonstrations, windows
from torchrl_playbook.data.goals import GoalRelabel, GoalReplayBuffer, goal_buffer
from torchrl_playbook.data.trajectories import Episode, TrajectoryFileError, iter_episodes, read_metadata

__all__ = [
    "Demonstrations",
    "Episode",
    "GoalRelabel",
    "GoalReplayBuffer",
    "TrajectoryFileError",
    "goal_buffer",
    "iter_episodes",
    "load_demonstrations",
    "read_metadata",
    "windows",
]
