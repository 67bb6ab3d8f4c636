"""Typed errors shared by every rMuscle package.

Each error carries the process exit code the CLI uses: 2 for bad input (the user can fix
the argument or file named in the message), 1 for a check that ran and failed. The CLI root
catches only `RMuscleError`; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class RMuscleError(Exception):
    """Base class: a one-line message that names the bad input and the fix."""

    exit_code: int = 2


class BadInputError(RMuscleError):
    exit_code = 2


class CheckFailedError(RMuscleError):
    exit_code = 1


class ConfigError(BadInputError):
    """A model config is unknown or inconsistent."""


class CheckpointError(BadInputError):
    """A checkpoint directory is missing files, corrupt, or does not match the config."""


class ObservationError(BadInputError):
    """An observation has missing keys, wrong shapes, dtypes or values."""


class CacheEntryError(BadInputError):
    """A reference entry or ratio does not fit the model it is used with."""


class ServerFault(RMuscleError):
    """The server itself can no longer answer (its inference thread died): never the client's fault."""

    exit_code = 1
