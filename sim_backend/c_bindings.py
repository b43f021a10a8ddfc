"""The ctypes face of the C card firmware (``firmware_protocol/c/hil_card.h``).

The C structures (:class:`CConfig`, :class:`CStats`, and :mod:`sim_backend.c_structs`'
:class:`CFrame` and :class:`CEvent`; the HAL's, ``CHal`` and its function-pointer
types, are :mod:`sim_backend.c_hal`'s: all re-exported here), the event and cause
codes, and
:func:`load_library`, which builds the library on first use
(:func:`firmware_protocol.c_build.build_shared`, cached by a hash of the sources) unless
``$HIL_CFIRMWARE_LIB`` names a prebuilt one, loads it and declares every function's
signature. :class:`sim_backend.c_firmware.CFirmware` is the card built on these.

The layouts here are the header's: a change of one of the C structs must be made here
too (tests/sim_backend/test_c_firmware.py drives every function through them).
"""

from __future__ import annotations

import ctypes
import enum
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from firmware_protocol import c_build
from sim_backend.c_structs import CEvent, CFrame

if TYPE_CHECKING:
    from sim_backend.c_hal import (
        CHal,
        DriveEnableFn,
        DriveSetpointFn,
        EventFn,
        LatchFn,
        NowUsFn,
        ReadLimitsFn,
        SendFn,
    )

__all__ = [
    "DECODE_ERROR_TEXT",
    "LIBRARY_ENV",
    "CConfig",
    "CEvent",
    "CFirmwareUnavailable",
    "CFrame",
    "CHal",
    "CStats",
    "DriveEnableFn",
    "DriveSetpointFn",
    "EventFn",
    "EventKind",
    "FaultCause",
    "LatchFn",
    "NowUsFn",
    "ReadLimitsFn",
    "SendFn",
    "build_sim_library",
    "limit_bits",
    "load_library",
    "load_sim_library",
]

LIBRARY_ENV: Final = "HIL_CFIRMWARE_LIB"
"""Environment variable naming a prebuilt library (skips the compiler)."""

SIM_LIBRARY_ENV: Final = "HIL_CSIM_LIB"
"""Environment variable naming a prebuilt library of the compiled sim (the card and the
plant, :mod:`sim_backend.c_sim`)."""

SIM_FLAGS: Final = (
    "-ffp-contract=off",
    "-fno-fast-math",
    "-fno-builtin-sin",
    "-fno-builtin-cos",
    "-fno-builtin-tanh",
)
"""The compiled sim's floats are the Python sim's: no fused multiply-add, no fast-math, and
sin/cos/tanh called as written (the C library's, which CPython's math calls; GCC would
otherwise merge a sin and a cos of one angle into one sincos call)."""


class CFirmwareUnavailable(RuntimeError):
    """The C firmware cannot be built or loaded (no C compiler, a failed build)."""


_u8, _u16, _u32, _i32 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_int32


class CConfig(ctypes.Structure):
    """``hil_card_config_t``: what the card announces and its boot watchdog timeout."""

    _fields_ = [
        ("node_id", _u8),
        ("boot_counter", _u8),
        ("drive_mask", _u8),
        ("fw_major", _u8),
        ("fw_minor", _u8),
        ("fw_patch", _u8),
        ("proto_major", _u8),
        ("proto_minor", _u8),
        ("watchdog_ms", _u16),
    ]


class CStats(ctypes.Structure):
    """``hil_card_stats_t``: the card's counters since its boot."""

    _fields_ = [
        (name, _u32)
        for name in (
            "frames_rx",
            "malformed",
            "foreign",
            "ignored_frames",
            "ignored_commands",
            "syncs",
            "commands",
            "faults_latched",
            "tx_failed",
        )
    ]


class EventKind(enum.IntEnum):
    """``HIL_EVENT_*``: the kind of a :class:`CEvent`."""

    FAULT = 1
    ENABLE = 2
    DISABLE = 3
    CLEAR = 4
    MALFORMED = 5
    TX_FAILED = 6
    HOMING = 7
    RELEASE = 8


class FaultCause(enum.IntEnum):
    """``HIL_CAUSE_*``: why a fault was latched (``CEvent.cause``)."""

    WATCHDOG = 1
    LIMIT = 2
    ESTOP = 3
    PORT = 4


DECODE_ERROR_TEXT: Final = {
    1: "not an 11-bit id",
    2: "node id 0",
    3: "unknown function",
    4: "wrong length",
    5: "field out of range",
}
"""A MALFORMED event's ``code`` (``-HIL_ERR_*``) in words."""


