"""``hil sim``: the simulated rig and card as a process of its own.

:class:`SimProcess` builds the card firmware (:class:`sim_backend.firmware.CardFirmware`)
from a rig file exactly as ``hil run --backend vcan`` does (:func:`hil.rig.backends.sim_params`,
:func:`hil.rig.backends.pulse_disturbances`, the rig's watchdog time and node id), puts it on a
transport and runs it until a duration has passed, a signal arrives or its ``stop`` event
is set:

* ``pty``: a pseudo-terminal speaking the card's serial framing (PROTOCOL.md §9,
  :class:`sim_backend.stream_node.StreamNode`); the host uses ``serial:PATH``.
* ``slcan-pty``: a pseudo-terminal with an emulated LAWICEL/slcan USB-CAN adapter in
  front of the card (:class:`sim_backend.slcan_node.SlcanNode`); the host uses
  ``slcan:PATH`` (python-can's own ``slcan`` interface).
* ``vcan0``: SocketCAN ``vcan0`` (:class:`sim_backend.can_node.SimCanNode`), if the
  kernel has it up; the host uses ``vcan0``.

Clock. Real time (the default): the plant follows the wall clock, time zero being the
start of the process. Lockstep: each Sync advances exactly one period (the firmware does
it), so the sim stands still while no host runs.

Hold. A standalone sim starts long before a host connects (python-can's slcan interface
alone waits 2 s after opening the port), and an unattended inverted pendulum falls in
well under a second. So in real time the plant is held at its initial state, like a hand
holding the pole, until the host first enables the drive; then it is let go and never
held again. ``hold=False`` lets it move from the start. (Lockstep needs no hold: nothing
moves before the first Sync.)

Log (MCAP, :class:`hil.runlog.recording.McapRecorder`, crash-safe):

* ``/sim/truth``: the true state latched at every Sync: ``k`` (the Sync's seq, unwrapped),
  ``seq``, ``t`` (simulation time, s), ``state`` (paper ordering, SI) and every field of
  :class:`sim_backend.physics.Truth`.
* ``/sim/command``: every Command the card received: ``k``, ``seq``, ``t`` (simulation
  time at reception, s), ``axis``, ``mode``, ``setpoint_micro``, ``setpoint`` (SI).
* ``/sim/events``: the firmware's events (``kind`` = watchdog, limit_min, limit_max,
  estop, enable, disable, clear_fault, reboot, ...; ``t`` = simulation time, s), flushed
  to disk at once.
* ``/events``: the process's own ``start`` and ``stop``.
* metadata ``sim``: the rig, transport, clock, seed, injected faults, versions (JSON
  values).

Log times are the wall clock in real time (so the file lines up with the host's log) and
the simulation time from 0 in lockstep.
"""

from __future__ import annotations

import json
import logging
import math
import select
import signal
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Final

import can

from drivers.registry import socketcan_up
from firmware_protocol.messages import SETPOINT_SCALE, MessageId
from hil.errors import BackendUnavailable, ConfigError, HilError
from hil.provenance import git_revision, versions
from hil.rig.backends import pulse_disturbances, rig_fault_plan, sim_params
from hil.rig.config import RigConfig, load_rig, with_assignments
from hil.runlog.recording import McapRecorder
from sim_backend.can_node import SimCanNode
from sim_backend.faults import Transport
from sim_backend.firmware import CardEvent, CardFirmware, FirmwareStats, Frame
from sim_backend.physics import Truth
from sim_backend.slcan_node import SlcanNode
from sim_backend.stream_node import StreamNode

__all__ = [
    "SIM_METADATA",
    "TRANSPORTS",
    "SimOptions",
    "SimProcess",
    "SimResult",
    "run_sim",
]

log = logging.getLogger(__name__)

TRANSPORTS: Final = ("pty", "slcan-pty", "vcan0")
"""The transports ``hil sim --transport`` accepts."""

SIM_METADATA: Final = "sim"
"""Name of the MCAP metadata record describing the sim process."""

