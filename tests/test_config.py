"""The command line and its configs: every model field reachable once, presets under flags, progress output."""
import dataclasses
import logging
import re

import pytest

from torchrl_playbook.config import PLAYBOOK_BC_PRESETS, PlaybookBCConfig, cli
from torchrl_playbook.modules import PlaybookConfig
from torchrl_playbook.objectives.playbook import PlaybookLossConfig
from torchrl_playbook.progress import Progress


def test_every_model_and_loss_field_is_one_flag(capsys):
    with pytest.raises(SystemExit):
        cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=["--help"])
    help_text = capsys.readouterr().out
    for cls in (PlaybookConfig, PlaybookLossConfig):
        for f in dataclasses.fields(cls):
            flag = f"--playbook.{f.name.replace('_', '-')}"
            if f.name in ("obs_dim", "action_dim"):  # sizes come from the data
                assert flag not in help_text
            else:
                assert len(re.findall(re.escape(flag) + r"(?![\w-])", help_text)) == 1, flag


def test_flags_reach_the_model_and_loss_configs():
    cfg = cli(PlaybookBCConfig, argv=["--playbook.ib-hidden", "8", "--playbook.min-scale", "0.05",
                                      "--playbook.vae-beta", "0.5", "--playbook.ib-negatives", "4",
                                      "--playbook.horizon", "5"])
    assert cfg.playbook.model.ib_hidden == 8 and cfg.playbook.model.min_scale == 0.05
    assert cfg.playbook.loss.vae_beta == 0.5 and cfg.playbook.loss.ib_negatives == 4
    assert cfg.playbook.horizon == 5


def test_presets_apply_under_the_flags():
    cfg = cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=["--preset", "paper", "--playbook.num-plays", "8"])
    assert cfg.playbook.steps == 300_000 and cfg.playbook.model.state_latent_dim == 64  # from the preset
    assert cfg.playbook.model.num_plays == 8  # the flag wins
    assert cfg.playbook.model.num_primitives == 16 and cfg.playbook.loss.c3 == 0.1  # the rest stays default
    assert cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=[]) == PlaybookBCConfig()


def test_progress_logs_lines_off_a_terminal(caplog, capsys):
    """Redirected output gets a line per tenth of the work, not a bar's redraws."""
    with caplog.at_level(logging.INFO, logger="torchrl_playbook"):
        bar = Progress(1000, "train", unit="step", interactive=False)
        for _ in range(1000):
            bar.update()
        bar.close()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 10 and lines[0].startswith("train: 100/1000 step (10%)") and "1000/1000" in lines[-1]
    assert capsys.readouterr().err == ""
    with caplog.at_level(logging.INFO, logger="torchrl_playbook"):
        caplog.clear()
        Progress(10, "quiet", enabled=False, interactive=False).update(10)
    assert not caplog.records
