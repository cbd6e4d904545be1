"""One error hierarchy for instlod.  The CLI alone turns these into one line and an exit code."""


class InstlodError(Exception):
    """Root of every error instlod raises on purpose.  ``exit_code`` is what the CLI exits with.

    Exit codes: 1 other instlod error, 2 usage (click's), 4 bad input mesh or scene, 5 bad pack,
    6 a batch in which some assets failed.
    """

    exit_code = 1


class PackFormatError(InstlodError, ValueError):
    """A .lodpack file is truncated, corrupt, hostile or of an unknown major version."""

    exit_code = 5


class InputError(InstlodError, ValueError):
    """A source mesh (or scene file) cannot be used: unreadable, unsupported, empty, NaN, bad indices..."""

    exit_code = 4