_VCAN: Final = "vcan0"
_FAULT_TRANSPORTS: Final[dict[str, Transport]] = {
    "pty": "serial",
    "slcan-pty": "slcan",
    "vcan0": "can",
}
_WAIT_S: Final = 0.05  # main thread: how often it checks the duration, the stop event, errors
_COMMAND_LAYOUT: Final = struct.Struct("<HBBi")  # PROTOCOL.md §3.6
_EVENT_FUNCTIONS: Final = frozenset(
    {int(MessageId.FAULT_EVENT), int(MessageId.ACK), int(MessageId.CARD_HEARTBEAT)}
)


@dataclass(frozen=True)
class SimOptions:
    """What ``hil sim`` was asked to do.

    Attributes:
        rig: preset name (``single``, ``double``) or rig TOML path.
        transport: one of :data:`TRANSPORTS`.
        lockstep: each Sync advances one period (else: real time).
        log_path: MCAP log to write; None: no log.
        initial_angle_rad: start angle of every link, rad from upright.
        seed: seed of the encoder noise.
        assignments: ``--set TABLE.KEY=VALUE`` overrides of the rig file, in order.
        duration_s: stop after this many wall-clock seconds; None: until a signal or
            the ``stop`` event.
        hold: real time: hold the plant at its initial state until the first enable.
        faults: ``--fault`` specifications injected into the card, after the rig file's
            ``[[fault]]`` tables (:mod:`sim_backend.faults`).
    """

    rig: str = "single"
    transport: str = "pty"
    lockstep: bool = False
    log_path: Path | None = None
    initial_angle_rad: float = 0.05
    seed: int = 0
    assignments: tuple[tuple[str, Any], ...] = ()
    duration_s: float | None = None
    hold: bool = True
    faults: tuple[str, ...] = ()


@dataclass(frozen=True)
class SimResult:
    """How the sim process ended.

    Attributes:
        stop_reason: ``"duration"``, ``"SIGINT"``, ``"SIGTERM"``, ``"stopped"`` (the stop
            event) or ``"error"``.
        sim_time_s: simulation time reached, s.
        wall_time_s: how long it ran, s.
        stats: the firmware's counters at the end.
        events: the firmware's events (at most its last 10 000).
        log_path: the log written, if any.
        error: what ended the run when ``stop_reason == "error"``.
    """

    stop_reason: str
    sim_time_s: float
    wall_time_s: float
    stats: FirmwareStats
    events: tuple[CardEvent, ...]
    log_path: Path | None
    error: BaseException | None = None


class _HeldFirmware(CardFirmware):
    """A card whose plant is held at its initial state until the drive is first enabled.

    The node advances the firmware to the clock before it hands it a frame, so the
    state is put back after every advance (and after every frame), and a Sync before
    the enable latches the held state.
    """

    def __init__(self, params: Any, **kwargs: Any) -> None:
        super().__init__(params, **kwargs)
        t = self.truth()
        self._held = (t.x_m, t.xdot_mps, t.theta_rad, t.thetadot_radps)
        self._holding = True

    def advance_to(self, now_s: float) -> list[Frame]:
        out = super().advance_to(now_s)
        if self._holding:
            self._hold()
        return out

    def handle(self, arb_id: int, data: bytes | bytearray, now_s: float = 0.0) -> list[Frame]:
        out = super().handle(arb_id, data, now_s)
        if self._holding:
            self._hold()
        return out

    def _hold(self) -> None:
        if self.drive_enabled:
            self._holding = False
            log.info("t=%.3f s: drive enabled, the pendulum is let go", self.time_s)
            return
        self.physics.set_state(*self._held)


class _SeqUnwrap:
    """Full cycle numbers from 16-bit seqs (PROTOCOL.md §7), relative to the last one."""

    def __init__(self) -> None:
        self._k: int | None = None

    def sync(self, seq: int) -> int:
        k = self.near(seq)
        self._k = k
        return k

    def near(self, seq: int) -> int:
        if self._k is None:
            return seq
        k = self._k
        return k + ((seq - k + 0x8000) & 0xFFFF) - 0x8000


