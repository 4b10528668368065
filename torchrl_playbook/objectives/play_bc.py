"""PlayBCLoss: behavioural cloning over play indices (Playbook+BC, App. I and K)."""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule


class PlayBCLoss(LossModule):
    """Cross-entropy of a selector's ``play_logits`` against the converted data's ``play_index``."""

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads.

        Attributes:
            play_index: target play of each state (from the state-play data).
            play_logits: written by the selector.
        """

        play_index: NestedKey = "play_index"
        play_logits: NestedKey = "play_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, selector: TensorDictModule):
        super().__init__()
        self.selector = selector

    @property
    def in_keys(self):
        return list(self.selector.in_keys) + [self.tensor_keys.play_index]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self.selector(tensordict.clone(False))
        logits = td.get(self.tensor_keys.play_logits)
        target = tensordict.get(self.tensor_keys.play_index).reshape(logits.shape[:-1]).long()
        loss = F.cross_entropy(logits, target)
        accuracy = (logits.argmax(-1) == target).float().mean()
        return TensorDict({"loss_play_bc": loss, "accuracy": accuracy.detach()}, batch_size=[])
