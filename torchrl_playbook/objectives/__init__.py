"""Losses, TorchRL style: one algorithm per file."""
from torchrl_playbook.objectives.play_bc import PlayBCLoss
from torchrl_playbook.objectives.playbook import PlaybookLoss, PlaybookLossConfig, total_loss
from torchrl_playbook.objectives.psi import Psi, PsiConfig

__all__ = ["PlayBCLoss", "PlaybookLoss", "PlaybookLossConfig", "Psi", "PsiConfig", "total_loss"]