class _SimLog:
    """Turns the card's traffic into ``/sim/*`` messages (called in the node's thread)."""

    def __init__(
        self,
        recorder: McapRecorder | None,
        node_id: int,
        events: Callable[[], list[CardEvent]],
        truth_for: Callable[[int], Truth | None],
        lockstep: bool,
    ) -> None:
        self.recorder = recorder
        self._events = events
        self._truth_for = truth_for
        self._lockstep = lockstep
        self.wall0_ns = 0  # wall-clock time of simulation time 0 (real time)
        self._feedback_time_id = int(MessageId.FEEDBACK_TIME) << 4 | node_id
        self._command_id = int(MessageId.COMMAND) << 4 | node_id
        self._node_id = node_id
        self._seq = _SeqUnwrap()
        self._last_event: CardEvent | None = None
        self.n_events = 0

    def log_ns(self, t_s: float) -> int:
        """Log time of simulation time ``t_s``, ns."""
        base = 0 if self._lockstep else self.wall0_ns
        return base + round(t_s * 1e9)

    def tap(self, direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        if arb_id & 0xF != self._node_id:
            return
        rec = self.recorder
        if direction == "tx":
            if arb_id == self._feedback_time_id and len(data) == 8:
                seq = data[0] | data[1] << 8
                truth = self._truth_for(seq)
                if truth is not None and rec is not None:
                    self._write_truth(rec, self._seq.sync(seq), seq, truth)
            elif arb_id >> 4 in _EVENT_FUNCTIONS:
                self.poll_events()
        elif arb_id == self._command_id and len(data) == 8 and rec is not None:
            seq, axis, mode, setpoint_micro = _COMMAND_LAYOUT.unpack(data)
            rec.write(
                "/sim/command",
                self.log_ns(t_s),
                {
                    "k": self._seq.near(seq),
                    "seq": seq,
                    "t": t_s,
                    "axis": axis,
                    "mode": mode,
                    "setpoint_micro": setpoint_micro,
                    "setpoint": setpoint_micro * SETPOINT_SCALE,
                },
            )

    def _write_truth(self, rec: McapRecorder, k: int, seq: int, truth: Truth) -> None:
        state: list[float] = [truth.x_m, truth.xdot_mps]
        for th, thd in zip(truth.theta_rad, truth.thetadot_radps, strict=True):
            state += (th, thd)
        payload = {"k": k, "seq": seq, "t": truth.t_s, "state": state, **truth.to_dict()}
        rec.write("/sim/truth", self.log_ns(truth.t_s), payload)

    def poll_events(self) -> None:
        """Write the firmware events not logged yet to ``/sim/events`` and flush."""
        events = self._events()
        last = self._last_event
        new = events
        if last is not None:
            for i in range(len(events) - 1, -1, -1):
                if events[i] is last:
                    new = events[i + 1 :]
                    break
        if not new:
            return
        self._last_event = new[-1]
        self.n_events += len(new)
        rec = self.recorder
        for ev in new:
            log.info("card event %s at t=%.3f s: %s", ev.kind, ev.t_s, ev.message)
            if rec is not None:
                rec.write(
                    "/sim/events",
                    self.log_ns(ev.t_s),
                    {"t": ev.t_s, "kind": ev.kind, "message": ev.message},
                )
        if rec is not None:
            # a post-mortem needs the trip on disk even if this process is killed next
            rec.flush()


class _TappedBus(can.BusABC):
    """A python-can bus that reports every 11-bit data frame to ``on_frame``."""

    def __init__(self, inner: can.BusABC, on_frame: Callable[[str, int, bytes], None]) -> None:
        self._inner = inner
        self._on_frame = on_frame
        super().__init__(channel=inner.channel_info)
        self.channel_info = inner.channel_info

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout)
        if msg is not None and not (
            msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
        ):
            self._on_frame("rx", msg.arbitration_id, bytes(msg.data))
        return msg, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        self._on_frame("tx", msg.arbitration_id, bytes(msg.data))

    def fileno(self) -> int:
        return int(self._inner.fileno())

    def shutdown(self) -> None:
        try:
            self._inner.shutdown()
        finally:
            super().shutdown()


