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


class NonFiniteError(MetaDTError):
    """A loss became NaN or inf; the message names the stage and step."""


USER_ERRORS = (MetaDTError, UnknownNameError)
