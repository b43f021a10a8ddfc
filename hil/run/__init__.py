"""The host's procedures: one closed-loop run end to end, and the sessions outside it.

Holds :mod:`hil.run.runner` (``run_once``: backend, controller, loop and recorder put
together), :mod:`hil.run.procedure` (a card session outside ``hil run``),
:mod:`hil.run.zero`, :mod:`hil.run.homing` and :mod:`hil.run.realtime`. They know no
stand-in for a person at the rig, as they cannot at a real one: the simulated rig's
scripted operator is configured on the sim's side (:mod:`hil.sim`, or the vcan backend's
own ``operator`` option in :mod:`hil.rig.backends`).

May import :mod:`hil.errors`, :mod:`hil.provenance`, :mod:`hil.rig`,
:mod:`hil.control` and :mod:`hil.runlog`; never :mod:`sim_backend`, :mod:`hil.sim`,
campaigns or the CLI.
"""
