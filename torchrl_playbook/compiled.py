"""``torch.compile`` with a fallback: a function compiled when it can be, run eagerly when compiling fails."""
from __future__ import annotations

import logging
from typing import Callable

import torch

logger = logging.getLogger(__name__)


class CompiledOrEager:
    """``fn`` under ``torch.compile``; if compiling it or running the compiled version raises, one warning is
    logged and ``fn`` itself runs from then on (a CPU without a working C++ toolchain, an unsupported op, an old
    torch). Compilation is lazy: it happens on the first call, with that call's shapes.

    The fallback covers the forward. A backward graph fails at ``loss.backward()``, outside this call, and is
    not caught.
    """

    def __init__(self, fn: Callable, **compile_kwargs):
        self.fn, self.compile_kwargs = fn, compile_kwargs
        self.compiled = torch.compile(fn, **compile_kwargs)
        self.failed: Exception | None = None

    # the compiled function closes over ``fn`` as it was: a copy (deepcopy, pickle) compiles its own ``fn`` again
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["compiled"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.compiled = torch.compile(self.fn, **self.compile_kwargs)

    def __call__(self, *args, **kwargs):
        if self.failed is None:
            try:
                return self.compiled(*args, **kwargs)
            except Exception as e:  # noqa: BLE001 -- any backend failure falls back; a real error recurs below
                self.failed = e
                logger.warning("torch.compile of %s failed (%s: %s); running it eagerly",
                               getattr(self.fn, "__qualname__", self.fn), type(e).__name__, str(e).splitlines()[0])
        return self.fn(*args, **kwargs)
