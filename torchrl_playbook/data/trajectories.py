"""ManiSkill's trajectory format: ``FILE.h5`` (one ``traj_<i>`` group per episode) plus ``FILE.json`` metadata.

Per episode of T steps: ``obs`` [T+1, D], ``actions`` [T, A], ``rewards`` [T], ``terminated`` / ``truncated`` /
``success`` [T]. The JSON holds ``env_info`` (``env_id``, ``env_kwargs`` with ``control_mode``,
``max_episode_steps``) and one entry per episode (``episode_id``, ``episode_seed``, ``reset_kwargs``,
``elapsed_steps``, ``info.success``). Files written here add per-episode ``strategy``, ``speed`` and ``noise``.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import h5py
import numpy as np

REQUIRED_KEYS = ("obs", "actions")


class TrajectoryFileError(ValueError):
    """A demonstration file is missing, corrupt or inconsistent; the message names the file and key."""


@dataclass
class Episode:
    """One demonstration, as arrays (see the module docstring for shapes)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    success: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode_id: int
    rewards_recorded: bool = True
    """False where the file has no ``rewards`` for the episode (``rewards`` is then its success)"""

    def __len__(self) -> int:
        return len(self.actions)


def json_path(h5_path: str | os.PathLike) -> Path:
    return Path(h5_path).with_suffix(".json")


def write_episode(h5: h5py.File, episode_id: int, ep: dict[str, np.ndarray], compression: str = "gzip") -> None:
    """Write one episode group ``traj_<episode_id>`` in ManiSkill's layout."""
    group = h5.create_group(f"traj_{episode_id}")
    # only the 2-D arrays are worth a compressed chunk; a chunk index costs more than a short 1-D array
    opts = dict(compression=compression, shuffle=True) if compression else {}
    group.create_dataset("obs", data=np.asarray(ep["obs"], np.float32), **opts)
    group.create_dataset("actions", data=np.asarray(ep["actions"], np.float32), **opts)
    group.create_dataset("rewards", data=np.asarray(ep["rewards"], np.float32))
    for key in ("terminated", "truncated", "success"):
        group.create_dataset(key, data=np.asarray(ep[key], bool))
    if "subtasks" in ep:  # PlayTable-v1: which sub-tasks hold after each step
        group.create_dataset("subtasks", data=np.asarray(ep["subtasks"], bool), **opts)


def create_file(path: str | os.PathLike) -> h5py.File:
    """A new trajectory file; the newest HDF5 layout keeps thousands of small groups compact."""
    return h5py.File(path, "w", libver="latest")


def read_metadata(h5_path: str | os.PathLike) -> dict:
    """The JSON beside an ``.h5`` file; ``{}`` when there is none."""
    path = json_path(h5_path)
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise TrajectoryFileError(f"{path}: not valid JSON ({err})") from err


def env_id_of(h5_path: str | os.PathLike, meta: Optional[dict] = None) -> Optional[str]:
    meta = read_metadata(h5_path) if meta is None else meta
    return meta.get("env_info", {}).get("env_id")


def check_metadata(h5_path: str | os.PathLike, meta: dict, *, control_mode: Optional[str] = None,
                   obs_mode: Optional[str] = None, is_known_task: Optional[Callable[[str], bool]] = None) -> str:
    """Check a file's JSON against what a run will do with it; returns the file's task (``env_info.env_id``).

    Raises :class:`TrajectoryFileError` naming the file and field when the JSON is missing or names no task, when
    ``is_known_task`` (e.g. ManiSkill's registry) does not know the task, or when the episodes were recorded in
    another control mode or observation mode than ``control_mode`` / ``obs_mode``.
    """
    path = json_path(h5_path)
    if not meta:
        raise TrajectoryFileError(f"{path}: missing; it names the task (env_info.env_id) and the control and "
                                  "observation modes the episodes were recorded in")
    env_info = meta.get("env_info", {})
    task = env_info.get("env_id")
    if not task:
        raise TrajectoryFileError(f"{path}: env_info.env_id is missing (the task the episodes were recorded in)")
    if is_known_task is not None and not is_known_task(task):
        raise TrajectoryFileError(f"{path}: env_info.env_id {task!r} is not a registered ManiSkill task")
    kwargs = env_info.get("env_kwargs", {})
    for key, wanted, run_does, convert, otherwise in (
        ("control_mode", control_mode, "acts in", f"-c {control_mode} -o state",
         ", or pass --data.ignore-control-mode to train on it as it is"),
        ("obs_mode", obs_mode, "observes", f"-o {obs_mode}", ""),
    ):
        recorded = kwargs.get(key)
        if wanted is not None and recorded is not None and recorded != wanted:
            raise TrajectoryFileError(
                f"{path}: env_info.env_kwargs.{key} is {recorded!r}, but the run {run_does} {wanted!r}; convert the "
                f"file with python -m mani_skill.trajectory.replay_trajectory --traj-path {h5_path} {convert} "
                f"--save-traj{otherwise}")
    return task


