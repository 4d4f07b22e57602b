"""SAC and world-model training interrupted mid-stage resume to the numbers of an
uninterrupted run (the transformer stage: tests/test_cli.py, with a real SIGKILL)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from metadt_jax.core import progress, resumable
from metadt_jax.collect import build_datasets
from metadt_jax.collect.build_datasets import train_sac
from metadt_jax.configs import DatasetConfig, SACConfig, resolve
from metadt_jax.algos.meta_dt.stages import train_world_models
from metadt_jax.core.resumable import LoopOptions, Terminated, run_resumable, save_due


def _interrupt_after(monkeypatch, n_updates):
    """Progress.update raises after n_updates calls: the loop has saved n_updates chunks."""
    calls = {"n": 0}
    real = progress.Progress.update

    def update(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > n_updates:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)
    monkeypatch.setattr(progress.Progress, "update", update)


def _spy_restores(monkeypatch):
    """The `done` of every partial state the loops restore (appended as they load)."""
    restored = []
    real_load = resumable.load_partial

    def load(*args):
        state = real_load(*args)
        restored.append(None if state is None else int(state[1]["done"]))
        return state
    monkeypatch.setattr(resumable, "load_partial", load)
    return restored


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_sac_resumes_to_the_same_checkpoints(tmp_path, monkeypatch):
    env = envs.make("point_robot")
    cfg = SACConfig(total_steps=400, warmup_steps=40, save_every=40, hidden=16, batch_size=16)
    tasks = jax.tree.map(jnp.asarray, env.task_split().select([0, 1, 2]))
    key = jax.random.key(0)
    reference = train_sac(env, tasks, cfg, key, LoopOptions(progress=False))
    opts = LoopOptions(str(tmp_path / "sac.partial"), "h", 0.0, progress=False)
    with monkeypatch.context() as m:
        _interrupt_after(m, 1)          # 10 checkpoints, chunk 1: killed after the first
        with pytest.raises(KeyboardInterrupt):
            train_sac(env, tasks, cfg, key, opts)
    assert (tmp_path / "sac.partial").exists()
    restored = _spy_restores(monkeypatch)
    resumed = train_sac(env, tasks, cfg, key, opts)
    assert len(restored) == 1 and 0 < restored[0] < cfg.total_steps   # resumed mid-stage
    _same(reference, resumed)


def test_dataset_policies_keep_the_sac_state_until_the_checkpoints_are_scored(tmp_path,
                                                                            monkeypatch):
    """A run killed while scoring resumes SAC from its last saved state instead of training
    it again, gives the same policies, and a finished run leaves nothing behind."""
    env = envs.make("point_robot")
    split = env.task_split()
    cfg = SACConfig(total_steps=400, warmup_steps=40, save_every=40, hidden=16, batch_size=16,
                    score_episodes=1, random_episodes=1)
    data_cfg = DatasetConfig(episodes_per_task=2)
    reference = build_datasets.train_dataset_policies(env, split, cfg, data_cfg, False)
    partial = tmp_path / "sac.partial"

    def killed(*args, **kwargs):
        raise KeyboardInterrupt
    with monkeypatch.context() as m:
        m.setattr(build_datasets, "checkpoint_and_random_returns", killed)
        with pytest.raises(KeyboardInterrupt):
            build_datasets.train_dataset_policies(env, split, cfg, data_cfg, False,
                                                  str(partial), 0.0)
    assert partial.exists()
    restored = _spy_restores(monkeypatch)
    resumed = build_datasets.train_dataset_policies(env, split, cfg, data_cfg, False,
                                                    str(partial), 0.0)
    # SAC resumed from its last save (in checkpoints of 10; a slow save spaces out the next
    # ones, so not necessarily the 9th), not trained again from 0.
    assert len(restored) == 1 and 1 <= restored[0] <= cfg.total_steps // cfg.save_every
    assert list(tmp_path.iterdir()) == []
    _same((reference.medium, reference.expert), (resumed.medium, resumed.expert))
    assert resumed.summary["checkpoint_scores"] == reference.summary["checkpoint_scores"]


def test_world_model_resumes_to_the_same_parameters(tmp_path, monkeypatch):
    cfg = resolve("point_robot", "smoke", overrides={"world_model": {"steps": 300,
                                                                     "valid_every": 50}})
    env = envs.make("point_robot")
    r = np.random.default_rng(0)
    data = {"observations": r.normal(size=(4, 6, 20, 2)),
            "actions": r.uniform(-.1, .1, (4, 6, 20, 2)), "rewards": -r.uniform(size=(4, 6, 20)),
            "next_observations": r.normal(size=(4, 6, 20, 2))}
    data = {k: jnp.asarray(v, jnp.float32) for k, v in data.items()}
    reference = train_world_models(cfg, env, data, [0, 1], LoopOptions(progress=False))
    opts = LoopOptions(str(tmp_path / "wm.partial"), "h", 0.0, progress=False)
    with monkeypatch.context() as m:
        _interrupt_after(m, 3)          # killed in the 4th of 6 chunks of 50 steps
        with pytest.raises(KeyboardInterrupt):
            train_world_models(cfg, env, data, [0, 1], opts)
    assert (tmp_path / "wm.partial").exists()
    restored = _spy_restores(monkeypatch)
    resumed = train_world_models(cfg, env, data, [0, 1], opts)
    # Resumed from its last save (at most step 150; a slow save spaces out the next ones),
    # not trained again from 0.
    assert len(restored) == 1 and restored[0] in (50, 100, 150)
    _same(reference, resumed)


def test_a_slow_save_spaces_out_the_next_ones():
    # every 30 s; a 0.5 s save leaves it at 30 s, a 10 s save (a large replay buffer) makes
    # the next one wait 9 x 10 = 90 s.
    assert not save_due(29.9, 0.5, 30.0) and save_due(30.0, 0.5, 30.0)
    assert not save_due(60.0, 10.0, 30.0) and not save_due(89.9, 10.0, 30.0)
    assert save_due(90.0, 10.0, 30.0)
    assert save_due(0.0, 0.0, 0.0)                     # --checkpoint-every 0: every chunk


def test_sigterm_in_the_last_chunk_keeps_the_finished_stage(tmp_path):
    """SIGTERM during a stage's final chunk: the finished state is saved and the restart
    returns it without training again."""
    import os
    import signal
    calls, handler = [], signal.getsignal(signal.SIGTERM)

    def advance(carry, done, n):
        calls.append(done)
        if done + n == 4:
            os.kill(os.getpid(), signal.SIGTERM)   # noted; the loop ends after this chunk
        return {"x": carry["x"] + n}, {}

    opts = LoopOptions(str(tmp_path / "stage.partial"), "h", 1e9, progress=False)
    with pytest.raises(Terminated, match="stopped by SIGTERM at 4/4 steps; state saved"):
        run_resumable("stage", 4, 2, {"x": jnp.zeros(())}, advance, opts)
    assert calls == [0, 2]
    assert float(run_resumable("stage", 4, 2, {"x": jnp.zeros(())}, advance, opts)["x"]) == 4.0
    assert calls == [0, 2]                          # nothing ran again
    assert signal.getsignal(signal.SIGTERM) is handler   # restored


def test_a_resumed_stage_reports_the_rate_of_its_own_steps(monkeypatch):
    """A stage resumed at 90 of 100 steps that runs 6 steps in 2 s reports 3 steps/s (not
    96 / 2 = 48) and an ETA from that rate (4 steps left: 1 s)."""
    import io
    clock = iter([0.0, 2.0, 2.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    out = io.StringIO()
    bar = progress.Progress("stage", 100, stream=out, resumed_at=90)
    bar.update(96)
    assert "[stage] 96/100 steps  96.0% 3.0 steps/s ETA 1s" in out.getvalue()
