import errno
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from metadt_jax.core.checkpoint import has_checkpoint, load_partial, load_tree, save_tree
from metadt_jax.core.errors import CheckpointError, DamagedCheckpointError, StorageError


def _tree():
    return {"w": jnp.arange(6.0).reshape(2, 3), "key": jax.random.key(3),
            "step": jnp.asarray(7, jnp.int32), "empty": jnp.zeros((4, 0))}   # as in mjx.Data


def test_round_trip_with_prng_keys(tmp_path):
    d = str(tmp_path / "ckpt")
    save_tree(d, _tree(), {"config_hash": "abc", "done": 7})
    tree, meta = load_tree(d, _tree(), "abc")
    np.testing.assert_array_equal(tree["w"], _tree()["w"])
    np.testing.assert_array_equal(jax.random.key_data(tree["key"]),
                                  jax.random.key_data(_tree()["key"]))
    assert meta["done"] == 7 and tree["empty"].shape == (4, 0)
    save_tree(d, _tree(), {"config_hash": "abc", "done": 8})     # overwrite in place
    assert load_partial(d, _tree(), "abc")[1]["done"] == 8
    assert not (tmp_path / "ckpt.tmp").exists() and not (tmp_path / "ckpt.old").exists()


def test_checkpoint_of_another_config_is_refused(tmp_path):
    d = str(tmp_path / "ckpt")
    save_tree(d, _tree(), {"config_hash": "abc"})
    with pytest.raises(CheckpointError, match="made for config 'abc', this run has 'xyz'"):
        load_tree(d, _tree(), "xyz")
    other_shape = dict(_tree(), w=jnp.zeros((4, 4)))
    with pytest.raises(CheckpointError, match="cannot be restored"):
        load_tree(d, other_shape, "abc")


def test_unfinished_save_is_not_a_checkpoint(tmp_path):
    d = tmp_path / "ckpt"
    (d / "tree").mkdir(parents=True)          # a save killed before meta.json
    assert not has_checkpoint(str(d))
    assert load_partial(str(d), _tree(), "abc") is None


def test_checkpoint_made_on_another_device_restores_here(tmp_path):
    """A GPU run's checkpoint names its device (cuda:0) in orbax's sharding file; restoring it
    on a machine without that device (a CPU) places every leaf on this machine's device."""
    d = tmp_path / "ckpt"
    save_tree(str(d), _tree(), {"config_hash": "abc"})
    sharding_file = d / "tree" / "_sharding"
    here = jax.devices()[0]
    text = sharding_file.read_text()
    assert f'"device_str": "{here}"' in text or here.platform in text
    sharding_file.write_text(text.replace(f"{here.platform}:{here.id}", "cuda:0"))
    # As the GPU machine wrote it: its digests name this sharding file.
    digests = json.loads((d / "digests.json").read_text())
    digests["sha256"]["tree/_sharding"] = hashlib.sha256(sharding_file.read_bytes()).hexdigest()
    (d / "digests.json").write_text(json.dumps(digests))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), _tree())
    tree, _ = load_tree(str(d), abstract, "abc")
    np.testing.assert_array_equal(tree["w"], _tree()["w"])
    assert tree["w"].devices() == {here}


def test_a_restored_tree_runs_the_programs_compiled_for_fresh_inputs(tmp_path):
    # jit keys its programs on whether each input is committed to a device: a restored leaf
    # lands uncommitted, as a freshly computed one, unless the target fixes its sharding.
    d = str(tmp_path / "ckpt")
    fresh = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)}
    save_tree(d, fresh, {"config_hash": "abc"})
    restored, _ = load_tree(d, jax.eval_shape(lambda: fresh), "abc")
    assert not any(x.committed for x in jax.tree.leaves(restored))
    program = jax.jit(lambda t: t["w"] @ t["b"])
    np.testing.assert_array_equal(np.asarray(program(restored)), np.asarray(program(fresh)))
    assert program._cache_size() == 1
    here = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=here), fresh)
    assert all(x.committed for x in jax.tree.leaves(load_tree(d, target, "abc")[0]))


def _files(directory):
    return sorted(os.path.join(root, name) for root, _, names in os.walk(directory)
                  for name in names)


def test_a_changed_byte_in_any_file_of_a_checkpoint_is_detected(tmp_path):
    """Every file (orbax's, meta.json, the digests themselves): one bit flipped anywhere and
    the load raises DamagedCheckpointError, never returns a changed tree."""
    d = tmp_path / "ckpt"
    save_tree(str(d), _tree(), {"config_hash": "abc", "loss_curve": [0.5, 0.25]})
    abstract = jax.eval_shape(_tree)
    files = _files(d)
    assert any(f.endswith("meta.json") for f in files) and len(files) > 3
    for path in files:
        blob = bytearray(open(path, "rb").read())
        for offset in sorted({0, len(blob) // 2, len(blob) - 1}):
            blob[offset] ^= 0x04
            open(path, "wb").write(bytes(blob))
            with pytest.raises(DamagedCheckpointError, match=f"checkpoint {d} is damaged"):
                load_tree(str(d), abstract, "abc")
            blob[offset] ^= 0x04
            open(path, "wb").write(bytes(blob))
        load_tree(str(d), abstract, "abc")                       # intact again
    os.remove(files[-1])
    with pytest.raises(DamagedCheckpointError, match="is damaged"):
        load_tree(str(d), abstract, "abc")


def test_a_refused_write_leaves_no_staging_folder(tmp_path, monkeypatch):
    """A full disk under orbax (its own error type) or under the sidecar (OSError): one
    StorageError naming the checkpoint, nothing beside it, and the earlier checkpoint kept."""
    d = tmp_path / "ckpt"
    save_tree(str(d), _tree(), {"config_hash": "abc"})

    def full(*args, **kwargs):
        raise ValueError("RESOURCE_EXHAUSTED: No space left on device\nmore lines")
    with monkeypatch.context() as m:
        m.setattr(ocp.StandardCheckpointer, "save", full)
        with pytest.raises(StorageError, match=f"cannot write {d}: ValueError: "
                                               "RESOURCE_EXHAUSTED: No space left on device$"):
            save_tree(str(d), _tree(), {"config_hash": "abc"})

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    with monkeypatch.context() as m:
        m.setattr(os, "fsync", no_space)
        with pytest.raises(StorageError, match="No space left on device"):
            save_tree(str(d), _tree(), {"config_hash": "abc"})
    assert sorted(os.listdir(tmp_path)) == ["ckpt"]
    load_tree(str(d), jax.eval_shape(_tree), "abc")


def test_concurrent_saves_stage_under_names_of_their_own(tmp_path, monkeypatch):
    """Two writers of one checkpoint never share a staging folder (a fixed `<dir>.tmp` let
    one run delete another's)."""
    staged = []
    real = ocp.StandardCheckpointer.save

    def spy(self, path, *args, **kwargs):
        staged.append(os.path.dirname(path))
        return real(self, path, *args, **kwargs)
    monkeypatch.setattr(ocp.StandardCheckpointer, "save", spy)
    for _ in range(2):
        save_tree(str(tmp_path / "ckpt"), _tree(), {"config_hash": "abc"})
    assert len(set(staged)) == 2 and all(f"ckpt.tmp-{os.getpid()}-" in p for p in staged)
