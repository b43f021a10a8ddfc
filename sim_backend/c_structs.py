"""The frames and events the C card exchanges with its port: ``hil_frame_t`` and
``hil_event_t`` (``firmware_protocol/c/hil_card.h``) as ctypes structures.

Their own module, re-exported by :mod:`sim_backend.c_bindings`: both the card's ctypes
face (c_bindings) and its HAL of Python callbacks (:mod:`sim_backend.c_hal`, imported
only by the C card on the Python plant) take them.
"""

from __future__ import annotations

import ctypes

__all__ = ["CEvent", "CFrame"]

_u8, _u16, _u32 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32


class CFrame(ctypes.Structure):
    """``hil_frame_t``: an 11-bit id, a length and up to 8 data bytes."""

    _fields_ = [("id", _u16), ("dlc", _u8), ("data", _u8 * 8)]


class CEvent(ctypes.Structure):
    """``hil_event_t``: what the card did (:class:`EventKind`), for the port's log."""

    _fields_ = [
        ("kind", _u8),
        ("axis", _u8),
        ("code", _u8),
        ("mask", _u8),
        ("cause", _u8),
        ("reason", _u8),
        ("can_id", _u16),
        ("time_us", _u32),
    ]
