"""The user-facing error type.

Raise :class:`PrecompError` for anything a user can cause (bad files, infeasible
requests, limit violations). The CLI turns it into one line on stderr and exit
status 2; any other exception is a bug and keeps its traceback.
"""


class PrecompError(Exception):
    """A user mistake or an infeasible request, with a one-line message."""


class LimitViolation(PrecompError):
    """A trajectory leaves the machine's position, velocity or acceleration limits."""