def _configured_rig(opts: SimOptions) -> RigConfig:
    rig = load_rig(opts.rig)
    return with_assignments(rig, list(opts.assignments)) if opts.assignments else rig


class SimProcess:
    """The simulated card on its transport, with its log. Construct, :meth:`run`, close.

    Args:
        opts: what to run.

    Raises:
        ConfigError: a bad rig file, override, option or log path.
        BackendUnavailable: the transport cannot be opened (no pty; vcan0 missing or
            down).
    """

    def __init__(self, opts: SimOptions) -> None:
        if opts.transport not in TRANSPORTS:
            raise ConfigError(
                f"unknown transport {opts.transport!r}; known: {', '.join(TRANSPORTS)}"
            )
        if opts.duration_s is not None and not opts.duration_s > 0.0:
            raise ConfigError(f"--duration must be positive, got {opts.duration_s}")
        if not math.isfinite(opts.initial_angle_rad):
            raise ConfigError(f"--initial-angle must be finite, got {opts.initial_angle_rad}")
        self.opts = opts
        self.rig = _configured_rig(opts)
        params = sim_params(self.rig)
        firmware_cls = CardFirmware if opts.lockstep or not opts.hold else _HeldFirmware
        self.faults = rig_fault_plan(self.rig, opts.faults, _FAULT_TRANSPORTS[opts.transport])
        try:
            self.firmware = firmware_cls(
                params,
                node_id=self.rig.node_id,
                lockstep=opts.lockstep,
                seed=opts.seed,
                initial_angle_rad=opts.initial_angle_rad,
                disturbances=pulse_disturbances(self.rig),
                watchdog_timeout_ms=self.rig.safety.watchdog_ms,
                faults=self.faults,
            )
        except ValueError as err:
            raise ConfigError(f"{self.rig.source}: {err}") from err
        self._closed = False
        self.endpoint = ""
        self.backend_uri = ""
        self.announcement = ""
        self._recorder: McapRecorder | None = None
        self._node: StreamNode | SimCanNode | None = None
        self._simlog = _SimLog(None, self.rig.node_id, self._events, self._truth_for, opts.lockstep)
        # The transport first: a missing vcan0 must not leave an empty log behind.
        self._node = self._open_transport()
        try:
            self._recorder = self._open_recorder(opts.log_path)
        except BaseException:
            self.close()
            raise
        self._simlog.recorder = self._recorder

    # --- construction -----------------------------------------------------------

    @staticmethod
    def _open_recorder(path: Path | None) -> McapRecorder | None:
        if path is None:
            return None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return McapRecorder(path)
        except OSError as err:
            raise ConfigError(f"cannot write the log {path}: {err.strerror or err}") from err

    def _open_transport(self) -> StreamNode | SimCanNode:
        transport = self.opts.transport
        if transport == _VCAN:
            return self._open_vcan()
        cls = SlcanNode if transport == "slcan-pty" else StreamNode
        try:
            node = cls.open_pty(self.firmware, tap=self._simlog.tap)
        except OSError as err:
            raise BackendUnavailable(f"cannot open a pseudo-terminal: {err}") from err
        assert node.path is not None
        self.endpoint = node.path
        if transport == "slcan-pty":
            self.backend_uri = f"slcan:{node.path}"
            what = "slcan adapter"
        else:
            self.backend_uri = f"serial:{node.path}"
            what = "serial card"
        self.announcement = (
            f"hil sim: {what} on {node.path} (use: hil run --backend {self.backend_uri})"
        )
        return node

    def _open_vcan(self) -> SimCanNode:
        if not socketcan_up(_VCAN):
            raise BackendUnavailable(
                f"SocketCAN interface '{_VCAN}' is missing or down; create it with "
                f"'sudo ip link add dev {_VCAN} type vcan && sudo ip link set {_VCAN} up', "
                "or use --transport pty"
            )
        try:
            inner = can.Bus(interface="socketcan", channel=_VCAN)
        except (can.CanError, OSError, ImportError) as err:
            raise BackendUnavailable(f"cannot open SocketCAN {_VCAN}: {err}") from err
        fw = self.firmware
        tap = self._simlog.tap

        def on_frame(direction: str, arb_id: int, data: bytes) -> None:
            # runs in the node's thread, the only one that advances the firmware
            tap(direction, fw.time_s, arb_id, data)

        self.endpoint = _VCAN
        self.backend_uri = _VCAN
        self.announcement = f"hil sim: card on SocketCAN {_VCAN} (use: hil run --backend {_VCAN})"
        return SimCanNode(_TappedBus(inner, on_frame), fw, owns_bus=True)

    # --- firmware access for the log (thread-safe through the node) -------------

    def _events(self) -> list[CardEvent]:
        node = self._node
        return node.events if node is not None else self.firmware.events

    def _truth_for(self, seq: int) -> Truth | None:
        node = self._node
        return node.truth_for(seq) if node is not None else self.firmware.truth_for(seq)

    # --- running ----------------------------------------------------------------

    def _metadata(self) -> dict[str, str]:
        rig = self.rig
        opts = self.opts
        meta: dict[str, Any] = {
            "format": "hil-sim/1",
            "rig": rig.to_dict(),
            "transport": opts.transport,
            "endpoint": self.endpoint,
            "backend_uri": self.backend_uri,
            "lockstep": opts.lockstep,
            "hold": opts.hold and not opts.lockstep,
            "initial_angle_rad": opts.initial_angle_rad,
            "seed": opts.seed,
            "period_s": rig.period_s,
            "node_id": rig.node_id,
            "watchdog_ms": rig.safety.watchdog_ms,
            "rk4_hz": self.firmware.params.rk4_hz,
            "faults": self.faults.specs(),
            "units": {"t": "s (simulation time)", "state": "SI, paper ordering"},
            "versions": versions(),
            "git_revision": git_revision(),
        }
        return {key: json.dumps(value) for key, value in meta.items()}

    def run(
        self,
        stop: threading.Event | None = None,
        *,
        announce: Callable[[str], None] | None = None,
        handle_signals: bool = False,
    ) -> SimResult:
        """Run until the duration has passed, ``stop`` is set or (``handle_signals``)
        SIGINT/SIGTERM arrives; then stop the card, log the end and close everything.

        Args:
            stop: set it (from any thread) to end the run.
            announce: called once with :attr:`announcement` when the card is listening.
            handle_signals: install SIGINT/SIGTERM handlers for the run (main thread only;
                the previous handlers are restored).

        Returns:
            How it ended. A failure of the card's thread or of the log is returned in
            :attr:`SimResult.error` (``stop_reason="error"``), not raised.

        Raises:
            RuntimeError: called twice, or after :meth:`close`.
        """
        if self._closed or self._node is None:
            raise RuntimeError("SimProcess.run() after close")
        node = self._node
        stop = stop if stop is not None else threading.Event()
        reason: list[str] = []

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            reason.append(signal.Signals(signum).name)
            stop.set()

        old: list[tuple[signal.Signals, Any]] = []
        if handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                old.append((sig, signal.signal(sig, on_signal)))
        t_start = time.monotonic()
        error: BaseException | None = None
        try:
            rec = self._recorder
            if rec is not None:
                rec.metadata(SIM_METADATA, self._metadata())
            if not self.opts.lockstep:
                node.start()
            self._simlog.wall0_ns = time.time_ns() - round(self.firmware.time_s * 1e9)
            if rec is not None:
                self._process_event(rec, self.firmware.time_s, "start", self.announcement)
            log.info(
                "%s (%s)", self.announcement, "lockstep" if self.opts.lockstep else "real time"
            )
            if announce is not None:
                announce(self.announcement)
            outcome = self._loop(node, stop, t_start)
        except HilError as err:
            outcome, error = "error", err
        except (OSError, can.CanError) as err:
            outcome, error = "error", HilError(f"sim card stopped: {err}")
        finally:
            for sig, handler in old:
                signal.signal(sig, handler)
        if outcome == "stopped" and reason:
            outcome = reason[0]
        if outcome == "error" and error is None:
            error = HilError(f"sim card stopped: {node.error}")
        return self._finish(outcome, time.monotonic() - t_start, error)

    def _process_event(self, rec: McapRecorder, t_s: float, kind: str, message: str) -> None:
        # /events is flushed at once by the recorder; t is simulation time, as in /sim/*
        rec.write("/events", self._simlog.log_ns(t_s), {"t": t_s, "kind": kind, "message": message})

    def _loop(self, node: StreamNode | SimCanNode, stop: threading.Event, t_start: float) -> str:
        duration = self.opts.duration_s
        deadline = math.inf if duration is None else t_start + duration
        lockstep = self.opts.lockstep
        wait_fd = _fileno(node) if lockstep else None
        while True:
            if lockstep:
                if isinstance(node, StreamNode):
                    node.poll(_WAIT_S)
                else:
                    _wait_readable(wait_fd, _WAIT_S)
                    node.poll()
                if stop.is_set():
                    return "stopped"
            elif stop.wait(_WAIT_S):
                return "stopped"
            if node.error is not None:
                return "error"
            if time.monotonic() >= deadline:
                return "duration"

    def _finish(self, outcome: str, wall_s: float, error: BaseException | None) -> SimResult:
        node = self._node
        assert node is not None
        node.stop()
        try:
            self._simlog.poll_events()
        except (OSError, ValueError) as err:
            log.warning("logging the last card events failed: %s", err)
        stats = node.stats
        sim_time_s = self.firmware.time_s
        rec = self._recorder
        if rec is not None and not rec.closed:
            message = (
                f"stopped ({outcome}) at t={sim_time_s:.3f} s: {stats.syncs} Syncs, "
                f"{stats.commands} Commands, {stats.malformed} malformed, "
                f"{self._simlog.n_events} card events"
            )
            if isinstance(node, StreamNode):
                message += f", {node.rx_errors} bad frames dropped, {node.tx_dropped} bytes unsent"
            try:
                self._process_event(rec, sim_time_s, "stop", message)
            except (OSError, ValueError) as err:
                log.warning("logging the stop failed: %s", err)
        result = SimResult(
            stop_reason=outcome,
            sim_time_s=sim_time_s,
            wall_time_s=wall_s,
            stats=stats,
            events=tuple(node.events),
            log_path=self.opts.log_path if rec is not None else None,
            error=error,
        )
        self.close()
        return result

    def close(self) -> None:
        """Stop the card and close the transport and the log. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._node is not None:
                self._node.close()
        finally:
            if self._recorder is not None:
                try:
                    self._recorder.close()
                except OSError as err:
                    log.warning("closing the sim log: %s", err)

    def __enter__(self) -> SimProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fileno(node: StreamNode | SimCanNode) -> int | None:
    if not isinstance(node, SimCanNode):
        return None
    try:
        return int(node.bus.fileno())
    except (NotImplementedError, OSError, ValueError, can.CanError):
        return None


def _wait_readable(fd: int | None, timeout_s: float) -> None:
    if fd is None:
        time.sleep(min(timeout_s, 0.001))
        return
    select.select([fd], [], [], timeout_s)


def run_sim(
    opts: SimOptions,
    *,
    stop: threading.Event | None = None,
    announce: Callable[[str], None] | None = None,
    handle_signals: bool = True,
) -> SimResult:
    """Build a :class:`SimProcess` from ``opts`` and run it (see :meth:`SimProcess.run`).

    Raises:
        ConfigError, BackendUnavailable: before anything runs.
    """
    proc = SimProcess(opts)
    try:
        return proc.run(stop, announce=announce, handle_signals=handle_signals)
    finally:
        proc.close()
