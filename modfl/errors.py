"""User-facing errors.

Anything a user can cause (a bad flag, a malformed file, a wrong tensor) raises a `UserError`.
The CLI prints its message as a single line and exits with status 2; everything else is a bug
and keeps its traceback.
"""


class UserError(Exception):
    """An error caused by input the user controls; the message says what is wrong and how to fix it."""

    exit_code = 2


class ConfigError(UserError):
    """A configuration value (flag, config file, plugin parameter) is invalid."""


class PartitionError(UserError):
    """A model's module partition does not cover its state dict exactly once."""


class DataError(UserError):
    """A dataset file or root is missing, truncated or malformed."""


class PluginError(UserError):
    """A plugin cannot be found or loaded."""


class TrainingDiverged(UserError):
    """Local training met non-finite values: the model it started from has diverged (too much DP noise, too high a
    learning rate, an attack the rule let through). The run stops with its last checkpoint intact."""
