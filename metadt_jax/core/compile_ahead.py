"""Programs compiled on a background thread while the device runs the stages before them. A
later stage's program needs only the shapes of its inputs, which are known before the inputs
exist, and compiling one takes tens of seconds (docs/performance.md) in which the host's cores
sat idle while the device trained the stage before.

Once a `compile_ahead` future is done, calling the same jitted function with inputs of those
shapes runs the compiled program: JAX keeps it in its in-memory cache. Wait for the future
before that call, since a call while the compile is still running compiles a second time."""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

# One worker: compiles run in the order the stages need them. The pool's thread is joined at
# interpreter exit, so a process never ends in the middle of an XLA compile.
_COMPILER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="compile-ahead")


def compile_ahead(jitted, *args) -> Future:
    """Starts compiling `jitted` (a jax.jit function) for `args`: arrays or
    jax.ShapeDtypeStruct for its array arguments, values for its static ones, as in a call.
    The future's result is the compiled program; an error in lowering comes back from
    `.result()`."""
    return _COMPILER.submit(lambda: jitted.lower(*args).compile())

