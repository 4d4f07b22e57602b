import json
import os
import zipfile

import numpy as np
import pytest

import envs
from metadt_jax.data.dataset import (FORMAT_VERSION, load_dataset, make_dataset, save_dataset)
from metadt_jax.core.errors import DatasetError


@pytest.fixture(scope="module")
def env():
    return envs.make("point_robot")


def _dataset(env, n_episodes=3, seed=0):
    rng = np.random.default_rng(seed)
    n = env.n_train_tasks + env.n_test_tasks
    T = env.episode_len
    arrays = {"observations": rng.normal(size=(n, n_episodes, T, 2)),
              "actions": rng.uniform(-0.1, 0.1, size=(n, n_episodes, T, 2)),
              "rewards": -rng.uniform(size=(n, n_episodes, T)),
              "next_observations": rng.normal(size=(n, n_episodes, T, 2)),
              "terminals": np.zeros((n, n_episodes, T), bool)}
    return make_dataset(arrays, env=env, dataset_type="medium",
                        split_json=env.task_split().to_json(), generator={"test": True})


def test_round_trip(env, tmp_path):
    ds = _dataset(env)
    path = str(tmp_path / "medium.npz")
    save_dataset(path, ds)
    back = load_dataset(path, env=env, dataset_type="medium")
    for name in ("observations", "actions", "rewards", "next_observations", "terminals"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name))
    assert back.metadata["format_version"] == FORMAT_VERSION
    assert back.metadata["split"]["test_ids"] == [45, 46, 47, 48, 49]
    assert back.observations.shape == (50, 3, 20, 2)
    np.testing.assert_allclose(back.metadata["return_stats"]["mean"],
                               ds.rewards.sum(-1).mean(1), rtol=1e-6)
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp")] == []


def test_rejects_corrupt_and_truncated(env, tmp_path):
    path = str(tmp_path / "d.npz")
    save_dataset(path, _dataset(env))
    raw = open(path, "rb").read()
    open(path, "wb").write(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="corrupt or truncated"):
        load_dataset(path, env=env)
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF
    open(path, "wb").write(bytes(flipped))
    with pytest.raises(DatasetError):
        load_dataset(path, env=env)


def test_rejects_missing_wrong_type_and_directory(env, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(str(tmp_path / "nope.npz"))
    with pytest.raises(DatasetError, match="directory"):
        load_dataset(str(tmp_path))
    path = str(tmp_path / "d.npz")
    save_dataset(path, _dataset(env))
    with pytest.raises(DatasetError, match="type 'medium'"):
        load_dataset(path, env=env, dataset_type="expert")


def _rewrite_metadata(path, edit):
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(members["metadata.json"])
    edit(meta)
    members["metadata.json"] = json.dumps(meta).encode()
    with zipfile.ZipFile(path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)


def test_rejects_other_env_and_version(env, tmp_path):
    path = str(tmp_path / "d.npz")
    save_dataset(path, _dataset(env))
    _rewrite_metadata(path, lambda m: m.update(env="cheetah_vel"))
    with pytest.raises(DatasetError, match="for env 'cheetah_vel'"):
        load_dataset(path, env=env)
    save_dataset(path, _dataset(env))
    _rewrite_metadata(path, lambda m: m.update(format_version=99))
    with pytest.raises(DatasetError, match="format version 99"):
        load_dataset(path, env=env)


def test_rejects_wrong_shapes_and_checksums(env, tmp_path):
    path = str(tmp_path / "d.npz")
    save_dataset(path, _dataset(env))
    _rewrite_metadata(path, lambda m: m.update(obs_dim=3))
    with pytest.raises(DatasetError, match="observations must have shape"):
        load_dataset(path)
    save_dataset(path, _dataset(env))
    _rewrite_metadata(path, lambda m: m["sha256"].update(rewards="0" * 64))
    with pytest.raises(DatasetError, match="checksum"):
        load_dataset(path)


def test_fuzz_random_bytes_and_wrong_arrays(env, tmp_path):
    rng = np.random.default_rng(1)
    path = str(tmp_path / "f.npz")
    save_dataset(path, _dataset(env))
    raw = open(path, "rb").read()
    for trial in range(40):
        kind = trial % 4
        if kind == 0:
            blob = rng.bytes(int(rng.integers(0, 4000)))
        elif kind == 1:
            blob = raw[: int(rng.integers(0, len(raw)))]
        elif kind == 2:
            b = bytearray(raw)
            for i in rng.integers(0, len(b), 5):
                b[i] = int(rng.integers(0, 256))
            blob = bytes(b)
        else:   # a valid zip of wrongly shaped arrays
            arrays = {n: rng.normal(size=tuple(rng.integers(1, 4, rng.integers(1, 5))))
                      for n in ("observations", "actions", "rewards", "next_observations",
                                "terminals")}
            np.savez(path, **arrays)
            with zipfile.ZipFile(path, "a") as z:
                z.writestr("metadata.json", json.dumps({"format_version": FORMAT_VERSION}))
            blob = open(path, "rb").read()
        open(path, "wb").write(blob)
        with pytest.raises(DatasetError):
            load_dataset(path, env=env)
