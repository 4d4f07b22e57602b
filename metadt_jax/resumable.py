"""A chunked training loop that survives being killed: the whole carry (training state and
whatever the stage accumulates, all fixed-shape arrays) is saved to a partial checkpoint at
intervals, and a restart with the same config continues from the last save. Chunk boundaries
do not depend on when saves happen, so a resumed run ends bit-identical to an uninterrupted one
(on CPU)."""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Optional

from metadt_jax.checkpoint import load_partial, save_tree
from metadt_jax.progress import Progress

# advance(carry, done, n) -> (carry, metrics for the progress line)
Advance = Callable[[Any, int, int], tuple]


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """How a long stage reports and protects itself."""
    partial_dir: Optional[str] = None   # where its state is saved; None: not resumable
    config_hash: str = ""               # a partial state of another config is refused
    checkpoint_every_s: float = 30.0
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
    bar = Progress(stage, total, unit, opts.progress, log_dir=opts.log_dir)
    if done:
        bar.note(f"resuming at {done}/{total} {unit} from {partial_dir}")
    last_save = time.perf_counter()
    while done < total:
        n = min(chunk, total - done)
        carry, metrics = advance(carry, done, n)
        done += n
        bar.update(done, **metrics)
        if (partial_dir is not None and done < total
                and time.perf_counter() - last_save >= opts.checkpoint_every_s):
            save_tree(partial_dir, carry, {"config_hash": config_hash, "done": done})
            last_save = time.perf_counter()
    return carry
