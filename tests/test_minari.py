"""Minari export / import round trip on a small Point-Robot dataset."""
import json
import os

import numpy as np
import pytest

import envs
from metadt_jax.data.dataset import ARRAY_NAMES, make_dataset
from metadt_jax.data.minari_io import export_minari, import_minari
from metadt_jax.core.errors import DatasetError


@pytest.fixture(scope="module")
def dataset():
    env = envs.make("point_robot")
    rng = np.random.default_rng(0)
    n, e, T = env.n_train_tasks + env.n_test_tasks, 2, env.episode_len
    states = rng.normal(size=(n, e, T + 1, 2)).astype(np.float32)
    arrays = {"observations": states[:, :, :-1], "next_observations": states[:, :, 1:],
              "actions": rng.uniform(-0.1, 0.1, size=(n, e, T, 2)),
              "rewards": -rng.uniform(size=(n, e, T)), "terminals": np.zeros((n, e, T), bool)}
    return make_dataset(arrays, env=env, dataset_type="medium",
                        split_json=env.task_split().to_json(), generator={"test": True})


def test_round_trip_is_exact(dataset, tmp_path):
    root = str(tmp_path)
    path = export_minari(dataset, "point_robot/medium-v0", root)
    assert os.path.isdir(path) and not [p for p in os.listdir(root) if p.startswith(".minari")]
    back = import_minari("point_robot/medium-v0", root)
    for name in ARRAY_NAMES:
        np.testing.assert_array_equal(getattr(back, name), getattr(dataset, name))
        assert getattr(back, name).dtype == getattr(dataset, name).dtype
    assert back.metadata == json.loads(json.dumps(dataset.metadata))


def test_minari_reads_it_as_its_own(dataset, tmp_path):
    """Another tool's view: minari.load_dataset sees 50 x 2 episodes of 20 steps."""
    import minari
    export_minari(dataset, "point_robot/medium-v0", str(tmp_path))
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        loaded = minari.load_dataset("point_robot/medium-v0")
        assert loaded.total_episodes == 100 and loaded.total_steps == 2000
        episode = next(loaded.iterate_episodes([7]))
        np.testing.assert_array_equal(episode.observations[:-1], dataset.observations[3, 1])
        assert episode.truncations[-1] and not episode.terminations.any()
    finally:
        del os.environ["MINARI_DATASETS_PATH"]


def test_errors_are_clear(dataset, tmp_path):
    root = str(tmp_path)
    export_minari(dataset, "point_robot/medium-v0", root)
    with pytest.raises(DatasetError, match="already exists"):
        export_minari(dataset, "point_robot/medium-v0", root)
    with pytest.raises(DatasetError, match="no Minari dataset"):
        import_minari("point_robot/expert-v0", root)
    broken = dict(dataset.__dict__)
    broken["next_observations"] = broken["next_observations"] + 1.0
    from metadt_jax.data.dataset import OfflineDataset
    with pytest.raises(DatasetError, match="next_observations"):
        export_minari(OfflineDataset(**broken), "point_robot/other-v0", root)
    assert not os.path.exists(os.path.join(root, "point_robot", "other-v0"))
    # A damaged file: one clear error, not an h5py traceback.
    data_file = os.path.join(root, "point_robot", "medium-v0", "data", "main_data.hdf5")
    with open(data_file, "r+b") as f:
        f.truncate(200)
    with pytest.raises(DatasetError, match="cannot be read"):
        import_minari("point_robot/medium-v0", root)