def _check_array(path, key, arr, shape_prefix=None):
    if shape_prefix is not None and arr.shape[: len(shape_prefix)] != tuple(shape_prefix):
        raise TrajectoryFileError(f"{path}: {key} has shape {arr.shape}, expected leading dims {tuple(shape_prefix)}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise TrajectoryFileError(f"{path}: {key} holds NaN or inf (first at index {bad})")


def iter_episodes(
    h5_path: str | os.PathLike,
    *,
    action_dim: Optional[int] = None,
    min_length: int = 1,
    drop_short: bool = False,
    dropped: Optional[list] = None,
) -> Iterator[Episode]:
    """Yield validated episodes of a ManiSkill trajectory file, in ``traj_<i>`` order.

    Raises :class:`TrajectoryFileError` naming the file and key on: a missing or unreadable file, a missing
    ``obs`` / ``actions`` dataset, an action dimension other than ``action_dim``, NaN/inf values, mismatched
    lengths, and episodes shorter than ``min_length`` steps (unless ``drop_short``, which skips them and appends
    their lengths to ``dropped`` when given).
    """
    path = Path(h5_path)
    if not path.exists():
        raise TrajectoryFileError(f"{path}: no such demonstration file")
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise TrajectoryFileError(f"{path}: not a readable HDF5 file ({err})") from err
    with h5:
        names = sorted((k for k in h5.keys() if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise TrajectoryFileError(f"{path}: no traj_<i> groups; is this a ManiSkill trajectory file?")
        for name in names:
            group = h5[name]
            where = f"{path}:{name}"
            for key in REQUIRED_KEYS:
                if key not in group:
                    raise TrajectoryFileError(f"{where}: missing key {key!r}")
            obs = group["obs"]
            if isinstance(obs, h5py.Group):
                raise TrajectoryFileError(
                    f"{where}/obs is a group (a dict observation); convert the file with obs_mode='state'"
                )
            try:
                obs = obs[()]
                actions = group["actions"][()]
            except OSError as err:
                raise TrajectoryFileError(f"{where}: corrupt data ({err})") from err
            T = len(actions)
            if actions.ndim != 2:
                raise TrajectoryFileError(f"{where}/actions has shape {actions.shape}, expected [T, A]")
            if action_dim is not None and actions.shape[1] != action_dim:
                raise TrajectoryFileError(
                    f"{where}/actions has dimension {actions.shape[1]}, but the run acts with {action_dim} (the "
                    "control mode the run acts in must give actions of that size; was the file recorded in another?)"
                )
            if obs.ndim != 2 or len(obs) != T + 1:
                raise TrajectoryFileError(f"{where}/obs has shape {obs.shape}, expected [T+1={T + 1}, D]")
            _check_array(where + "/obs", "obs", obs)
            _check_array(where + "/actions", "actions", actions)
            if T < min_length:
                if drop_short:
                    if dropped is not None:
                        dropped.append(T)
                    continue
                raise TrajectoryFileError(
                    f"{where}: episode has {T} steps, fewer than the window of {min_length}; "
                    "use a smaller window or drop_short=True"
                )

            def opt(key, dtype, default):
                if key not in group:
                    return default
                arr = group[key][()]
                _check_array(f"{where}/{key}", key, arr, (T,))
                return arr.astype(dtype)

            success = opt("success", bool, np.zeros(T, bool))
            yield Episode(
                obs=obs.astype(np.float32),
                actions=actions.astype(np.float32),
                rewards=opt("rewards", np.float32, success.astype(np.float32)),
                success=success,
                terminated=opt("terminated", bool, success.copy()),
                truncated=opt("truncated", bool, np.eye(1, T, T - 1, dtype=bool)[0]),
                episode_id=int(name.split("_")[1]),
                rewards_recorded="rewards" in group,
            )


def scan(h5_path: str | os.PathLike) -> tuple[int, int, int, int]:
    """(episodes, steps, obs_dim, action_dim) of a trajectory file, from dataset shapes only."""
    path = Path(h5_path)
    if not path.exists():
        raise TrajectoryFileError(f"{path}: no such demonstration file")
    try:
        with h5py.File(path, "r") as h5:
            names = [k for k in h5.keys() if k.startswith("traj_")]
            if not names:
                raise TrajectoryFileError(f"{path}: no traj_<i> groups; is this a ManiSkill trajectory file?")
            steps, obs_dim, act_dim = 0, 0, 0
            for name in names:
                for key in REQUIRED_KEYS:
                    if key not in h5[name]:
                        raise TrajectoryFileError(f"{path}:{name}: missing key {key!r}")
                if isinstance(h5[name]["obs"], h5py.Group):
                    raise TrajectoryFileError(f"{path}:{name}/obs is a group; convert with obs_mode='state'")
                steps += h5[name]["actions"].shape[0]
                obs_dim = max(obs_dim, h5[name]["obs"].shape[-1])
                act_dim = h5[name]["actions"].shape[-1]
            return len(names), steps, obs_dim, act_dim
    except OSError as err:
        raise TrajectoryFileError(f"{path}: not a readable HDF5 file ({err})") from err
