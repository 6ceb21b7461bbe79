"""Error types. Each message is one line naming the file (where there is one), the field and
what was expected, so the CLI can print it without a traceback."""

from __future__ import annotations


class UncadError(Exception):
    """Base class of errors a user can act on (printed as one line by the CLI)."""


class ContractError(UncadError, ValueError):
    """Data that violates the Scene/Sample/prediction contract."""


class DataError(UncadError, ValueError):
    """A dataset file that is missing, truncated, malformed or refused (e.g. a forbidden pickle)."""

    def __init__(self, path, field: str, expected: str, got: object = None):
        self.path, self.field, self.expected, self.got = str(path), field, expected, got
        msg = f"{path}: {field}: expected {expected}"
        if got is not None:
            msg += f", got {got}"
        # One line whatever the file holds (a repr of an array spans several lines).
        super().__init__(" ".join(msg.splitlines()))


class ConfigError(UncadError, ValueError):
    """A configuration key or value that is not valid."""


class CheckpointError(UncadError, ValueError):
    """A checkpoint that is missing, corrupt, of another model, or not in the safe format."""
