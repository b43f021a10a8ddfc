"""``python -m hil.cli``: the ``hil`` command."""

from hil.cli.app import main

main()
