"""The simulated rig as a process of its own: ``hil sim``, the stand-in for a whole rig.

Holds :mod:`hil.sim.sim_process` (``hil sim``: the simulated card on a pty, an emulated
slcan adapter or vcan0 (:mod:`hil.sim.sim_transport`), held until the first enable
(:mod:`hil.sim.sim_hold`), with its own log (:mod:`hil.sim.sim_log`)). The scripted
person at the rig (``--operator``, :mod:`sim_backend.operator`) is configured here, on
the sim's side only: the host's procedures (:mod:`hil.run`) know no stand-in for a
person, as they cannot at a real rig.

May import :mod:`hil.errors`, :mod:`hil.provenance`, :mod:`hil.rig`, :mod:`hil.control`,
:mod:`hil.runlog` and :mod:`sim_backend`; never :mod:`hil.run`, campaigns or the CLI.
"""
