"""Errors a user can act on: what was wrong and what is accepted.

The CLI prints them as one line (exit code 2); the worker sends them as `error` events.
"""


class NFEError(Exception):
    """A problem with the user's input, files or environment, phrased for the user."""


class CheckpointError(NFEError):
    """A model file that cannot be loaded: wrong keys, wrong shapes, unsafe or unknown content."""


class OutputError(NFEError):
    """An output that cannot be written: its name, its folder, its filesystem (full, read-only); the file
    that was there before is as it was."""


class Cancelled(NFEError):
    """The operation was cancelled between steps; nothing was changed."""


def shortened(value, limit: int = 160) -> str:
    """`value` as text of at most about `limit` characters (its start and its end), for echoing what a user
    gave inside a message: a 10 MB name must not make a 10 MB error."""
    text = str(value)
    return text if len(text) <= limit else f"{text[: limit // 2]}…({len(text)} characters)…{text[-limit // 4 :]}"
