"""Options that several ``instlod`` subcommands share, defined once (rasterio's ``rio`` style).

Each is a decorator: ``@options.threads``.  Their values reach the command function under the names
given here (``threads``, ``arrangement``, ``as_json``; ``quiet`` and ``verbose`` from
``@options.verbosity``, which :func:`level` and :func:`reporter` fold into one).  Also here: what every
command shares beyond flags -- the JSON document (:func:`emit_json`, ``schema_version``), the early
output check (:func:`check_writable`) and the :class:`Command` class.
"""
from __future__ import annotations

import click

#: The runtime's arrangements (``instlod.runtime.scene.ARRANGEMENTS``; a test keeps the two equal, so
#: that this module need not import the runtime at start-up).
ARRANGEMENTS = ("native", "combined", "flat", "instanced")

threads = click.option(
    "--threads", type=click.IntRange(1, 1024), default=None,
    help="Tracing threads [default: the usable cores; more than the cores is allowed].")

arrangement = click.option(
    "--arrangement", type=click.Choice(ARRANGEMENTS), default=None,
    help="How instances are traced: native (the compiled tracer) or an embreex arrangement "
         "[default: the scene file's, else native where it is built, else combined].")

as_json = click.option("--json", "as_json", is_flag=True,
                       help="Print a machine-readable JSON document on stdout (schema in docs/cli.md).")


def verbosity(fn):
    """``-q/--quiet`` and ``-v/--verbose`` folded into one ``verbosity``: -1 quiet, 0 normal, 1+ verbose."""
    fn = click.option("-v", "--verbose", "verbose", count=True, help="More progress detail (repeatable).")(fn)
    fn = click.option("-q", "--quiet", "quiet", is_flag=True, help="No progress output, warnings only.")(fn)
    return fn


def level(quiet: bool, verbose: int) -> int:
    """The verbosity of ``-q`` / ``-v`` flags: -1, 0, 1, ...; both given is a usage error."""
    if quiet and verbose:
        raise click.UsageError("-q/--quiet and -v/--verbose exclude each other")
    return -1 if quiet else verbose


def reporter(quiet: bool, verbose: int):
    """The :class:`~instlod.cli.progress.Reporter` of ``-q`` / ``-v`` (stderr)."""
    from instlod.cli.progress import Reporter  # noqa: PLC0415

    return Reporter(level(quiet, verbose))


#: The ``schema_version`` of every JSON document the command prints (``docs/cli.md``).  Raised when
#: a key is renamed or removed or changes type; adding a key keeps it.
SCHEMA_VERSION = 1


def emit_json(doc: dict) -> None:
    """Print ``doc`` on stdout as the command's JSON document: ``schema_version`` and ``instlod`` (the
    version) first, then ``doc``'s keys."""
    import json  # noqa: PLC0415

    from instlod import __version__  # noqa: PLC0415

    click.echo(json.dumps({"schema_version": SCHEMA_VERSION, "instlod": __version__, **doc}, indent=2,
                          sort_keys=True))


def check_writable(path, what: str) -> None:
    """Raise :class:`~instlod.runtime.errors.OutputError` now, before any work, if ``path`` (a file
    to write, or a folder to create) could not be written: its nearest existing ancestor is not a
    folder in which a file can be created.  Leaves nothing behind."""
    import os  # noqa: PLC0415
    import tempfile  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    from instlod.runtime.errors import OutputError  # noqa: PLC0415

    p = Path(path)
    if p.is_dir() and what != "folder":
        raise OutputError(f"{p}: cannot write the {what} (it is a folder)")
    parent = p if what == "folder" else p.parent
    anc = parent if str(parent) else Path(".")
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"{p}: cannot write the {what} ({anc} is not a folder)")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{p}: cannot write the {what} ({anc} is not writable)")
    try:  # access() says yes to root everywhere: try it (an unnamed file, gone when closed)
        tempfile.TemporaryFile(dir=anc).close()
    except OSError as err:
        raise OutputError(f"{p}: cannot write the {what} ({anc} is not writable)") from err


class Command(click.Command):
    """A subcommand whose :class:`~instlod.runtime.errors.UsageError` (arguments that cannot be used
    together, found by the library) is shown as click's usage error, exit 2."""

    def invoke(self, ctx):
        from instlod.runtime.errors import UsageError  # noqa: PLC0415

        try:
            return super().invoke(ctx)
        except UsageError as err:
            raise click.UsageError(str(err), ctx=ctx) from err
