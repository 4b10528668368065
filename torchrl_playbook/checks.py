"""Field checks of config dataclasses: a bad value fails when the config is built, before any file is written or
any work starts, whether it comes from a recipe's command line, a benchmark, a sweep or Python.

A config class defines ``check(self)`` (calls of :func:`check_range` and plain ``raise FieldError``) and calls
:func:`run_checks` from ``__post_init__``. Fields typed ``Literal[...]`` (also ``Optional[Literal[...]]`` and
``tuple[Literal[...], ...]``) are checked from their type, before ``check``: a class writes no check for them. Built in Python, a bad field raises :class:`FieldError` naming
``Class.field``; read by :func:`torchrl_playbook.config.cli`, the checks run once the whole config is read, and
the error names the flag (``--playbook.horizon must be >= 1, got 0``), with exit status 2.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import math
import types
import typing
from typing import Iterator, Optional

_deferred = contextvars.ContextVar("torchrl_playbook_checks_deferred", default=False)


class FieldError(ValueError):
    """A config field out of its allowed range; ``field`` is its name in its own config class."""

    def __init__(self, cfg, field: str, message: str):
        self.config_type, self.field, self.message = type(cfg).__name__, field, message
        super().__init__(f"{self.config_type}.{field} {message}")


def check_range(cfg, name: str, lo: Optional[float] = None, hi: Optional[float] = None, *,
                lo_open: bool = False, optional: bool = False, integer: bool = False) -> None:
    """``cfg.<name>`` must lie in [lo, hi] (``(lo, hi]`` with ``lo_open``); ``optional`` lets None through."""
    value = getattr(cfg, name)
    if value is None and optional:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value)
    ok = ok and (isinstance(value, int) or not integer)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        low = "" if lo is None else (f"> {lo}" if lo_open else f">= {lo}")
        high = "" if hi is None else f"<= {hi}"
        allowed = " and ".join(x for x in (low, high) if x) or "a number"
        allowed = ("an integer " if integer else "") + allowed + (" (or None)" if optional else "")
        raise FieldError(cfg, name, f"must be {allowed}, got {value!r}")


def positive(cfg, *names: str, optional: bool = False) -> None:
    """Each of ``names`` is an integer >= 1 (a count or a size)."""
    for name in names:
        check_range(cfg, name, 1, optional=optional, integer=True)


@functools.lru_cache(maxsize=None)
def _literal_fields(cls) -> tuple[tuple[str, tuple, bool, bool], ...]:
    """(name, allowed values, None allowed, a tuple of them) of each ``Literal``-typed field of dataclass ``cls``."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint, optional, many = hints.get(f.name), False, False
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin in (typing.Union, types.UnionType) and type(None) in args and len(args) == 2:
            hint = next(a for a in args if a is not type(None))
            optional, origin, args = True, typing.get_origin(hint), typing.get_args(hint)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            hint, many = args[0], True
            origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin is typing.Literal:
            out.append((f.name, args, optional, many))
    return tuple(out)


def _one_of(values: tuple) -> str:
    names = [repr(v) for v in values]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def check_literals(cfg) -> None:
    """Each ``Literal``-typed field of ``cfg`` holds one of its type's values."""
    for name, allowed, optional, many in _literal_fields(type(cfg)):
        value = getattr(cfg, name)
        if value is None and optional:
            continue
        if many:
            if not isinstance(value, (tuple, list)):
                raise FieldError(cfg, name, f"must be a sequence of {_one_of(allowed)}, got {value!r}")
            bad = [v for v in value if v not in allowed]
            if bad:
                raise FieldError(cfg, name, f"entries must be {_one_of(allowed)}, got {bad[0]!r}")
        elif value not in allowed:
            extra = " (or None)" if optional else ""
            raise FieldError(cfg, name, f"must be {_one_of(allowed)}{extra}, got {value!r}")


def _check(cfg) -> None:
    check_literals(cfg)
    if hasattr(cfg, "check"):
        cfg.check()


def run_checks(cfg) -> None:
    """Check ``cfg`` (its ``Literal`` fields, then ``cfg.check()``), unless :func:`deferred` is in force (then the
    caller checks the whole tree)."""
    if not _deferred.get():
        _check(cfg)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Build configs without checking them (a command-line reader builds partial ones on the way)."""
    token = _deferred.set(True)
    try:
        yield
    finally:
        _deferred.reset(token)


def _flat(cls, name: str) -> bool:
    """Whether field ``name`` of ``cls`` is embedded without a flag prefix (``tyro.conf.arg(name="")``)."""
    hint = typing.get_type_hints(cls, include_extras=True).get(name)
    return any(getattr(m, "name", None) == "" for m in getattr(hint, "__metadata__", ()))


def flag_name(cfg, path: str) -> str:
    """The command-line flag of the dotted config path ``path`` of ``cfg`` (``playbook.model.horizon`` ->
    ``--playbook.horizon``); a path into a plain dict is returned as it is."""
    if not dataclasses.is_dataclass(cfg):
        return path
    parts, flag, node = path.split("."), [], cfg
    for i, part in enumerate(parts):
        if dataclasses.is_dataclass(node) and not _flat(type(node), part) or not dataclasses.is_dataclass(node):
            flag.append(part)
        node = getattr(node, part, None) if dataclasses.is_dataclass(node) else None
    return "--" + ".".join(flag).replace("_", "-")


def check_tree(cfg, prefix: str = "") -> None:
    """Check ``cfg`` and every config inside it; a :class:`FieldError` is raised again as a ``ValueError`` whose
    message names the field's flag (``--playbook.horizon``)."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            check_tree(value, prefix if _flat(type(cfg), f.name) else f"{prefix}{f.name}.")
    try:
        _check(cfg)
    except FieldError as e:
        raise ValueError(f"--{prefix}{e.field}".replace("_", "-") + f" {e.message}") from None
