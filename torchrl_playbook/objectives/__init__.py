"""Losses, TorchRL style: one algorithm per file."""
from torchrl_playbook.objectives.play_bc import PlayBCLoss
from torchrl_playbook.objectives.playbook import PlaybookLoss, total_loss

__all__ = ["PlayBCLoss", "PlaybookLoss", "total_loss"]
