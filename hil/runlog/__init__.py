"""The run log: MCAP recording and everything that reads a log back.

Holds :mod:`hil.runlog.recording` (the crash-safe MCAP writer),
:mod:`hil.runlog.mcap_read` (a log to arrays), :mod:`hil.runlog.info`,
:mod:`hil.runlog.replay` (verify, counterfactual, replay onto a bus),
:mod:`hil.runlog.plotting` and :mod:`hil.runlog.export`.

May import :mod:`hil.errors`, :mod:`hil.rig`, :mod:`hil.control` and :mod:`drivers`;
never runs, campaigns or the CLI.
"""
