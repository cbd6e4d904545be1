"""One error hierarchy for instlod.  The CLI alone turns these into one line and an exit code.

Exit codes of the ``instlod`` command (``docs/cli.md``):

====  ==========================================================================================
0     success (a batch: every asset ok or cached)
1     any other instlod error (:class:`InstlodError`), or an internal error (a bug: a traceback)
2     usage: a bad flag value or a bad combination of arguments (click's own message)
3     an output cannot be written (:class:`OutputError`)
4     a bad input: a source mesh or a scene file (:class:`InputError`)
5     a bad pack: missing, truncated, corrupt, hostile or of a newer major version (:class:`PackFormatError`)
6     a batch in which some assets failed (the others are baked)
====  ==========================================================================================
"""


class InstlodError(Exception):
    """Root of every error instlod raises on purpose.  ``exit_code`` is what the CLI exits with
    (see the module docstring)."""

    exit_code = 1


class UsageError(InstlodError, ValueError):
    """Arguments that cannot be used together (the CLI shows it as click's usage error)."""

    exit_code = 2


class OutputError(InstlodError, OSError):
    """An output (a pack, an image, a report, a folder) cannot be written."""

    exit_code = 3


class InputError(InstlodError, ValueError):
    """A source mesh (or scene file) cannot be used: unreadable, unsupported, empty, NaN, bad indices..."""

    exit_code = 4


class PackFormatError(InstlodError, ValueError):
    """A .lodpack file is truncated, corrupt, hostile or of an unknown major version."""

    exit_code = 5


class PackNotFoundError(PackFormatError, FileNotFoundError):
    """A .lodpack file does not exist (also a :class:`FileNotFoundError`)."""


def os_reason(err: OSError) -> str:
    """The reason an :class:`OSError` gives, in the words a user acts on: ``the disk is full`` (no
    space, or over quota), ``a read-only file system``, else the system's own words."""
    import errno  # noqa: PLC0415

    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        return "the disk is full"
    if err.errno == errno.EROFS:
        return "a read-only file system"
    return err.strerror or str(err)



def printable(text: str, *, newlines: bool = False) -> str:
    """``text`` on one line and safe to show on a terminal: control characters (newlines in a file name
    unless ``newlines``, carriage returns, terminal escape sequences of a manifest string), bidirectional
    overrides and lone surrogates (an undecodable file name) become visible escapes (``\\n``,
    ``\\x1b``, ``\\u202e``).  Every message of these errors is made so; the command passes every line
    it prints through it too."""
    import unicodedata  # noqa: PLC0415

    out = []
    for ch in str(text):
        if ch == "\n" and newlines:
            out.append(ch)
            continue
        cat = unicodedata.category(ch)
        if cat in ("Cc", "Cs") or (cat == "Cf" and ch != "\u200d"):  # (keep the zero-width joiner)
            code = ord(ch)
            out.append({"\n": "\\n", "\r": "\\r", "\t": "\\t"}.get(ch) or
                       (f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"))
        else:
            out.append(ch)
    return "".join(out)
class LevelNotHeldError(InstlodError, LookupError):
    """The arrays of a level that a partial pack does not hold were asked for (the runtime never asks:
    it draws the nearest level the pack holds instead, see ``docs/runtime.md``)."""


class InstlodWarning(UserWarning):
    """Root of the warnings instlod issues (the command prints each as one ``instlod: warning:`` line)."""


class PlanMissWarning(InstlodWarning):
    """A partial pack was asked for a level it does not hold (the camera left the region it was baked
    for); said once per pack."""
