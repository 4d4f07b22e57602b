"""One persistent XLA cache for the whole test session, shared by both xdist workers and by the
CLI runs the tests start in new processes (they inherit JAX_COMPILATION_CACHE_DIR).

Many test files build the same small programs (the Point-Robot smoke SAC, world model and
transformer, the MJX envs' steps) in separate processes; each compiles once per session
instead of once per file, the small programs too. Set here, before any test module imports
jax, since JAX reads the variable when it is imported. A folder you set yourself is kept;
the session's own folder is removed when the session ends. The session's XLA_FLAGS are set
here too, for the same reason (below)."""
import os
import shutil
import tempfile

_OWN_CACHE_VAR = "METADT_JAX_TEST_XLA_CACHE"


def _session_cache_dir() -> str:
    # xdist gives the controller and its workers one run id; a plain run has none.
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
    return os.path.join(tempfile.gettempdir(), f"metadt-jax-test-xla-{run_id}")


if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_OWN_CACHE_VAR] = _session_cache_dir()
# Every program is kept, not only those that took JAX's default 1 s to compile: the many small
# ones each run rebuilds (optimizer steps, data moves, metrics) add up over the suite's
# processes.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

# The entry points add their GPU scheduling flag to XLA_FLAGS (`use_concurrent_gpu_schedule`),
# and XLA_FLAGS are part of a compiled program's cache key: once a test had called an entry
# point in its worker, every CLI process it started later inherited other flags than the
# session's first ones and compiled all its programs again. Set for the whole session here,
# every process of it has the same flags. (Imported after the variables above: importing jax
# reads them.)
from metadt_jax.pipeline import use_concurrent_gpu_schedule  # noqa: E402

use_concurrent_gpu_schedule()


def pytest_sessionfinish(session):
    # The controller (or a plain run) removes the folder once every worker is done.
    if not hasattr(session.config, "workerinput") and os.environ.get(_OWN_CACHE_VAR):
        shutil.rmtree(os.environ[_OWN_CACHE_VAR], ignore_errors=True)
