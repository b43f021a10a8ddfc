"""The simulated card compiled: the C card on the rig's physics in C, one call a frame.

:class:`CSim` is a drop-in for :class:`sim_backend.firmware.CardFirmware` (the same
constructor, ``handle``/``advance_to`` and accessors: a
:class:`sim_backend.firmware_api.Firmware`) in which the card's firmware
(``firmware_protocol/c/hil_card.c``, as :class:`sim_backend.c_firmware.CFirmware` runs it)
*and* the plant (the RK4 physics of :mod:`sim_backend.physics` and
:mod:`sim_backend.integration`: servo, rail, friction, encoders) run in C
(``sim_backend/c/hil_sim.c``). Each received frame is one call into the library: a Sync
in lockstep advances the plant one period (the card polled between runs of sub-steps, as
in CFirmware), latches and answers; the frames the card sends, its events and the latched
ground truth come back in buffers. No call goes back into Python on the way.

The floats are the Python sim's, bit for bit: the C code has the Python expressions in
the same order, built with :data:`sim_backend.c_bindings.SIM_FLAGS` (no fused multiply-add,
no fast-math); the constants (the model's, the servo's exponentials) are computed by the
Python classes and handed over. The encoder noise is the numpy generator's: drawn in
blocks of :data:`NOISE_BLOCK` into a buffer the C latch reads in order (a block draw
gives the same numbers as one draw at a time; tests/sim_backend/test_c_sim.py holds it).

A scripted operator (:mod:`sim_backend.operator`: the hands that raise or swing the pole
and push the cart off a switch) is carried out in C too, as
:class:`sim_backend.operator.Hands` does (its events' messages are
:func:`sim_backend.operator.note_text`'s). What it does not cover
(:func:`unsupported`): more than :data:`MAX_PULSES` force pulses; for those the caller
keeps the Python sim (``hil.rig.backends`` says so in one log line).

The library is compiled on first use with the machine's C compiler and cached
(:func:`sim_backend.c_bindings.load_sim_library`, or ``$HIL_CSIM_LIB``); without one,
construction raises :class:`CFirmwareUnavailable`.
"""

from __future__ import annotations

import ctypes
import math
import struct
from collections import OrderedDict, deque
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Final

from firmware_protocol.messages import (
    AXIS_COUNT,
    PROTOCOL_VERSION,
    FaultCode,
    MessageId,
)
from sim_backend.c_bindings import (
    CConfig,
    CEvent,
    CFirmwareUnavailable,
    CFrame,
    CStats,
    load_sim_library,
)
from sim_backend.c_firmware import CFirmware
from sim_backend.c_sim_setup import MAX_PULSES, operator_numbers, sim_numbers
from sim_backend.card_setup import card_setup
from sim_backend.card_types import (
    DEFAULT_WATCHDOG_TIMEOUT_MS,
    CardEvent,
    Frame,
    InitialState,
)
from sim_backend.params import SimParams
from sim_backend.plant_state import PlantState

if TYPE_CHECKING:  # a card without faults or operator runs without their modules
    from sim_backend.card_stats import FirmwareStats
    from sim_backend.fault_plan import Fault, FaultPlan
    from sim_backend.operator import ScriptedOperator
    from sim_backend.physics import CartPendulum
    from sim_backend.pulse import PulseDisturbance
    from sim_backend.truth import Truth

__all__ = ["MAX_PULSES", "NOISE_BLOCK", "CFirmwareUnavailable", "CSim", "unsupported"]

NOISE_BLOCK: Final = 4096
"""Encoder-noise samples drawn at a time."""

