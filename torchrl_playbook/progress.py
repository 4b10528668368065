"""Progress of long work: a tqdm bar on a terminal, a log line every tenth of the way otherwise.

Redirected to a file, a bar's redraws are nearly all of a log (a 10,000-step run wrote 0.34 MB of them).
"""
from __future__ import annotations

import logging
import sys
import time

from tqdm.auto import tqdm

logger = logging.getLogger("torchrl_playbook")


class Progress:
    """``update`` / ``set_postfix`` / ``close`` like tqdm; ``enabled=False`` shows nothing."""

    def __init__(self, total: int, desc: str, *, initial: int = 0, unit: str = "it", enabled: bool = True,
                 interactive: bool | None = None):
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        interactive = sys.stderr.isatty() if interactive is None else interactive
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=False, dynamic_ncols=True) \
            if enabled and interactive else None
        self.log = enabled and not interactive
        self.postfix: dict = {}
        self._every = max(1, total // 10)
        self._t0, self._n0 = time.time(), initial

    def set_postfix(self, **values) -> None:
        self.postfix = values
        if self.bar is not None:
            self.bar.set_postfix(values, refresh=False)

    def set(self, n: int) -> None:
        """Jump to ``n`` done (for work that finishes out of order)."""
        self.update(n - self.n)

    def update(self, k: int = 1) -> None:
        before, self.n = self.n, self.n + k
        if self.bar is not None:
            self.bar.update(k)
        elif self.log and k > 0 and (self.n // self._every > before // self._every or self.n >= self.total):
            rate = (self.n - self._n0) / max(time.time() - self._t0, 1e-9)
            extra = "".join(f", {k}={v}" for k, v in self.postfix.items())
            logger.info("%s: %d/%d %s (%.0f%%), %.1f %s/s%s", self.desc, self.n, self.total, self.unit,
                        100 * self.n / max(self.total, 1), rate, self.unit, extra)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
