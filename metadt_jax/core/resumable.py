"""A chunked training loop that survives being killed: the whole carry (training state and
whatever the stage accumulates, all fixed-shape arrays) is saved to a partial checkpoint at
intervals, and a restart with the same config continues from the last save. SIGTERM (a
scheduler's preemption, `timeout`) ends the loop after the chunk in flight with one more save,
so nothing done before the signal is lost. Chunk boundaries do not depend on when saves happen,
so a resumed run ends bit-identical to an uninterrupted one (on CPU)."""
from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from typing import Any, Callable, Optional

from metadt_jax.core.checkpoint import load_partial, save_tree
from metadt_jax.core.progress import Progress

# advance(carry, done, n) -> (carry, metrics for the progress line)
Advance = Callable[[Any, int, int], tuple]

# A save of a large carry takes seconds (SAC's replay buffers: 4.7 GB for 50 Cheetah-Vel tasks
# at 500k steps), so the next save also waits this many times as long as the last one took:
# saving then costs at most 1 / (1 + ratio) = 10% of a stage's wall time.
SAVE_WAIT_RATIO = 9.0


def save_due(seconds_since_save: float, last_save_seconds: float, every_s: float) -> bool:
    return seconds_since_save >= max(every_s, SAVE_WAIT_RATIO * last_save_seconds)


class Terminated(KeyboardInterrupt):
    """A stage stopped by SIGTERM after saving its state (the CLI reports it as an
    interruption, exit code 130)."""


@contextlib.contextmanager
def _sigterm_noted():
    """Yields a function telling whether SIGTERM arrived; the previous handler comes back
    after. Signals reach only the main thread: elsewhere SIGTERM keeps its own handling."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    received = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: received.append(signum))
    try:
        yield lambda: bool(received)
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """How a long stage reports and protects itself."""
    partial_dir: Optional[str] = None   # where its state is saved; None: not resumable
    config_hash: str = ""               # a partial state of another config is refused
    checkpoint_every_s: float = 30.0    # at least; see SAVE_WAIT_RATIO
    progress: bool = True               # progress lines on stderr
    log_dir: Optional[str] = None       # CSV and TensorBoard logs of the metrics


def run_resumable(stage: str, total: int, chunk: int, carry, advance: Advance,
                  opts: LoopOptions = LoopOptions(), unit: str = "steps"):
    partial_dir, config_hash = opts.partial_dir, opts.config_hash
    done = 0
    if partial_dir is not None:
        restored = load_partial(partial_dir, carry, config_hash)
        if restored is not None:
            carry, meta = restored
            done = int(meta["done"])
    bar = Progress(stage, total, unit, opts.progress, log_dir=opts.log_dir, resumed_at=done)
    if done:
        bar.note(f"resuming at {done}/{total} {unit} from {partial_dir}")
    last_save, save_seconds = time.perf_counter(), 0.0
    with _sigterm_noted() as terminated:
        while done < total:
            n = min(chunk, total - done)
            carry, metrics = advance(carry, done, n)
            done += n
            bar.update(done, **metrics)
            # After SIGTERM the state is saved even when the stage has just finished (a
            # restart then skips straight to the stage's end).
            stop = terminated()
            if partial_dir is not None and (stop or done < total and save_due(
                    time.perf_counter() - last_save, save_seconds, opts.checkpoint_every_s)):
                started = time.perf_counter()
                save_tree(partial_dir, carry, {"config_hash": config_hash, "done": done})
                last_save = time.perf_counter()
                save_seconds = last_save - started
            if stop:
                raise Terminated(f"{stage} stopped by SIGTERM at {done}/{total} {unit}" +
                                 (f"; state saved to {partial_dir}" if partial_dir else ""))
    return carry
