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
