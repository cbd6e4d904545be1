"""The ``instlod`` command: one thin module per subcommand (``cmd_*.py``), registered here.

Subcommands import their heavy libraries when they run, not at start-up.  An :class:`InstlodError`
becomes one line on stderr and its ``exit_code``; nothing else is caught, so a bug still shows its
traceback.
"""
from __future__ import annotations

import sys

import click

from instlod.runtime import __version__
from instlod.runtime.errors import InstlodError


class InstlodGroup(click.Group):
    def invoke(self, ctx):
        import warnings  # noqa: PLC0415

        from instlod.runtime.errors import InstlodWarning  # noqa: PLC0415

        default_show = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, InstlodWarning):  # one line, as every warning of the command
                click.echo(f"instlod: warning: {message}", err=True)
            else:
                default_show(message, category, filename, lineno, file, line)

        try:
            with warnings.catch_warnings():
                warnings.showwarning = show
                return super().invoke(ctx)
        except InstlodError as err:
            from instlod.cli.progress import printable  # noqa: PLC0415

            # One line, whatever the message quotes (a file name or a manifest string can hold
            # newlines and terminal escape sequences).
            click.echo(f"instlod: error: {printable(' '.join(str(err).split()))}", err=True)
            sys.exit(err.exit_code)


def require_bake_extra(command: str) -> None:
    """One clear line, not a traceback, when the runtime-only install runs a bake-side command."""
    import importlib.util  # noqa: PLC0415

    missing = [m for m in ("pymeshlab", "trimesh", "xatlas", "pyrender", "OpenImageIO")
               if importlib.util.find_spec(m) is None]
    if missing:
        raise InstlodError(f"instlod {command} needs the bake extra (pip install \"instlod[bake]\"); "
                           f"missing: {', '.join(missing)}")


@click.group(cls=InstlodGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="instlod")
def main():
    """instlod: bake measured LOD packs and imposters; select and ray-trace them per instance."""


def _register():
    from instlod.cli import cmd_bake, cmd_info  # noqa: PLC0415

    main.add_command(cmd_bake.command)
    main.add_command(cmd_info.command)
    import importlib  # noqa: PLC0415

    for name in ("cmd_preview", "cmd_render", "cmd_bench", "cmd_plan", "cmd_export"):
        try:
            mod = importlib.import_module(f"instlod.cli.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"instlod.cli.{name}":
                raise
            continue
        main.add_command(mod.command)


_register()
