"""The rig: its configuration (rig TOML files, presets) and how to reach it.

Holds :mod:`hil.rig.config` (frozen dataclasses loaded from rig files, ``--set``
overrides), the preset rig files in ``rigs/``, :mod:`hil.rig.backends` (a backend URI to
an open card: the simulated rig on vcan, or a real card through :mod:`drivers`) and
:mod:`hil.rig.doctor` (``hil doctor``: probe a backend).

May import :mod:`hil.errors`, :mod:`drivers`, :mod:`sim_backend` and
:mod:`firmware_protocol`; never another room of :mod:`hil`.
"""
