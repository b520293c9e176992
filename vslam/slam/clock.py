"""Where a frame's time goes: named stages timed on the tracking thread, for the log of slow frames."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class StageClock:
    """Seconds spent per named stage of one frame (a stage entered twice adds up)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        """Stage name -> seconds, in the order the stages were first entered."""

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as stage ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    def add(self, name: str, seconds: float) -> None:
        """Count ``seconds`` timed elsewhere as stage ``name``."""
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds

    def total(self) -> float:
        """Seconds of all stages."""
        return sum(self.seconds.values())

    def describe(self) -> str:
        """``"extract 12.3 ms, motion model 4.0 ms, ..."``, largest first."""
        ranked = sorted(self.seconds.items(), key=lambda kv: -kv[1])
        return ", ".join(f"{name} {1000 * s:.1f} ms" for name, s in ranked)
