"""Atomic file writes: write beside the target, fsync, then rename, so a reader never sees a
half-written file under the final name."""
from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from typing import Any

from metadt_jax.core.errors import StorageError


def storage_error(path: str, err: OSError) -> StorageError:
    """The one-line error of a refused write (a full disk, say) of `path`."""
    return StorageError(f"cannot write {path}: {err.strerror or err}")


@contextmanager
def atomic_path(path: str):
    """Yields a temporary path in the target's folder; renamed onto `path` only on success.
    An OSError while writing (a full disk) removes the temporary file and raises
    StorageError naming `path`."""
    directory = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        os.makedirs(directory, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.basename(path), dir=directory)
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)   # mkstemp makes 0600; give the file ordinary permissions
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        raise storage_error(path, err) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)


def _holds_only_scalars(value: Any) -> bool:
    """True for a scalar, or an array (any nesting) whose leaves are all scalars."""
    if isinstance(value, (list, tuple)):
        return all(_holds_only_scalars(v) for v in value)
    return not isinstance(value, dict)


def json_text(obj: Any, level: int = 0) -> str:
    """`json.dumps(obj, indent=2, sort_keys=True, allow_nan=False)`, except that an array of
    scalars (any nesting) takes one line: a results file's traces [seeds, tasks, T] are a line
    each rather than a line per number, about half the size. Strict: NaN or Infinity raises
    ValueError."""
    pad = "  " * (level + 1)
    if isinstance(obj, dict) and obj:
        # json.dumps's key rules: non-string keys written as their JSON text, sorted as given.
        items = (f"{pad}{json.dumps(k if isinstance(k, str) else json.dumps(k))}: "
                 f"{json_text(v, level + 1)}" for k, v in sorted(obj.items()))
        return "{\n" + ",\n".join(items) + "\n" + "  " * level + "}"
    if isinstance(obj, (list, tuple)) and obj and not _holds_only_scalars(obj):
        items = (pad + json_text(v, level + 1) for v in obj)
        return "[\n" + ",\n".join(items) + "\n" + "  " * level + "]"
    return json.dumps(obj, allow_nan=False)


def write_json(path: str, obj: Any) -> None:
    """Strict JSON (`json_text`: no NaN or Infinity tokens, ValueError instead), written
    atomically."""
    text = json_text(obj) + "\n"
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)


def write_text(path: str, text: str) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)
