"""Memory of loading many demonstrations into the on-disk replay buffer, against the size of the data.

    python benchmarks/load_memory.py --episodes 10000

Builds a ManiSkill-format file of ``--episodes`` episodes by repeating the shipped PushCube-v1 demonstrations
(same shapes and dtypes), then loads it with ``load_demonstrations`` while a sampler thread records the
process's anonymous resident memory (heap: what loading holds in RAM; the memory-mapped storage is file-backed
page cache the kernel can drop). Prints the data's in-memory size, the peak anonymous-memory growth and the
load time.
"""
from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch  # noqa: F401  (imported before measuring)

from torchrl_playbook.config import cli
from torchrl_playbook.data import iter_episodes, load_demonstrations
from torchrl_playbook.data.trajectories import create_file, write_episode

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class LoadMemoryConfig:
    """How much data to load."""

    episodes: int = 10_000
    """episodes of the file that is loaded"""
    source: str = str(ROOT / "datasets" / "PushCube-v1.h5")
    """demonstrations repeated to make it"""


def rss_kib(field: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def main(argv=None) -> None:
    cfg = cli(LoadMemoryConfig, argv=argv, description=__doc__.split("\n\n")[0])
    tmp = Path(tempfile.mkdtemp(prefix="load_memory_"))
    src = list(iter_episodes(cfg.source))
    path = tmp / "big.h5"
    with create_file(path) as h5:
        for i in range(cfg.episodes):
            ep = src[i % len(src)]
            write_episode(h5, i, dict(obs=ep.obs, actions=ep.actions, rewards=ep.rewards, terminated=ep.terminated,
                                      truncated=ep.truncated, success=ep.success))
    del src
    steps = sum(len(ep) for ep in iter_episodes(path))
    obs_dim = 35
    # what the storage holds per step: observation and next observation (float32), action (7 float32),
    # reward (float32), 4 flags (bool), episode / task / step_count (int64)
    data_bytes = steps * (2 * obs_dim * 4 + 7 * 4 + 4 + 4 + 3 * 8)

    peak = [rss_kib("RssAnon")]
    base = peak[0]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], rss_kib("RssAnon"))
            time.sleep(0.02)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    t = time.time()
    demos = load_demonstrations(path, scratch_dir=tmp / "rb")
    elapsed = time.time() - t
    stop.set()
    thread.join()
    print(f"episodes {demos.num_episodes}, steps {demos.num_steps}, file {path.stat().st_size / 2**20:.1f} MiB")
    print(f"data in the storage: {data_bytes / 2**20:.1f} MiB")
    print(f"peak anonymous memory growth while loading: {(peak[0] - base) / 1024:.1f} MiB "
          f"({(peak[0] - base) * 1024 / data_bytes:.2f} x the data)")
    print(f"load time: {elapsed:.1f} s")


if __name__ == "__main__":
    main()
