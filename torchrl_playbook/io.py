"""Writes that survive a kill: every file is written beside its destination and moved over it in one step."""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import torch


def temporary_path(path: str | os.PathLike) -> Path:
    """Where :func:`atomic_path` writes ``path`` first: ``name.tmp.ext`` beside it (resume code skips these)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.tmp{path.suffix}")


def written(folder: str | os.PathLike, pattern: str) -> list[Path]:
    """``sorted(folder.glob(pattern))`` without the temporaries of :func:`atomic_path` (a kill during a write can
    leave one behind): the files written whole."""
    return sorted(p for p in Path(folder).glob(pattern) if Path(p.stem).suffix != ".tmp")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block ends without an error, it replaces ``path``.

    A kill at any moment leaves ``path`` either as it was or whole, never half-written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def write_text(text: str, path: str | os.PathLike) -> None:
    """A text file through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(obj, path: str | os.PathLike, indent: int | None = None) -> None:
    """JSON through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=indent))


class UnreadableFileError(ValueError):
    """A file this project wrote and reads back does not parse (it was edited, or not written by us)."""


def read_json(path: str | os.PathLike, recover: str = "delete it to recompute it"):
    """JSON written by :func:`write_json`; a file that does not parse raises :class:`UnreadableFileError` naming
    it and ``recover``, what to do about it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise UnreadableFileError(f"{path}: not readable JSON ({err}); {recover}") from err


class ConfigMismatchError(ValueError):
    """A folder holds work done under another config than the one asked for."""


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(flatten(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


_ABSENT = object()  # a field one of two configs lacks: unequal to any value


def config_differences(old: dict, new: dict, ignore: tuple[str, ...] = (), defaults: Optional[dict] = None,
                       canonical: Optional[Callable[[str, Any], Any]] = None) -> list[str]:
    """Dotted names of the fields where two (nested) configs differ, e.g. ``["playbook.steps"]``;
    fields under a name in ``ignore`` are left out, at any depth (``"run"`` ignores ``run.*`` and ``plan.run.*``,
    ``"run.force"`` both ``run.force`` and ``plan.run.force``). With ``defaults`` (a config of every field's
    default), a field the old config lacks counts as changed only where the new value is not its default: a
    field added to the code later does not make earlier run folders stale. With ``canonical`` (dotted field,
    value) -> value, values are compared in that form (e.g. file paths resolved)."""
    old, new = flatten(json.loads(json.dumps(old))), flatten(json.loads(json.dumps(new)))
    default = flatten(json.loads(json.dumps(defaults))) if defaults is not None else {}
    skip = lambda k: any(f".{i}." in f".{k}." for i in ignore)  # noqa: E731
    form = (lambda k, v: v) if canonical is None else canonical  # noqa: E731
    added = lambda k: k not in old and k in default and k in new and form(k, new[k]) == form(k, default[k])  # noqa: E731
    value = lambda config, k: form(k, config[k]) if k in config else _ABSENT  # noqa: E731
    return sorted(k for k in set(old) | set(new) if not skip(k) and not added(k) and value(old, k) != value(new, k))


def compare_config(path: str | os.PathLike, config: dict, *, ignore: tuple[str, ...] = (), force: bool = False,
                   hint: str = "start a new folder, or pass --force to resume under the new config",
                   name_of: Callable[[str], str] = str, defaults: Optional[dict] = None,
                   canonical: Optional[Callable[[str, Any], Any]] = None) -> Optional[tuple[list[str], dict]]:
    """Compare ``config`` with the one recorded at ``path`` (a ``config.json``): None when nothing is recorded,
    else ``(changed fields, recorded config)``; ``canonical`` as in :func:`config_differences`.

    Raises:
        ConfigMismatchError: naming the fields that differ (outside ``ignore``; ``name_of`` turns a dotted field
            into the name the user knows, e.g. its flag), unless ``force``.
    """
    path = Path(path)
    if not path.exists():
        return None
    recorded = read_json(path, "delete it (or pass --force) to record this run's config again")
    changed = config_differences(recorded, config, ignore, defaults, canonical)
    if changed and not force:
        old, new = flatten(recorded), flatten(json.loads(json.dumps(config)))
        detail = ", ".join(f"{name_of(k)}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}" for k in changed)
        raise ConfigMismatchError(f"{path.parent} holds work done under another config ({detail}); {hint}")
    return changed, recorded


def check_config(path: str | os.PathLike, config: dict, **kwargs) -> None:
    """:func:`compare_config`, then record ``config`` at ``path`` unless the same one is recorded there."""
    compared = compare_config(path, config, **kwargs)
    if compared is None or compared[0]:
        write_json(config, path, indent=1)
