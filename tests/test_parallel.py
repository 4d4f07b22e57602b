"""Data-parallel training on 8 fake CPU devices gives the loss curve of 1 device."""
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r'''
import json
import jax, jax.numpy as jnp, numpy as np
from metadt_jax.configs import resolve
from metadt_jax.core.errors import ConfigError
from metadt_jax.core.parallel import data_parallel
from metadt_jax.algos.meta_dt.train_transformer import DTData, make_meta_dt_train
from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train

assert len(jax.devices()) == 8
cfg = resolve("point_robot", "smoke", overrides={"world_model": {"batch_size": 32},
                                                 "meta_dt": {"batch_size": 16}})
r = np.random.default_rng(0)
data = {"observations": r.normal(size=(4, 6, 20, 2)), "actions": r.uniform(-.1, .1, (4, 6, 20, 2)),
        "rewards": -r.uniform(size=(4, 6, 20)), "next_observations": r.normal(size=(4, 6, 20, 2))}
data = {k: jnp.asarray(v, jnp.float32) for k, v in data.items()}
m = cfg.meta_dt
dt_data = DTData(data["observations"], data["actions"] * 10, data["rewards"],
                 jnp.asarray(r.normal(size=(4, 6, 20, 16)), jnp.float32),
                 jnp.tile(jnp.arange(2), (4, 1)),
                 jnp.asarray(r.uniform(size=(4, 2, 20 - m.prompt_len + 1)), jnp.float32))
keys = jax.random.split(jax.random.key(0), 2)     # two seeds, vmapped as in the pipeline

def curves(n_devices):
    dp = data_parallel(n_devices, (("wm", 32), ("dt", 16)))
    out, hlo = {}, {}
    wm = make_world_model_train(cfg.world_model, 2, dp.constrain)
    state = dp.replicate(jax.vmap(wm.init, in_axes=(0, None))(keys, data))
    # One compile per program: the compiled object gives the HLO and runs the steps.
    run = jax.jit(jax.vmap(wm.run, in_axes=(0, None, None)), static_argnums=2).lower(
        state, dp.replicate(data), 2).compile()
    hlo["wm"] = run.as_text()
    losses = []
    for _ in range(5):
        state, loss = run(state, dp.replicate(data))
        losses.append(np.asarray(loss).tolist())
    out["wm"] = losses
    _, init, run_dt = make_meta_dt_train(m, 2, 2, 16, 20, dp.constrain)
    state = dp.replicate(jax.vmap(init)(keys))
    run_dt = jax.jit(jax.vmap(run_dt, in_axes=(0, None, None)), static_argnums=2).lower(
        state, dp.replicate(dt_data), 2).compile()
    hlo["dt"] = run_dt.as_text()
    losses = []
    for _ in range(5):
        state, loss = run_dt(state, dp.replicate(dt_data))
        losses.append(np.asarray(loss).tolist())
    out["dt"] = losses
    out["all_reduce"] = {k: ("all-reduce" in v) for k, v in hlo.items()}
    return out

errors = []
for bad in ((9, ()), (8, (("meta_dt.batch_size", 12),))):
    try:
        data_parallel(*bad)
    except ConfigError as err:
        errors.append(str(err))
print(json.dumps({"one": curves(1), "eight": curves(8), "errors": errors}))
'''


def test_eight_fake_devices_match_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    one, eight = out["one"], out["eight"]
    for stage in ("wm", "dt"):
        a, b = np.asarray(one[stage]), np.asarray(eight[stage])
        assert a.shape == (5, 2)
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
        assert a[-1].mean() != a[0].mean()      # it trained
    # The 8-device program really splits the batch: gradients are all-reduced.
    assert eight["all_reduce"] == {"wm": True, "dt": True}
    assert one["all_reduce"] == {"wm": False, "dt": False}
    assert "--devices must be in [0, 8]" in out["errors"][0]
    assert "meta_dt.batch_size must be a multiple of the 8 devices" in out["errors"][1]
