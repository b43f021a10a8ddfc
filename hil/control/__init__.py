"""The control path: the 200 Hz loop, the controllers, the estimator, safety, design.

Holds :mod:`hil.control.loop` (one cycle: SYNC, feedback, estimate, control, safety,
Command), :mod:`hil.control.controllers` (pure LQR and PIDNNC objects),
:mod:`hil.control.estimator`, :mod:`hil.control.safety`, :mod:`hil.control.model` (the
linearised rig) and :mod:`hil.control.design` (LQR design, controller construction).

May import :mod:`hil.errors`, :mod:`hil.rig` and :mod:`drivers`; never the run log,
runs, campaigns or the CLI.
"""
