"""The command line: the ``hil`` click group and its commands, the live display.

Holds :mod:`hil.cli.app` (the group, ``run``, ``design``, ``doctor``, ``experiment``),
:mod:`hil.cli.logs` (``info``, ``replay``, ``plot``, ``export``), :mod:`hil.cli.sim`
(``hil sim``), :mod:`hil.cli.sweep` (``hil sweep``), :mod:`hil.cli.common` (the options
shared by several commands, errors to exit codes) and :mod:`hil.cli.ui` (rich output).

May import every other room of :mod:`hil`; nothing in :mod:`hil` imports it. Commands
register one way: :mod:`hil.cli.app` names the others' commands in its group
(``LAZY_SUBCOMMANDS``, each module imported when its command is asked for).
"""
