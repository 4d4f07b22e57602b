"""User-facing errors: the CLI prints their message as one line and exits non-zero."""
from envs.registry import UnknownNameError


class MetaDTError(Exception):
    """Base of every error caused by the user's input rather than a bug."""


class ConfigError(MetaDTError):
    """A config value out of its accepted range."""


class DatasetError(MetaDTError):
    """A dataset file that is missing, corrupt, or does not match the run."""


class CheckpointError(MetaDTError):
    """A checkpoint that cannot be read or belongs to another config."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint whose files differ from what was written (their digests): a stage trains
    it again rather than use it."""


class StorageError(MetaDTError):
    """A write that the file system refused (full, read-only, no permission): the message
    names the path."""


class NonFiniteError(MetaDTError):
    """A loss or SAC's training episodes became NaN or inf; the message names the stage and
    step (and SAC's tasks)."""


USER_ERRORS = (MetaDTError, UnknownNameError)


def error_line(err: BaseException):
    """The one line a CLI prints for an error caused by input or by a simulator process (a
    Meta-World worker that died behind a host callback, which JAX wraps in its own runtime
    error), or None for a bug, whose traceback must show."""
    if isinstance(err, USER_ERRORS):
        return str(err)
    from envs.metaworld_env import worker_failure
    return worker_failure(err)
