"""Errors a user can act on: what was wrong and what is accepted.

The CLI prints them as one line (exit code 2); the worker sends them as `error` events.
"""


class NFEError(Exception):
    """A problem with the user's input, files or environment, phrased for the user."""


class CheckpointError(NFEError):
    """A model file that cannot be loaded: wrong keys, wrong shapes, unsafe or unknown content."""


class Cancelled(NFEError):
    """The operation was cancelled between steps; nothing was changed."""
