"""Playbook networks and their TensorDict modules."""
from torchrl_playbook.modules.extend import extend, last_extension_parameters
from torchrl_playbook.modules.mcp import MixtureOfPrimitives, mcp_composite, product_composite
from torchrl_playbook.modules.playbook import Playbook, PlaybookConfig
from torchrl_playbook.modules.plays import PlaySet
from torchrl_playbook.modules.primitives import Primitives

__all__ = ["MixtureOfPrimitives", "Playbook", "PlaybookConfig", "PlaySet", "Primitives", "extend",
           "last_extension_parameters", "mcp_composite", "product_composite"]
