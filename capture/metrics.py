"""What a run measures, and the summary it returns.

Public objects
--------------
- :class:`Metrics` — time per step (``timed``), per frame and shot, trigger and event skews,
  counts (frames, reshoots, recovered downloads), the display's per-frame analysis
- :class:`RunSummary` — ``SessionRunner.run()``'s result (``--json`` prints ``to_dict()``)
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

#: where the time of a run goes (``RunSummary.timings_s``)
STEPS = ("exposure", "trigger", "event_wait", "download", "fsync", "journal", "analyze", "connect")


@dataclass
class Metrics:
    """Counters of one run (a resumed session starts them afresh)."""

    timings: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STEPS, 0.0))
    per_frame_s: list[float] = field(default_factory=list)
    per_shot_s: list[float] = field(default_factory=list)
    trigger_skew_us: list[float] = field(default_factory=list)
    event_skew_ms: list[float] = field(default_factory=list)
    analysis: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    frames_this_run: int = 0
    reshoots: int = 0
    recovered: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, step: str, seconds: float) -> None:
        """Add ``seconds`` to ``step`` (thread-safe: cameras download in parallel)."""
        with self._lock:
            self.timings[step] += seconds

    @contextmanager
    def timed(self, step: str) -> Iterator[None]:
        """Time the block under ``step``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(step, time.perf_counter() - t0)


@dataclass
class RunSummary:
    """What a run did (the session's state is in its journal; this is for the operator)."""

    session_dir: str
    complete: bool
    shots: int
    frames_planned: int
    frames_saved: int
    frames_this_run: int
    reshoots: int
    downloads_recovered: int
    timings_s: dict[str, float]
    per_frame_s: list[float]
    per_shot_s: list[float]
    trigger_skew_us: list[float]
    event_skew_ms: list[float]
    warnings: list[str]
    analysis: dict[str, dict[str, Any] | None] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def of(cls, m: Metrics, *, session_dir: str, complete: bool, shots: int,
           frames_planned: int, frames_saved: int, warnings: list[str]) -> RunSummary:
        """The summary of a run from its metrics and what the journal says."""
        return cls(session_dir=session_dir, complete=complete, shots=shots,
                   frames_planned=frames_planned, frames_saved=frames_saved,
                   frames_this_run=m.frames_this_run, reshoots=m.reshoots,
                   downloads_recovered=m.recovered, timings_s=dict(m.timings),
                   per_frame_s=list(m.per_frame_s), per_shot_s=list(m.per_shot_s),
                   trigger_skew_us=list(m.trigger_skew_us),
                   event_skew_ms=list(m.event_skew_ms), warnings=warnings,
                   analysis=dict(m.analysis))
