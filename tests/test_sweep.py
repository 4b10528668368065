"""A sweep on local Ray Tune: two real trials of the main recipe (smoke-sized), then a resume that reruns none."""
import csv
import json
from pathlib import Path

import pytest

from torchrl_playbook.benchmarking import sweep
from torchrl_playbook.checks import FieldError


def test_grid_names_every_combination_and_refuses_bad_items():
    cfg = sweep.SweepConfig(grid=("playbook.horizon=5,10", "playbook.c3=0,0.1"), seeds=(0, 1))
    names = [t["name"] for t in sweep.trials(cfg)]
    assert len(names) == len(set(names)) == 8 and "playbook.horizon=5__playbook.c3=0.1__seed=1" in names
    assert sweep._flag_args("eval.no-video") == ["--eval.no-video"]
    assert sweep._flag_args("preset=smoke") == ["--preset", "smoke"]
    assert sweep._flag_args("data.files=a.h5 b.h5") == ["--data.files", "a.h5", "b.h5"]
    with pytest.raises(ValueError, match="FLAG=V1,V2"):
        sweep.SweepConfig(grid=("playbook.horizon=",))
    # what the sweep sets for every trial is not swept or fixed: the trials' seeds and threads would be another's
    with pytest.raises(FieldError, match="grid 'seed' is the sweep's own \\(--seeds\\)"):
        sweep.SweepConfig(grid=("seed=0,1",))
    with pytest.raises(FieldError, match="fixed 'threads' is the sweep's own \\(--cpus-per-trial\\)"):
        sweep.SweepConfig(fixed=("threads=4",))
    with pytest.raises(FieldError, match="'eval.seed'"):
        sweep.SweepConfig(fixed=("eval.seed=3",))


@pytest.mark.slow
def test_two_trial_sweep_runs_on_local_ray_and_resumes(tmp_path):
    argv = ["--grid", "play-bc.steps=20,40", "--seeds", "0", "--fixed", "preset=smoke", "eval.episodes=1",
            "eval.no-video", "playbook.steps=20", "--out", str(tmp_path), "--cpus", "2"]
    sweep.main(argv)
    trials = sorted(p.name for p in (tmp_path / "trials").iterdir())
    assert trials == ["play-bc.steps=20__seed=0", "play-bc.steps=40__seed=0"]
    for name in trials:
        result = json.loads((tmp_path / "trials" / name / "trial.json").read_text())
        assert set(result["tasks"]) == {"PushCube-v1", "LiftPegUpright-v1"}
        assert all(r["episodes"] == 1 for r in result["tasks"].values())
        config = json.loads((tmp_path / "trials" / name / "config.json").read_text())
        assert config["play_bc"]["steps"] == int(name.split("__")[0].split("=")[1])  # the swept value reached it
        assert config["run"]["threads"] == 1  # one thread per trial
    with open(tmp_path / "sweep.csv") as f:
        assert len(list(csv.DictReader(f))) == 4  # 2 trials x 2 tasks
    assert (tmp_path / "sweep_play-bc.steps.png").stat().st_size > 0
    stamps = {n: (tmp_path / "trials" / n / "trial.json").stat().st_mtime_ns for n in trials}
    sweep.main(argv)  # a finished trial is never rerun
    assert {n: (tmp_path / "trials" / n / "trial.json").stat().st_mtime_ns for n in trials} == stamps
    assert "n=1" in (tmp_path / "sweep.md").read_text()
    with pytest.raises(ValueError, match="was run with other flags"):  # the same --out under other fixed flags
        sweep.main([a if a != "eval.episodes=1" else "eval.episodes=2" for a in argv])
    # the finished trials' flags still give the config they recorded; then a recipe default is made to differ from
    # a record (the record edited, as a default changed since the trial ran would leave it): a new trial beside
    # them is refused, naming the field, before anything runs
    cfg = sweep.SweepConfig(grid=("play-bc.steps=20,40",), seeds=(0,), fixed=tuple(argv[5:9]), out=str(tmp_path))
    sweep.check_defaults_unchanged(sweep.trials(cfg), cfg, tmp_path)
    path = tmp_path / "trials" / trials[1] / "config.json"
    record = json.loads(path.read_text())
    record["playbook"]["model"]["primitive_hidden"] += 1
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"--playbook\.primitive-hidden: \d+ -> \d+.*another --out"):
        sweep.main([*argv[:3], "0", "1", *argv[4:]])
    assert not any("seed=1" in p.name for p in (tmp_path / "trials").iterdir())
    # a trial that fails (its recipe refuses play-bc.steps=0) fails the sweep, after the others' table is written
    failing = tmp_path / "failing"
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--grid", "play-bc.steps=0,20", *argv[2:-4], "--out", str(failing), "--cpus", "2"])
    assert stop.value.code == 1 and "n=1" in (failing / "sweep.md").read_text()
    assert not (failing / "trials" / "play-bc.steps=0__seed=0" / "trial.json").exists()
    with pytest.raises(FieldError, match="SweepConfig.recipe must be recipes/maniskill_bc.py"):
        sweep.SweepConfig(recipe="recipes/maniskill_plan.py")


@pytest.mark.slow
def test_table18_cells_run_as_a_sweep_on_local_ray_and_resume(tmp_path, monkeypatch):
    """Two BC cells (two seeds) as two Tune trials into the usual cell cache; a second run trains nothing. The
    output folder is given relative to the working directory, which Tune changes in its trials."""
    from torchrl_playbook.benchmarking import table18

    data_dir = str(Path(__file__).resolve().parents[1] / "datasets")
    monkeypatch.chdir(tmp_path)
    argv = ["--ray", "--cpus", "2", "--methods", "bc", "--tasks", "PushCube-v1", "--seeds", "0", "1",
            "--episodes", "1", "--baseline.steps", "20", "--max-episodes-per-file", "20", "--out", "out",
            "--data-dir", data_dir, "--no-progress"]
    table18.main(argv)
    tmp_path = tmp_path / "out"
    cells = sorted(p.name for p in (tmp_path / "cells").iterdir())
    assert cells == ["bc__PushCube-v1__0.json", "bc__PushCube-v1__1.json"]
    for seed in (0, 1):
        cell = json.loads((tmp_path / "cells" / f"bc__PushCube-v1__{seed}.json").read_text())
        assert cell["train_seed"] == seed and cell["episodes"] == 1
    assert (tmp_path / "ray" / "tune").is_dir()  # they ran as Tune trials
    stamps = {c: (tmp_path / "cells" / c).stat().st_mtime_ns for c in cells}
    assert table18.cell_jobs(table18.Table18Config(methods=("bc",), tasks=("PushCube-v1",), seeds=(0, 1)),
                             tmp_path) == []
    table18.main(argv)
    assert {c: (tmp_path / "cells" / c).stat().st_mtime_ns for c in cells} == stamps
    assert "n=2" in (tmp_path / "table18.md").read_text()


def test_table18_cells_added_later_keep_the_folders_matched_size(tmp_path):
    """A folder's cells_config.json holds the parameter count its baselines were matched to; cells added later for
    one task take it, not the count of a playbook built on that task's smaller states."""
    from torchrl_playbook.benchmarking import table18

    assert table18.folder_match_params(tmp_path) is None
    (tmp_path / "cells_config.json").write_text(json.dumps({"match_params": 565811}))
    assert table18.folder_match_params(tmp_path) == 565811
