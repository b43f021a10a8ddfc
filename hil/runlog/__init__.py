"""The run log: MCAP recording and everything that reads a log back.

Holds :mod:`hil.runlog.recording` (the crash-safe MCAP writer), :mod:`hil.runlog.topics`
(the topics, their schemas and the shapes Foxglove reads), :mod:`hil.runlog.live` (the
live view over the Foxglove WebSocket protocol, a sink of the writer),
:mod:`hil.runlog.mcap_read` (a log to arrays), :mod:`hil.runlog.contents` (its
metadata, stop event and frames decoded), :mod:`hil.runlog.info`, the offline replays
:mod:`hil.runlog.verify` and :mod:`hil.runlog.counterfactual` (both on
:mod:`hil.runlog.rebuild`), :mod:`hil.runlog.bus_replay` (frames re-sent on a bus,
ending with :mod:`hil.runlog.drive_stop`), :mod:`hil.runlog.sim_info` (a ``hil sim``
log),
:mod:`hil.runlog.plotting` and :mod:`hil.runlog.export`.

May import :mod:`hil.errors`, :mod:`hil.rig`, :mod:`hil.control` and :mod:`drivers`;
never runs, campaigns or the CLI.
"""