#: The HAL's types, :mod:`sim_backend.c_hal`'s ``__all__``, re-exported: made at first use
#: (by :class:`sim_backend.c_firmware.CFirmware`; the compiled sim's HAL is in C).
_HAL_NAMES: Final = frozenset(
    "CHal DriveEnableFn DriveSetpointFn EventFn LatchFn NowUsFn ReadLimitsFn SendFn".split()
)


def __getattr__(name: str) -> Any:
    """A HAL type of :mod:`sim_backend.c_hal`, imported when first asked for (PEP 562)."""
    if name in _HAL_NAMES:
        from sim_backend import c_hal

        return getattr(c_hal, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def limit_bits(axis: int, limit_min: bool, limit_max: bool) -> int:
    """The ``read_limits`` bits of one axis' switches (``HIL_LIMIT_MIN/MAX(axis)``)."""
    return (1 << axis if limit_min else 0) | (0x10 << axis if limit_max else 0)


_LIB_LOCK = threading.Lock()
_LIBS: dict[str, ctypes.CDLL] = {}


def _declare(lib: ctypes.CDLL) -> None:
    """The card's functions that read it (the compiled sim's card too: CSim's accessors
    are CFirmware's)."""
    p = ctypes.c_void_p
    signatures: dict[str, tuple[Any, list[Any]]] = {
        "hil_card_state": (_u8, [p]),
        "hil_card_fault_mask": (_u8, [p]),
        "hil_card_enabled_mask": (_u8, [p]),
        "hil_card_fault_of": (_u8, [p, _u8]),
        "hil_card_watchdog_ms": (_u16, [p]),
        "hil_card_last_host_heartbeat": (ctypes.c_int, [p]),
        "hil_card_get_stats": (None, [p, ctypes.POINTER(CStats)]),
    }
    for name, (restype, argtypes) in signatures.items():
        fn = getattr(lib, name)
        fn.restype = restype
        fn.argtypes = argtypes


def _declare_hal(lib: ctypes.CDLL) -> None:
    """The card's functions that run it on a HAL of Python callbacks (CFirmware's; the
    compiled sim's card runs on its C plant, through ``hil_sim_*``)."""
    from sim_backend.c_hal import CHal

    p = ctypes.c_void_p
    signatures: dict[str, tuple[Any, list[Any]]] = {
        "hil_card_sizeof": (ctypes.c_size_t, []),
        "hil_card_init": (ctypes.c_int, [p, ctypes.POINTER(CHal), ctypes.POINTER(CConfig)]),
        "hil_card_start": (None, [p]),
        "hil_card_rx": (None, [p, ctypes.POINTER(CFrame)]),
        "hil_card_poll": (None, [p]),
        "hil_card_us_until_due": (_u32, [p, _u32]),
        "hil_card_fault": (ctypes.c_int, [p, _u8, _u8]),
    }
    for name, (restype, argtypes) in signatures.items():
        fn = getattr(lib, name)
        fn.restype = restype
        fn.argtypes = argtypes


def _declare_sim(lib: ctypes.CDLL) -> None:
    p = ctypes.c_void_p
    i64 = ctypes.c_int64
    signatures: dict[str, tuple[Any, list[Any]]] = {
        "hil_sim_sizeof": (ctypes.c_size_t, []),
        "hil_sim_init": (
            ctypes.c_int,
            [p, p, p, p, ctypes.POINTER(CConfig), p, _u32, p, _u32, p, _u32],
        ),
        "hil_sim_rx_raw": (ctypes.c_int, [p, _u16, _u8, ctypes.c_char_p, _u32, i64]),
        "hil_sim_advance_to": (ctypes.c_int, [p, i64]),
        "hil_sim_set_buffers": (None, [p, p, _u32, p]),
        "hil_sim_set_operator": (None, [p, p, p]),
        "hil_sim_rx_batch": (ctypes.c_int, [p, _u32, i64]),
        "hil_sim_rx_pending": (ctypes.c_int, [p]),
        "hil_sim_reboot": (ctypes.c_int, [p, _u8]),
        "hil_sim_fault": (ctypes.c_int, [p, _u8, _u8, ctypes.POINTER(ctypes.c_int)]),
        "hil_sim_noise_compact": (_u32, [p]),
        "hil_sim_card": (p, [p]),
        "hil_sim_ticks": (i64, [p]),
        "hil_sim_enabled": (ctypes.c_int, [p]),
        "hil_sim_n_events": (_u32, [p]),
        "hil_sim_truth": (None, [p, p]),
        "hil_sim_truth_for": (ctypes.c_int, [p, _u16, p]),
        "hil_sim_state": (None, [p, p]),
        "hil_sim_set_state": (None, [p, *[ctypes.c_double] * 6]),
    }
    for name, (restype, argtypes) in signatures.items():
        fn = getattr(lib, name)
        fn.restype = restype
        fn.argtypes = argtypes


def _sim_source() -> Path:
    return Path(__file__).resolve().with_name("c") / "hil_sim.c"


#: build_sim_library's answers in this process, by what they depend on (_build_key): a
#: campaign builds a CSim every run, and hashing the C sources each time cost ~1-2 ms
#: (listing and stat'ing them ~0.2 ms).
_BUILT: dict[tuple[Any, ...], Path] = {}


def _build_key(out_dir: Path | None, werror: bool) -> tuple[Any, ...]:
    """What the library's name depends on within a process: the directory, -Werror,
    $CC, PATH (the compiler found) and the cache directory's variables. The C sources
    and headers are read (hashed by :func:`firmware_protocol.c_build.build_shared`) at
    the first build of a key in the process and not looked at again: the ctypes
    declarations of this module, which must match them, are also the ones the process
    imported; an edit of the C sources is built by the next process (as an edit of the
    Python sources is run by it)."""
    env = tuple(os.environ.get(v) for v in ("CC", "PATH", "HIL_CACHE_DIR", "XDG_CACHE_HOME"))
    return (str(out_dir), werror, env)


def build_sim_library(out_dir: Path | None = None, *, werror: bool = False) -> Path:
    """Compile the compiled sim's library (or reuse an identical earlier build): the card's
    sources and ``sim_backend/c/hil_sim.c`` with :data:`SIM_FLAGS`.

    Raises:
        firmware_protocol.c_build.CCompilerUnavailable: no C compiler.
        firmware_protocol.c_build.CBuildError: the compiler failed.
    """
    key = _build_key(out_dir, werror)
    built = _BUILT.get(key)
    if built is not None and built.is_file():
        return built
    built = _build_sim_library(out_dir, werror)
    _BUILT[key] = built
    return built


def _build_sim_library(out_dir: Path | None, werror: bool) -> Path:
    return c_build.build_shared(
        out_dir,
        extra_sources=(_sim_source(),),
        extra_flags=SIM_FLAGS,
        werror=werror,
        libraries=("m",),
        prefix="libhilsim",
        what="the compiled sim (--sim c)",
    )


def load_sim_library(path: str | Path | None = None) -> ctypes.CDLL:
    """The compiled sim (the C card and the plant, ``sim_backend/c/hil_sim.c``) as a
    loaded library: built with :data:`SIM_FLAGS` on first use, then cached.

    Args:
        path: a prebuilt library; None: ``$HIL_CSIM_LIB`` if set, else build.

    Raises:
        CFirmwareUnavailable: no C compiler, the build failed, or the library cannot
            be loaded.
    """
    if path is None:
        env = os.environ.get(SIM_LIBRARY_ENV)
        path = Path(env) if env else None
    with _LIB_LOCK:
        try:
            built = Path(path) if path is not None else build_sim_library()
        except (c_build.CCompilerUnavailable, c_build.CBuildError, OSError) as err:
            raise CFirmwareUnavailable(str(err)) from err
        key = "sim:" + str(built)
        lib = _LIBS.get(key)
        if lib is None:
            try:
                lib = ctypes.CDLL(str(built))
                _declare(lib)
                _declare_sim(lib)
            except (OSError, AttributeError) as err:
                raise CFirmwareUnavailable(f"cannot load the compiled sim {built}: {err}") from err
            _LIBS[key] = lib
        return lib


def load_library(path: str | Path | None = None) -> ctypes.CDLL:
    """The C firmware as a loaded library (built on first use, then cached).

    Args:
        path: a prebuilt library; None: ``$HIL_CFIRMWARE_LIB`` if set, else build
            (:func:`firmware_protocol.c_build.build_shared`, cached by source hash).

    Raises:
        CFirmwareUnavailable: no C compiler, the build failed, or the library cannot
            be loaded.
    """
    if path is None:
        env = os.environ.get(LIBRARY_ENV)
        path = Path(env) if env else None
    with _LIB_LOCK:
        try:
            built = Path(path) if path is not None else c_build.build_shared()
        except (c_build.CCompilerUnavailable, c_build.CBuildError, OSError) as err:
            raise CFirmwareUnavailable(str(err)) from err
        key = str(built)
        lib = _LIBS.get(key)
        if lib is None:
            try:
                lib = ctypes.CDLL(key)
                _declare(lib)
                _declare_hal(lib)
            except (OSError, AttributeError) as err:
                raise CFirmwareUnavailable(f"cannot load the C firmware {key}: {err}") from err
            _LIBS[key] = lib
        return lib
