"""Writes that survive a kill, and reads that name the file when something else is there."""
import json
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import torch

from torchrl_playbook.io import UnreadableFileError, read_json

WRITER = r"""
import sys, numpy as np, torch
from torchrl_playbook.io import atomic_path, atomic_save, write_json
from torchrl_playbook.data.trajectories import create_file
out = sys.argv[1]
big = {"rows": list(range(200_000))}
print("ready", flush=True)
for i in range(10**6):
    write_json(dict(big, i=i), f"{out}/cell.json")
    atomic_save({"w": torch.full((300_000,), float(i))}, f"{out}/ckpt.pt")
    with atomic_path(f"{out}/demos.h5") as tmp, create_file(tmp) as h5:
        h5.create_dataset("x", data=np.full(300_000, i, np.float32))
    if i == 0:
        print("wrote", flush=True)
"""


@pytest.mark.parametrize("delay", [0.3, 0.7, 1.3])
def test_a_kill_during_writes_leaves_every_file_whole_or_absent(tmp_path, delay):
    """SIGKILL a process that keeps rewriting a JSON, a checkpoint and an HDF5 file, after its first whole round:
    each destination is a complete version (never a torn one); only `name.tmp.ext` files may be left over."""
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    assert proc.stdout.readline().strip() == "wrote"  # one whole round on disk: every check below has a file
    time.sleep(delay)  # then killed somewhere inside a later round
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(json.loads((tmp_path / "cell.json").read_text())["rows"]) == 200_000
    w = torch.load(tmp_path / "ckpt.pt", weights_only=True)["w"]
    assert w.shape == (300_000,) and (w == w[0]).all()
    with h5py.File(tmp_path / "demos.h5", "r") as h5:
        x = h5["x"][()]
    assert x.shape == (300_000,) and np.all(x == x[0])
    leftovers = {p.name for p in tmp_path.iterdir()} - {"cell.json", "ckpt.pt", "demos.h5"}
    assert leftovers <= {"cell.tmp.json", "ckpt.tmp.pt", "demos.tmp.h5"}


def test_an_unreadable_file_names_itself_and_the_way_out(tmp_path):
    (tmp_path / "cell.json").write_text('{"task": "PushCube-v1", "episo')
    with pytest.raises(UnreadableFileError, match=r"cell.json: not readable JSON .*; delete it to recompute it"):
        read_json(tmp_path / "cell.json")


def test_a_temporary_left_by_a_kill_is_not_read_as_a_result(tmp_path):
    """A kill during a write can leave ``name.tmp.json`` behind; the tables read only the files written whole."""
    from torchrl_playbook.benchmarking.table18 import finished_cells
    from torchrl_playbook.io import temporary_path, write_json, written

    write_json({"success_once": 0.5}, tmp_path / "cells" / "bc__PushCube-v1__0.json")
    temporary_path(tmp_path / "cells" / "bc__PushCube-v1__1.json").write_text('{"success_on')
    assert [p.name for p in written(tmp_path / "cells", "*.json")] == ["bc__PushCube-v1__0.json"]
    assert list(finished_cells(tmp_path)) == [("bc", "PushCube-v1", 0)]