_TRUTH_LEN: Final = 13
_OUT_CAP: Final = 4096
_EV_CAP: Final = 1024
_EVENTS: Final = 0x10000
_NOISE_LOW: Final = 0x20000
_OVERFLOW: Final = 0x40000
_NO_NOISE: Final = 0x80000
_SHORT: Final = 0x100000  # HIL_SIM_SHORT: a frame out has fewer than 8 data bytes
_FLAGS: Final = _EVENTS | _NOISE_LOW | _OVERFLOW | _NO_NOISE
_FRAME_SIZE: Final = ctypes.sizeof(CFrame)
_OPERATOR_NOTE: Final = 100  # HIL_SIM_EVENT_OPERATOR
_FRAME_IN: Final = struct.Struct("<HB8sx")  # hil_frame_t: id, dlc, data[8], padding
# A frame, then the id of the next slot: HIL_SIM_END_ID, where hil_sim_rx_pending stops.
_FRAME_IN_END: Final = struct.Struct("<HB8sxH")
_END_ID: Final = 0xFFFE
_IN_CAP: Final = 64
_LAST_LATCH: Final = struct.Struct(f"<{_TRUTH_LEN + 1}d")
# A frame of 8 data bytes (as every frame of a Sync's answer): its id and data.
_EIGHT_BYTE_FRAME: Final = struct.Struct("<H1x8s1x")
_DRIVE_MASK: Final = 0x01
# Real time: at most this many sub-steps per call, so that a long gap's heartbeats fit
# the frame buffer (10 s: 100 of them).
_MAX_ADVANCE_S: Final = 10.0


class CSimEvent(ctypes.Structure):
    """``hil_sim_event_t``: a card event and the instant's ticks, cart and watchdog."""

    _fields_ = [
        ("ev", CEvent),
        ("ticks", ctypes.c_int64),
        ("x_m", ctypes.c_double),
        ("wd_ms", ctypes.c_uint16),
    ]


def unsupported(
    disturbances: Sequence[PulseDisturbance] = (), operator: ScriptedOperator | None = None
) -> str | None:
    """Why the compiled sim cannot run this scenario (None: it can)."""
    if len(disturbances) > MAX_PULSES:
        return f"more than {MAX_PULSES} force pulses run in the Python sim"
    return None


