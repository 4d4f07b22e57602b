"""Progress lines with rate and ETA for long stages (stderr), and the same metrics as CSV
(`<log_dir>/<stage>.csv`) and TensorBoard scalars (`<log_dir>/tensorboard/`)."""
from __future__ import annotations

import csv
import io
import os
import sys
import time
from typing import Optional

from metadt_jax.core.io import storage_error, write_text


class Progress:
    def __init__(self, stage: str, total: int, unit: str = "steps", enabled: bool = True,
                 stream=None, log_dir: Optional[str] = None, resumed_at: int = 0):
        """`resumed_at`: units already done when this process took the stage over (a resumed
        run), which the rate and ETA leave out. The stage's CSV keeps only its rows up to
        `resumed_at`: rows logged after the restored state was saved, or by an earlier run
        that left no state at all, are logged again by this one."""
        self.stage, self.total, self.unit, self.enabled = stage, total, unit, enabled
        self.resumed_at = resumed_at
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.log_dir = log_dir
        self._writer = None
        if log_dir is not None:
            self._csv_path = os.path.join(log_dir, f"{stage}.csv")
            try:
                os.makedirs(log_dir, exist_ok=True)
                _keep_rows_up_to(self._csv_path, resumed_at)
                from tensorboardX import SummaryWriter
                self._writer = SummaryWriter(os.path.join(log_dir, "tensorboard"))
            except OSError as err:
                raise storage_error(log_dir, err) from None

    def update(self, done: int, **metrics) -> None:
        if self.log_dir is not None:
            self._log(done, metrics)
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        rate = (done - self.resumed_at) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        extra = "".join(f" {k} {v:.4g}" for k, v in metrics.items())
        print(f"[{self.stage}] {done}/{self.total} {self.unit} {100 * done / self.total:5.1f}% "
              f"{rate:.1f} {self.unit}/s ETA {eta:.0f}s{extra}", file=self.stream, flush=True)

    def _log(self, done: int, metrics: dict) -> None:
        """One CSV row and the TensorBoard scalars; a refused write (a full disk) is a
        StorageError naming the log folder."""
        try:
            new = not os.path.exists(self._csv_path)
            with open(self._csv_path, "a", newline="") as f:
                writer = csv.writer(f)
                if new:
                    writer.writerow([self.unit, "seconds", *metrics])
                writer.writerow([done, f"{time.perf_counter() - self.start:.3f}",
                                 *(f"{v:.6g}" for v in metrics.values())])
            for name, value in metrics.items():
                self._writer.add_scalar(f"{self.stage}/{name}", value, done)
            self._writer.flush()
        except OSError as err:
            raise storage_error(self.log_dir, err) from None

    def note(self, message: str) -> None:
        if self.enabled:
            print(f"[{self.stage}] {message}", file=self.stream, flush=True)


def _keep_rows_up_to(path: str, done: int) -> None:
    """Rewrites the CSV at `path` (atomically) without its rows past `done` units, and without
    a last row cut short by a killed process (no newline after it); removes it when no row is
    left."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        text = f.read()
    complete = text if text.endswith("\n") else text[:text.rfind("\n") + 1]
    header, *rows = list(csv.reader(io.StringIO(complete))) or [[]]
    kept = [row for row in rows if row and int(row[0]) <= done]
    if complete == text and len(kept) == len(rows):
        return
    if not kept:
        os.remove(path)
        return
    text = io.StringIO()
    csv.writer(text).writerows([header, *kept])
    write_text(path, text.getvalue())
