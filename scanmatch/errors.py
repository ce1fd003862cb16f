"""The one exception type the CLI turns into a one-line error and exit code 2."""


class ScanmatchError(ValueError):
    """Bad input or an impossible request; the message names the problem.

    Subclasses ``ValueError`` so numerical cores can raise it where a caller
    would expect a ``ValueError`` for bad arrays (potpourri3d style).
    """


class InputError(ScanmatchError):
    """A file or array given by the user is missing, unreadable or invalid."""
