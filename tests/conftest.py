import logging
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
logging.getLogger("mani_skill").setLevel(logging.ERROR)


@pytest.fixture(scope="session")
def push_demos(tmp_path_factory) -> Path:
    """A small PushCube-v1 file made by the real generator (ManiSkill on the CPU)."""
    from torchrl_playbook.data.collect import collect

    out = tmp_path_factory.mktemp("demos") / "PushCube-v1.h5"
    collect("PushCube-v1", 6, out, workers=1, seed=123)
    return out
