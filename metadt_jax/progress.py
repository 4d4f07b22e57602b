"""Progress lines with rate and ETA for long stages (printed to stderr)."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, stage: str, total: int, unit: str = "steps", enabled: bool = True,
                 stream=None):
        self.stage, self.total, self.unit, self.enabled = stage, total, unit, enabled
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()

    def update(self, done: int, **metrics) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        extra = "".join(f" {k} {v:.4g}" for k, v in metrics.items())
        print(f"[{self.stage}] {done}/{self.total} {self.unit} {100 * done / self.total:5.1f}% "
              f"{rate:.1f} {self.unit}/s ETA {eta:.0f}s{extra}", file=self.stream, flush=True)

    def note(self, message: str) -> None:
        if self.enabled:
            print(f"[{self.stage}] {message}", file=self.stream, flush=True)
