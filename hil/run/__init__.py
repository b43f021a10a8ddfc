"""One run end to end: the host's closed-loop run and the simulated rig as a process.

Holds :mod:`hil.run.runner` (``run_once``: backend, controller, loop and recorder put
together) and :mod:`hil.run.sim_process` (``hil sim``: the simulated card on a pty,
an emulated slcan adapter or vcan0 (:mod:`hil.run.sim_transport`), with its own log
(:mod:`hil.run.sim_log`)).

May import :mod:`hil.errors`, :mod:`hil.provenance`, :mod:`hil.rig`,
:mod:`hil.control` and :mod:`hil.runlog`; never campaigns or the CLI.
"""
