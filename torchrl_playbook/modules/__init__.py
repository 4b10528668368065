"""Playbook networks and their TensorDict modules."""
from torchrl_playbook.modules.mcp import MixtureOfPrimitives, mcp_composite
from torchrl_playbook.modules.playbook import Playbook, PlaybookConfig
from torchrl_playbook.modules.plays import PlaySet
from torchrl_playbook.modules.primitives import Primitives

__all__ = ["MixtureOfPrimitives", "Playbook", "PlaybookConfig", "PlaySet", "Primitives", "mcp_composite"]
