"""The project's error types: a user's mistake, as opposed to a bug.

Every error here says what was wrong and names the file, argument or config
field. The command lines (``train.py``, ``eval.py``, ``python -m
lccnet_jax.calibrate``, ``python -m lccnet_jax.convert``) catch exactly
:data:`USER_ERRORS` and print one line; anything else is a bug and keeps its
traceback. Each type also derives from the builtin a caller would expect
(``ValueError``), so ``except ValueError`` keeps working.
"""

from __future__ import annotations


class LccnetError(Exception):
    """Base of the project's own errors (bad input, not a bug)."""


class ConfigError(LccnetError, ValueError):
    """A config field or command-line argument has a bad value."""


class DataError(LccnetError, ValueError):
    """A data file or record is missing fields, malformed or unusable."""


class CheckpointError(LccnetError, ValueError):
    """A checkpoint cannot be read or does not match the model."""


class DamagedCheckpointError(CheckpointError):
    """A saved checkpoint step no longer reads back as it was written (a file truncated, zeroed or deleted)."""


class NonFiniteTrainingError(LccnetError, FloatingPointError):
    """Training met too many non-finite steps in a row (NaN / Inf in the data, the loss or the gradients)."""


class MissingDependencyError(LccnetError, ImportError):
    """An optional dependency (torch, to read PyTorch files) is not installed."""


# What an entry point reports as one line: the project's errors, and a missing
# input or an existing output (the OS errors name their path).
USER_ERRORS = (LccnetError, FileNotFoundError, FileExistsError)