class CSim(CFirmware):
    """The compiled sim; :class:`sim_backend.firmware.CardFirmware`'s interface (see there
    for the arguments).

    Args:
        library: a prebuilt library to load (see :func:`load_sim_library`).

    Raises:
        ValueError: as :class:`CardFirmware`, and for what :func:`unsupported` names.
        CFirmwareUnavailable: the library cannot be built or loaded.
    """

    COMPILED: ClassVar[bool] = True
    """The card and its plant are compiled (``hil.rig.backends`` names it in the run's
    backend)."""

    QUEUES_COMMANDS: ClassVar[bool] = True
    """:meth:`handle` queues a lockstep Command for the next frame (link_node's deferred_ids)."""

    def __init__(
        self,
        params: SimParams,
        *,
        node_id: int | None = None,
        lockstep: bool = True,
        seed: int = 0,
        initial_state: InitialState | None = None,
        initial_angle_rad: float | None = None,
        protocol_version: tuple[int, int] = PROTOCOL_VERSION,
        fw_version: tuple[int, int, int] = (1, 1, 0),
        boot_counter: int = 1,
        disturbances: Sequence[PulseDisturbance] = (),
        watchdog_timeout_ms: int = DEFAULT_WATCHDOG_TIMEOUT_MS,
        faults: FaultPlan | Sequence[str | Fault] | None = None,
        library: str | Path | None = None,
        operator: ScriptedOperator | None = None,
    ) -> None:
        why = unsupported(disturbances, operator)
        if why is not None:
            raise ValueError(f"the compiled sim cannot run this: {why}")
        setup = card_setup(
            params,
            plant=PlantState,  # checked and placed; it moves in C (no Python integrator)
            node_id=node_id,
            protocol_version=protocol_version,
            fw_version=fw_version,
            boot_counter=boot_counter,
            watchdog_timeout_ms=watchdog_timeout_ms,
            initial_state=initial_state,
            initial_angle_rad=initial_angle_rad,
            seed=seed,
            faults=faults,
        )
        node, boot = setup.node_id, setup.boot_counter
        self._proto = setup.protocol_version
        self._fw = setup.fw_version
        self._default_wd_ms = setup.watchdog_ms
        self.params = params
        self.node_id = node
        self.lockstep = bool(lockstep)
        self._rng = setup.rng
        self._fault_injector = setup.fault_injector
        self._hands = None
        self._lib = lib = load_sim_library(library)

        self._rk4_hz = params.rk4_hz
        self._h_s = 1.0 / params.rk4_hz
        self._us_per_tick = 1e6 / params.rk4_hz
        self._boot = boot
        self._boot_tick = 0
        self._max_advance = max(1, round(_MAX_ADVANCE_S * params.rk4_hz))
        self._events: deque[CardEvent] = deque(maxlen=10_000)
        self._event_count = 0  # every event noted (event_count: /sim/events as they happen)
        self._port_message = ""
        self._cleared_from: tuple[FaultCode, ...] = ()
        self._callback_error: BaseException | None = None
        self._malformed_logged = 0
        self._latched_faults = [FaultCode.NONE] * AXIS_COUNT
        self._truth: OrderedDict[int, Truth] = OrderedDict()  # unused: the library's history
        self._truth_type: type[Truth] | None = None  # imported by the first _truth_of
        self._sync_id = MessageId.SYNC << 4 | node
        self._clear_fault_id = MessageId.CLEAR_FAULT << 4 | node
        self._stats_buf = CStats()
        self._stats_before_boot: FirmwareStats | None = None  # (CFirmware.stats)

        phys = setup.physics
        self._n_links = phys.n_links
        self._limit_m = params.rail.limit_switch_m
        self._template = phys  # a copy of the plant's parameters, for :attr:`physics`
        self._out_buf = (CFrame * _OUT_CAP)()
        self._out_addr = ctypes.addressof(self._out_buf)
        self._ev_buf = (CSimEvent * _EV_CAP)()
        self._truth_buf = (ctypes.c_double * _TRUTH_LEN)()
        self._truth_addr = ctypes.addressof(self._truth_buf)
        positions = 1 + phys.n_links
        noisy = any(e.noise_counts > 0.0 for e in phys.encoders[:positions])
        self._noise: Any = ()  # no noise: no buffer, and no numpy imported
        if noisy:
            import numpy as np

            self._noise = np.zeros(NOISE_BLOCK, dtype=np.float64)
            self._rng.standard_normal(out=self._noise)

        size = int(lib.hil_sim_sizeof())
        self._sim_buf = (ctypes.c_uint64 * ((size + 7) // 8))()
        self._sim = ctypes.addressof(self._sim_buf)
        dp, ip, forces = sim_numbers(params, phys, disturbances, self.lockstep)
        config = CConfig(node, boot, _DRIVE_MASK, *self._fw, *self._proto, self._default_wd_ms)
        self._config = config
        rc = lib.hil_sim_init(
            self._sim,
            ctypes.addressof(dp),
            ctypes.addressof(ip),
            ctypes.addressof(forces),
            ctypes.byref(config),
            self._out_addr,
            _OUT_CAP,
            ctypes.addressof(self._ev_buf),
            _EV_CAP,
            self._noise.ctypes.data if noisy else None,
            len(self._noise),
        )
        if rc != 0:
            raise RuntimeError(f"hil_sim_init failed ({rc})")
        self._operator = operator
        if operator is not None:
            op, oi = operator_numbers(operator, params.rk4_hz)
            lib.hil_sim_set_operator(self._sim, ctypes.addressof(op), ctypes.addressof(oi))
        self._card_p = ctypes.c_void_p(lib.hil_sim_card(self._sim))
        self._sim_p = ctypes.c_void_p(self._sim)
        # Frames in go through a buffer: a valid Command, which the card answers with
        # nothing, waits there for the next frame (a cycle is one call, with its Sync).
        self._in_buf = (CFrame * _IN_CAP)()
        # the last latch's truth and seq, read without a call (truth_dict_for)
        self._last_buf = (ctypes.c_double * (_TRUTH_LEN + 1))()
        self._last_unpack = _LAST_LATCH.unpack_from
        lib.hil_sim_set_buffers(
            self._sim,
            ctypes.addressof(self._in_buf),
            _IN_CAP,
            ctypes.addressof(self._last_buf),
        )
        self._iter8 = _EIGHT_BYTE_FRAME.iter_unpack
        self._pack_in = _FRAME_IN.pack_into
        self._pack_in_end = _FRAME_IN_END.pack_into
        self._rx_pending = lib.hil_sim_rx_pending
        self._pending = 0
        self._command_id = MessageId.COMMAND << 4 | node
        self._out_view = memoryview(self._out_buf).cast("B")
        self._batch = lib.hil_sim_rx_batch
        self._truth_for_fn = lib.hil_sim_truth_for
        self._truth_p = ctypes.c_void_p(self._truth_addr)

    # --- what a call gives back ---------------------------------------------------------

    def _collect(self, rc: int) -> list[Frame]:
        """The frames of the last call (and its events, the noise refill)."""
        if rc < 0:
            raise RuntimeError(f"the compiled sim failed ({rc})")
        n = rc & 0xFFFF
        out: list[Frame] = []
        if n:
            if not rc & _SHORT:
                # A Sync's answer: every frame 8 bytes long (the library says so), so
                # the buffer itself unpacks to the (id, data) tuples, in C.
                out = list(self._iter8(self._out_view[: n * _FRAME_SIZE]))
            else:
                size = n * _FRAME_SIZE
                raw = self._out_view[:size].tobytes()
                out = [
                    (raw[i] | raw[i + 1] << 8, raw[i + 3 : i + 3 + raw[i + 2]])
                    for i in range(0, size, _FRAME_SIZE)
                ]
        if rc & _FLAGS:
            self._flags(rc)
        return out

    def _flush(self) -> None:
        """Hand the waiting Commands to the card (before the counters, a reboot, a fault)."""
        n = self._pending
        if n:
            self._pending = 0
            if self._collect(self._batch(self._sim_p, n, -1)):
                raise RuntimeError("the compiled sim answered a Command")

    def _flags(self, rc: int) -> None:
        if rc & _EVENTS:
            h_s = self._h_s
            for i in range(int(self._lib.hil_sim_n_events(self._sim))):
                rec = self._ev_buf[i]
                if rec.ev.kind == _OPERATOR_NOTE and self._operator is not None:
                    from sim_backend.operator import Note, note_text  # loaded with the operator

                    text = note_text(self._operator, Note(rec.ev.code), rec.x_m)
                    self._event("operator", text, rec.ticks * h_s)
                else:
                    self._on_event(rec.ev, rec.ticks * h_s, rec.x_m, rec.wd_ms)
        if rc & _NOISE_LOW:
            left = int(self._lib.hil_sim_noise_compact(self._sim))
            self._rng.standard_normal(out=self._noise[left:])
        if rc & (_OVERFLOW | _NO_NOISE):
            raise RuntimeError("the compiled sim's buffers overflowed")

    # --- public API (as CardFirmware) ---------------------------------------------------

    def handle(self, arb_id: int, data: bytes | bytearray, now_s: float = 0.0) -> list[Frame]:
        """Process one received frame and return the frames the card transmits (see
        :meth:`CardFirmware.handle`). Never raises for any frame content.

        In lockstep a valid Command for this card (answered with nothing, changing nothing
        the host sees before the next frame) goes to the library with the next frame.

        Raises:
            ValueError: real-time mode and ``now_s`` not finite.
        """
        t = type(data)
        if t is bytes or t is bytearray:
            n = len(data)
            if arb_id == self._sync_id and n == 2 and self.lockstep and type(arb_id) is int:
                # A lockstep Sync (once a cycle): valid as it stands (an int id), so
                # packed as it came, behind the Commands waiting, with the end mark.
                i = self._pending
                self._pending = 0
                self._pack_in_end(self._in_buf, i * _FRAME_SIZE, arb_id, 2, data, _END_ID)
                rc = self._rx_pending(self._sim_p)
                if rc >= 0 and not rc & (_SHORT | _FLAGS):
                    # _collect()'s usual case without its call: 8-byte frames, no flags
                    return list(self._iter8(self._out_view[: (rc & 0xFFFF) * _FRAME_SIZE]))
                return self._collect(rc)
            if (
                arb_id == self._command_id
                and n == 8
                and data[2] < AXIS_COUNT
                and data[3] <= 1
                and self.lockstep
                and type(arb_id) is int
            ):
                pending = self._pending
                self._pack_in(self._in_buf, pending * _FRAME_SIZE, arb_id, 8, data)
                self._pending = pending + 1
                if pending + 2 >= _IN_CAP:
                    self._flush()
                return []
            payload: bytes | bytearray = data
        elif isinstance(data, bytes | bytearray | memoryview):
            payload = bytes(data)
            n = len(payload)
        else:
            payload = b""
            n = 0xFF
        valid_id = type(arb_id) is int and 0 <= arb_id <= 0x7FF
        i = self._pending
        if self.lockstep:
            if arb_id == self._clear_fault_id and valid_id:
                self._cleared_from = self.faults
            self._pending = 0
            # The frame and the end mark after it in one pack, and a call with one
            # argument (ctypes converts each argument it is given: ~0.15 µs apiece).
            self._pack_in_end(
                self._in_buf,
                i * _FRAME_SIZE,
                arb_id if valid_id else 0xFFFF,
                n if n < 0xFF else 0xFF,
                payload,
                _END_ID,
            )
            return self._collect(self._rx_pending(self._sim_p))
        out = self.advance_to(now_s)
        target = math.floor(now_s * self._rk4_hz + 1e-9)
        if arb_id == self._clear_fault_id and valid_id:
            self._cleared_from = self.faults
        self._pending = 0
        self._pack_in(
            self._in_buf,
            i * _FRAME_SIZE,
            arb_id if valid_id else 0xFFFF,
            n if n < 0xFF else 0xFF,
            payload,
        )
        rc = self._batch(self._sim_p, i + 1, target)
        if out:
            out += self._collect(rc)
            return out
        return self._collect(rc)

    def advance_to(self, now_s: float) -> list[Frame]:
        """Real time: advance the plant to ``now_s`` (whole sub-steps) and return the
        frames produced meanwhile; a no-op returning ``[]`` in lockstep.

        Raises:
            ValueError: ``now_s`` not finite.
        """
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        out: list[Frame] = []
        if self.lockstep:
            return out
        target = math.floor(now_s * self._rk4_hz + 1e-9)
        lib, sim = self._lib, self._sim
        ticks = int(lib.hil_sim_ticks(sim))
        while target > ticks:
            ticks = min(target, ticks + self._max_advance)
            out += self._collect(lib.hil_sim_advance_to(sim, ticks))
        return out

    def _truth_of(self, values: Sequence[float]) -> Truth:
        x = values[1]
        lim = self._limit_m
        two = self._n_links == 2
        make = self._truth_type
        if make is None:  # (a run's log takes truth_record_for's dicts: no Truth)
            from sim_backend.truth import Truth

            make = self._truth_type = Truth
        return make(
            values[0],
            x,
            values[2],
            (values[3], values[4]) if two else (values[3],),
            (values[5], values[6]) if two else (values[5],),
            values[7],
            values[8],
            values[9] != 0.0,
            int(values[10]),
            x <= -lim,
            x >= lim,
            values[11],
        )

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at the Sync ``seq`` (mod 65536), or None."""
        if not self._truth_for_fn(self._sim_p, seq & 0xFFFF, self._truth_p):
            return None
        return self._truth_of(self._truth_buf[:])

    def truth_dict_for(self, seq: int) -> dict[str, Any] | None:
        """``truth_for(seq).to_dict()`` (the same dict, key for key), without the
        :class:`Truth` in between; None as :meth:`truth_for`."""
        record = self.truth_record_for(seq, 0.0)
        if record is not None:
            del record["k"], record["t"]
        return record

    def truth_record_for(self, k: int, t_s: float) -> dict[str, Any] | None:
        """``{"k": k, "t": t_s, **truth_dict_for(k)}`` made in one go (a run log's
        ``/sim/truth`` record: the caller's cycle and time first, no copy of the truth
        into it); None as :meth:`truth_for`."""
        v: Sequence[float] = self._last_unpack(self._last_buf)
        seq = k & 0xFFFF
        if v[_TRUTH_LEN] != seq:
            if not self._truth_for_fn(self._sim_p, seq, self._truth_p):
                return None
            v = self._truth_buf[:]
        x = v[1]
        lim = self._limit_m
        two = self._n_links == 2
        return {
            "k": k,
            "t": t_s,
            "t_s": v[0],
            "x_m": x,
            "xdot_mps": v[2],
            "theta_rad": [v[3], v[4]] if two else [v[3]],
            "thetadot_radps": [v[5], v[6]] if two else [v[5]],
            "cart_force_N": v[7],
            "a_ref_mps2": v[8],
            "drive_enabled": v[9] != 0.0,
            "at_stop": int(v[10]),
            "limit_min": x <= -lim,
            "limit_max": x >= lim,
            "v_ref_mps": v[11],
        }

    def truth(self) -> Truth:
        """Ground truth now."""
        self._lib.hil_sim_truth(self._sim, self._truth_addr)
        return self._truth_of(self._truth_buf[:])

    def reboot(self) -> None:
        """Simulate a card reset (as :meth:`CFirmware.reboot`): the C card is initialised
        again with ``boot_counter`` + 1; the plant keeps moving."""
        self._flush()
        self._boot = (self._boot + 1) & 0xFF
        self._boot_tick = int(self._lib.hil_sim_ticks(self._sim))
        self._stats_before_boot = self.stats
        self._latched_faults = [FaultCode.NONE] * AXIS_COUNT
        rc = self._lib.hil_sim_reboot(self._sim, self._boot)
        if rc < 0:
            raise RuntimeError(f"hil_card_init failed ({rc})")
        self._collect(rc)  # hil_card_init transmits nothing
        self._event("reboot", f"card rebooted, boot_counter={self._boot}, drive disabled")

    def inject_fault(self, axis: int, fault: FaultCode, message: str = "injected") -> list[Frame]:
        """Latch ``fault`` on ``axis`` as the port's ``hil_card_fault`` does (see
        :meth:`CFirmware.inject_fault`).

        Raises:
            ValueError: axis outside 0..3, or ``fault`` is NONE.
        """
        if not 0 <= axis < AXIS_COUNT:
            raise ValueError(f"axis must be 0..{AXIS_COUNT - 1}, got {axis!r}")
        fault = FaultCode(fault)
        if fault is FaultCode.NONE:
            raise ValueError("cannot inject FaultCode.NONE")
        self._flush()
        self._port_message = message
        card_rc = ctypes.c_int(0)
        out = self._collect(self._lib.hil_sim_fault(self._sim, axis, int(fault), card_rc))
        if card_rc.value != 0:
            raise ValueError(f"hil_card_fault refused axis {axis}, {fault.name} ({card_rc.value})")
        return out

    @property
    def physics(self) -> CartPendulum:
        """The plant now: a :class:`CartPendulum` copied from the library's state (for test
        harnesses and ``hil sim``'s hold). Its ``set_state`` places the card's plant too;
        anything else done to it stays in the copy."""
        from sim_backend.c_sim_plant import PlantCopy  # the Python plant, for a copy only

        state = (ctypes.c_double * 13)()
        self._lib.hil_sim_state(self._sim, state)
        t = self._template
        copy = PlantCopy(t.plant, t.servo, t.rail, t.encoders, t.rk4_hz)
        copy.owner = self
        n = self._n_links
        copy._n_sub = int(state[0])
        copy._x, copy._xd = state[1], state[2]
        copy._th = list(state[3 : 3 + n])
        copy._thd = list(state[5 : 5 + n])
        copy._a_lag, copy._a_eff, copy._v_ref = state[7], state[8], state[9]
        copy._drive = state[10] != 0.0
        copy._contact = int(state[11])
        return copy

    @property
    def stats(self) -> FirmwareStats:
        """A snapshot of the C card's frame counters, summed over its boots."""
        self._flush()
        return super().stats

    @property
    def time_s(self) -> float:
        """Simulation time, s (whole sub-steps since construction)."""
        return int(self._lib.hil_sim_ticks(self._sim)) * self._h_s

    @property
    def card_time_us(self) -> int:
        """The card clock, µs since the last boot, wrapped to u32."""
        ticks = int(self._lib.hil_sim_ticks(self._sim))
        return round((ticks - self._boot_tick) * self._us_per_tick) & 0xFFFF_FFFF

    @property
    def drive_enabled(self) -> bool:
        """True while the cart drive (axis 0) is enabled."""
        return bool(self._lib.hil_sim_enabled(self._sim))
