"""The C card's hardware interface as Python callbacks: ``hil_hal_t``
(``firmware_protocol/c/hil_card.h``) and its function-pointer types, for
:class:`sim_backend.c_firmware.CFirmware` (the C card on the Python plant).

Re-exported by :mod:`sim_backend.c_bindings` (imported when first asked for). Its own
module: the compiled sim's card runs on the plant in C and has no Python HAL, so a run
on it does not make these eight ctypes types (~1 M instructions).
"""

from __future__ import annotations

import ctypes

from sim_backend.c_structs import CEvent, CFrame

__all__ = [
    "CHal",
    "DriveEnableFn",
    "DriveSetpointFn",
    "EventFn",
    "LatchFn",
    "NowUsFn",
    "ReadLimitsFn",
    "SendFn",
]

_u8, _u32, _i32 = ctypes.c_uint8, ctypes.c_uint32, ctypes.c_int32

NowUsFn = ctypes.CFUNCTYPE(_u32, ctypes.c_void_p)
"""``uint32_t now_us(void *ctx)``: the card clock, µs since boot."""
LatchFn = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(_i32))
"""``void latch_encoders(void *ctx, int32_t counts[4])``: all four counts at one instant."""
ReadLimitsFn = ctypes.CFUNCTYPE(_u8, ctypes.c_void_p)
"""``uint8_t read_limits(void *ctx)``: the pressed switches (:func:`limit_bits`)."""
DriveEnableFn = ctypes.CFUNCTYPE(None, ctypes.c_void_p, _u8, ctypes.c_bool)
"""``void drive_enable(void *ctx, uint8_t axis, bool enable)``."""
DriveSetpointFn = ctypes.CFUNCTYPE(None, ctypes.c_void_p, _u8, _u8, _i32)
"""``void drive_setpoint(void *ctx, uint8_t axis, uint8_t mode, int32_t setpoint_micro)``."""
SendFn = ctypes.CFUNCTYPE(ctypes.c_bool, ctypes.c_void_p, ctypes.POINTER(CFrame))
"""``bool send(void *ctx, const hil_frame_t *frame)``: queue a frame, false if full."""
EventFn = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(CEvent))
"""``void event(void *ctx, const hil_event_t *event)`` (optional in C)."""


class CHal(ctypes.Structure):
    """``hil_hal_t``: the port's hardware, as function pointers and their context."""

    _fields_ = [
        ("ctx", ctypes.c_void_p),
        ("now_us", NowUsFn),
        ("latch_encoders", LatchFn),
        ("read_limits", ReadLimitsFn),
        ("drive_enable", DriveEnableFn),
        ("drive_setpoint", DriveSetpointFn),
        ("send", SendFn),
        ("event", EventFn),
    ]
