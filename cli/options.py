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


def _limits(ctx, param, value):
    from instlod.runtime import limits  # noqa: PLC0415

    try:
        return limits.parse(value)
    except ValueError as err:
        raise click.BadParameter(str(err), ctx=ctx, param=param) from None


limit = click.option(
    "--limit", "limits", multiple=True, metavar="NAME=N", callback=_limits,
    help="Raise (or lower) a limit on what an input may declare, e.g. --limit pixels=1e8 --limit "
         "pack-bytes=4GiB. Names: pixels, triangles, source-bytes, blob-bytes, pack-bytes, instances, "
         "terrain-samples, frame-rays (defaults: docs/pipeline.md).")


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
    from instlod.runtime.pack import json_safe  # noqa: PLC0415

    # Valid JSON whatever a manifest held: non-finite numbers are null (and NaN is never written).
    click.echo(json.dumps(json_safe({"schema_version": SCHEMA_VERSION, "instlod": __version__, **doc}), indent=2,
                          sort_keys=True, allow_nan=False))


def check_writable(path, what: str) -> None:
    """Raise :class:`~instlod.runtime.errors.OutputError` now, before any work, if ``path`` (a file
    to write, or a folder to create) could not be written (:func:`instlod.runtime.pack.check_writable`)."""
    from instlod.runtime.pack import check_writable as check  # noqa: PLC0415

    check(path, what)


class Command(click.Command):
    """A subcommand whose :class:`~instlod.runtime.errors.UsageError` (arguments that cannot be used
    together, found by the library) is shown as click's usage error, exit 2."""

    def invoke(self, ctx):
        from instlod.runtime.errors import UsageError  # noqa: PLC0415

        try:
            return super().invoke(ctx)
        except UsageError as err:
            raise click.UsageError(str(err), ctx=ctx) from err
