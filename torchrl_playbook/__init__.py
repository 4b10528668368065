"""Playbook: scalable discrete skill discovery from unstructured offline data, on TorchRL and ManiSkill3."""

__version__ = "0.1.0"
