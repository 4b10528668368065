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
    main = PlaybookBCConfig().playbook  # the main job's narrow model, not the library's wider defaults
    assert main.model.primitive_hidden == 32 and main.loss.ib_negatives == 8
    assert PlaybookConfig().primitive_hidden == 64 and PlaybookLossConfig().ib_negatives == 32
    narrow = cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=["--preset", "narrow", "--playbook.steps", "30000"])
    assert narrow.playbook == dataclasses.replace(main, steps=30000)
    wide = cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=["--preset", "wide"]).playbook
    assert wide == dataclasses.replace(main, model=PlaybookConfig(), loss=PlaybookLossConfig())
    paper = cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=["--preset", "paper"]).playbook
    assert paper.model.primitive_hidden == 64 and paper.loss.ib_negatives == 32  # unchanged by the main job's switch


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


@pytest.mark.parametrize("argv, message", [
    (["--playbook.horizon", "0"], "--playbook.horizon must be an integer >= 1, got 0"),
    (["--playbook.num-plays", "0"], "--playbook.num-plays must be an integer >= 1, got 0"),
    (["--playbook.batch-size", "0"], "--playbook.batch-size must be an integer >= 1, got 0"),
    (["--playbook.steps", "-5"], "--playbook.steps must be an integer >= 1, got -5"),
    (["--playbook.lr", "0"], "--playbook.lr must be > 0, got 0.0"),
    (["--playbook.c3", "-0.1"], "--playbook.c3 must be >= 0, got -0.1"),
    (["--playbook.min-scale", "0"], "--playbook.min-scale must be > 0 and <= 1, got 0.0"),
    (["--playbook.reseed-until", "1.5"], "--playbook.reseed-until must be >= 0 and <= 1, got 1.5"),
    (["--playbook.fixed-one-hot"], "--playbook.num-plays must equal num_primitives=16 with fixed_one_hot"),
    (["--play-bc.steps", "0"], "--play-bc.steps must be an integer >= 1, got 0"),
    (["--play-bc.window-stride", "11"], "--play-bc.window-stride must be in 1..--playbook.horizon=10, got 11"),
    (["--eval.episodes", "0"], "--eval.episodes must be an integer >= 1, got 0"),
    (["--eval.seed", "-1"], "--eval.seed must be an integer >= 0 and <= 32948, got -1"),
    (["--eval.max-episode-steps", "0"], "--eval.max-episode-steps must be an integer >= 1 (or None), got 0"),
    (["--data.max-episodes-per-file", "0"], "--data.max-episodes-per-file must be an integer >= 1 (or None)"),
    (["--threads", "0"], "--threads must be an integer >= 1 (or None), got 0"),
])
def test_bad_values_fail_before_any_work_naming_the_flag(argv, message, capsys, tmp_path):
    """Every config field is checked when the config is read: exit status 2, one line naming the flag and
    the allowed range, nothing written."""
    with pytest.raises(SystemExit) as exit_:
        cli(PlaybookBCConfig, PLAYBOOK_BC_PRESETS, argv=argv + ["--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err, err
    assert err.count("\n") == 1 and not (tmp_path / "run").exists()


def test_configs_built_in_python_are_checked_too():
    from torchrl_playbook.baselines import BaselineConfig
    from torchrl_playbook.checks import FieldError
    from torchrl_playbook.config import EvalConfig, PlaybookTrainConfig, replace

    with pytest.raises(FieldError, match="PlaybookConfig.horizon must be an integer >= 1, got 0"):
        PlaybookConfig(horizon=0)
    with pytest.raises(FieldError, match="BaselineConfig.tau must be > 0 and <= 1, got 0"):
        BaselineConfig(tau=0)
    with pytest.raises(FieldError, match="EvalConfig.episodes"):
        replace(PlaybookBCConfig(), {"eval": {"episodes": 0}})
    assert PlaybookTrainConfig().steps == 10_000 and EvalConfig(seed=32948).seed == 32948
    from torchrl_playbook.config import DeltaTrainConfig, TTTrainConfig

    assert DeltaTrainConfig(pad_short=True).pad_short
    with pytest.raises(FieldError, match="TTTrainConfig.pad_short"):
        TTTrainConfig(pad_short=True)


def test_literal_fields_are_checked_from_their_types():
    """A field typed Literal (Optional, or a tuple of them) is refused outside its values by its type alone, in
    Python and in a nested replace; the classes write no check of their own for it."""
    from typing import Literal, Optional

    from torchrl_playbook.baselines import BaselineConfig
    from torchrl_playbook.checks import FieldError, run_checks
    from torchrl_playbook.config import LoggerConfig, PlanConfig, replace

    with pytest.raises(FieldError, match="LoggerConfig.backend must be 'csv', 'wandb' or 'tensorboard', got 'json'"):
        LoggerConfig(backend="json")
    with pytest.raises(FieldError, match="BaselineConfig.reward must be 'dense' or 'sparse', got 'shaped'"):
        BaselineConfig(reward="shaped")
    with pytest.raises(FieldError, match="PlanConfig.selectors entries must be .*'beam'.*, got 'bem'"):
        PlanConfig(selectors=("gcbc", "bem"))
    with pytest.raises(FieldError, match="PlaybookConfig.composite must be 'product' or 'mixture', got 'sum'"):
        replace(PlaybookBCConfig(), {"playbook": {"model": {"composite": "sum"}}})
    assert PlanConfig(selectors=("beam", "mcts")).selectors == ("beam", "mcts")

    @dataclasses.dataclass
    class Own:
        mode: Optional[Literal["a", "b"]] = None
        modes: tuple[Literal["x"], ...] = ()

        def __post_init__(self):
            run_checks(self)

    assert Own().mode is None and Own("b", ("x", "x")).modes == ("x", "x")
    with pytest.raises(FieldError, match="Own.mode must be 'a' or 'b' \\(or None\\), got 'c'"):
        Own("c")
    with pytest.raises(FieldError, match="Own.modes must be a sequence of 'x', got 'x'"):
        Own(modes="x")


@pytest.mark.parametrize("argv, message", [
    (["--task", "PushCube-v1", "--out", "x.h5", "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
    (["--task", "PushCube-v1", "--out", "x.h5", "--workers", "-1"], "--workers must be an integer >= 1 (or None)"),
    (["--task", "PushCube-v1", "--out", "x.h5", "--max-steps", "0"], "--max-steps must be an integer >= 1 (or None)"),
])
def test_generator_refuses_bad_values_before_starting(argv, message, capsys, tmp_path, monkeypatch):
    from torchrl_playbook.data import collect

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        collect.main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # no OUT.parts/ left behind


def test_every_import_in_the_readme_resolves():
    """The README's code shows the API; its import lines must name what the package exports."""
    import ast
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    imports = []
    for block in re.findall(r"```python\n(.*?)```", text, re.S):
        lines = block.splitlines()
        i = 0
        while i < len(lines):
            line = lines[i]
            if re.match(r"\s*(from \S+ )?import ", line):
                stmt = line
                while stmt.count("(") > stmt.count(")"):
                    i += 1
                    stmt += "\n" + lines[i]
                imports.append(stmt.strip())
            i += 1
    assert len(imports) >= 5
    for stmt in imports:
        ast.parse(stmt)
        exec(stmt, {})  # raises ImportError naming what is missing
