"""hil: a hardware-in-the-loop driver and control stack for linear inverted-pendulum rigs.

The package is in rooms by role (``docs/architecture.md`` states who may import whom):
:mod:`hil.rig` (configuration, backends), :mod:`hil.control` (the loop, controllers,
safety), :mod:`hil.runlog` (MCAP logs and their readers), :mod:`hil.run` (one run end
to end), :mod:`hil.campaigns` (sweeps, experiments) and :mod:`hil.cli` (the commands).
:mod:`hil.errors` and :mod:`hil.provenance` are shared by all of them.
"""
