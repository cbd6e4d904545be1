"""Options that several ``instlod`` subcommands share, defined once (rasterio's ``rio`` style).

Each is a decorator: ``@options.threads``.  Their values reach the command function under the names
given here (``threads``, ``arrangement``, ``as_json``, ``verbosity``).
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
