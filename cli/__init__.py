"""instlod.cli: the ``instlod`` command (one thin module per subcommand, shared options in
:mod:`instlod.cli.options`).  Subcommands import their libraries when they run; ``info``, ``render``
and ``bench`` need only the runtime, ``bake`` and ``preview`` the bake extra."""
