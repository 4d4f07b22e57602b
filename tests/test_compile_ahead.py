"""Programs compiled ahead on the background thread are not compiled again when they run: in
isolation, and in the pipeline (the data stage's rollout program during SAC; the transformer's
programs and the evaluation during the world model's training)."""
import collections
import contextlib
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

from metadt_jax.core.compile_ahead import compile_ahead
from metadt_jax.configs import resolve
from metadt_jax.pipeline import run


@contextlib.contextmanager
def lowerings():
    """Counts every jit lowering (jaxpr -> MLIR, which a call finding its program compiled
    skips, whether or not the persistent cache holds it) by (thread, function name)."""
    counts = collections.Counter()

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            thread = threading.current_thread().name
            counts[("ahead" if thread.startswith("compile-ahead") else thread,
                    kwargs.get("fun_name"))] += 1
    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        monitoring.unregister_event_duration_listener(listener)


def test_a_program_compiled_ahead_runs_without_compiling_again():
    def scaled_sines(x, n):
        return jnp.sin(x) * n

    program = jax.jit(scaled_sines, static_argnums=1)
    with lowerings() as counts:
        compiled = compile_ahead(program, jax.ShapeDtypeStruct((3, 2), jnp.float32), 4).result()
        out = program(jnp.ones((3, 2)), 4)
    np.testing.assert_allclose(np.asarray(out), 4 * np.sin(np.ones((3, 2))), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(compiled(jnp.ones((3, 2)))), np.asarray(out))
    assert counts[("ahead", "jit(scaled_sines)")] == 1
    assert counts[("MainThread", "jit(scaled_sines)")] == 0


def test_pipeline_compiles_its_later_programs_while_earlier_stages_run(tmp_path):
    cfg = resolve("point_robot", "smoke", num_seeds=2)
    # later_modes: a sweep's next cell evaluates these models few-shot; its program compiles
    # here too (for the persistent XLA cache), also on the background thread.
    with lowerings() as counts:
        results = run(cfg, str(tmp_path / "out"), cache=str(tmp_path / "cache"), progress=False,
                      later_modes=("few_shot",))
    for name in ("jit(run_episode_jobs)", "jit(prepare_all)", "jit(init_transformers)",
                 "jit(train_transformers_steps)", "jit(zero_shot)", "jit(few_shot)"):
        assert counts[("ahead", name)] == 1, name
        assert counts[("MainThread", name)] == 0, name
    assert not [name for thread, name in counts if thread == "MainThread" and "shot" in name]
    assert np.isfinite(results["test_return_mean"])
