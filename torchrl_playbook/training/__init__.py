"""Offline training with checkpoints that resume exactly."""
from torchrl_playbook.io import atomic_save
from torchrl_playbook.training.trainer import OfflineTrainer, load_checkpoint, rng_state, seed_everything, set_rng_state

__all__ = ["OfflineTrainer", "atomic_save", "load_checkpoint", "rng_state", "seed_everything", "set_rng_state"]
