"""Progress callbacks of the demo stages; the CLI layer draws them, the library only logs."""

from __future__ import annotations

import logging
from collections.abc import Callable

log = logging.getLogger(__name__)


class Hooks:
    """Progress callbacks; the default does nothing. `stage` returns an `advance(n)` function."""

    def stage(self, name: str, total: int | None = None) -> Callable[[int], None]:
        log.info("stage: %s", name)
        return lambda n=1: None

    def done(self, name: str, summary: str) -> None:
        log.info("%s: %s", name, summary)


def ticker(advance: Callable[[int], None]) -> Callable[[int], None]:
    """A progress callback that reports a running total (e.g. `generate_dataset`'s episodes written so far) and
    advances a stage by the new ones."""
    last = [0]

    def tick(n: int) -> None:
        advance(n - last[0])
        last[0] = n

    return tick
