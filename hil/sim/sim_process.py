"""``hil sim``: the simulated rig and card as a process of its own.

:class:`SimProcess` builds the card firmware (the Python card
:class:`sim_backend.firmware.CardFirmware` or, ``firmware="c"``, the portable C card
:class:`sim_backend.c_firmware.CFirmware`, :func:`hil.rig.backends.firmware_class`)
from a rig file exactly as ``hil run --backend vcan`` does (:func:`hil.rig.backends.sim_params`,
:func:`hil.rig.backends.pulse_disturbances`, the rig's watchdog time and node id), puts it on a
transport (``pty``, ``slcan-pty`` or ``vcan0``: :mod:`hil.sim.sim_transport`) and runs it
until a duration has passed, a signal arrives or its ``stop`` event is set, logging the
card's traffic (:mod:`hil.sim.sim_log`).

Clock. Real time (the default): the plant follows the wall clock, time zero being the
start of the process. Lockstep: each Sync advances exactly one period (the firmware does
it), so the sim stands still while no host runs.

Hold. A standalone sim starts long before a host connects (python-can's slcan interface
alone waits 2 s after opening the port), and an unattended inverted pendulum falls in
well under a second. So in real time the plant is held at its initial state, like a hand
holding the pole, until the host first enables the drive; then it is let go and never
held again (:class:`hil.sim.sim_hold.HeldFirmware`, for either firmware). ``hold=False``
lets it move from the start. (Lockstep needs no hold: nothing
moves before the first Sync.)

Log (MCAP, crash-safe): ``/sim/truth``, ``/sim/command``, ``/sim/events``
(:mod:`hil.sim.sim_log`), ``/events`` (the process's own ``start`` and ``stop``) and the
metadata record ``sim`` (the rig, transport, clock, seed, injected faults, versions;
JSON values).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can

from firmware_protocol.messages import PROTOCOL_VERSION
from hil.errors import ConfigError, HilError
from hil.provenance import git_revision, versions
from hil.rig.backends import (
    FIRMWARES,
    firmware_class,
    pulse_disturbances,
    rig_fault_plan,
    sim_params,
)
from hil.rig.config import RigConfig, load_rig, with_assignments
from hil.runlog.recording import McapRecorder, MessageSink
from hil.sim.sim_hold import HeldFirmware
from hil.sim.sim_log import SIM_FORMAT, SIM_METADATA, SimLog
from hil.sim.sim_transport import (
    FAULT_TRANSPORTS,
    TRANSPORTS,
    SimNode,
    node_fileno,
    open_transport,
    wait_for_frames,
)
from hil.sim.stop_signals import stop_on_signals
from sim_backend.card_types import CardEvent, FirmwareStats
from sim_backend.firmware_api import Firmware
from sim_backend.operator import parse_operator
from sim_backend.stream_node import StreamNode
from sim_backend.truth import Truth

__all__ = [
    "SimOptions",
    "SimProcess",
    "SimResult",
    "run_sim",
]

log = logging.getLogger(__name__)

_WAIT_S: Final = 0.05  # main thread: how often it checks the duration, the stop event, errors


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
        firmware: the card's firmware, one of :data:`hil.rig.backends.FIRMWARES`
            (``"python"`` or ``"c"``), or ``"qemu"``: the STM32F4 image on an emulated
            MCU (:mod:`hil.sim.qemu_sim`).
        protocol_version: what the card announces (``--protocol``; (1, 0): no homing
            mode, PROTOCOL.md §6.9).
        operator: ``--operator`` actions of a scripted person at the rig
            (:func:`sim_backend.operator.parse_operator`: ``raise-at=T``, ``push-off``,
            ``swing=T``).
            A raise ends the hold when the hand takes the pole.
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
    firmware: str = "python"
    operator: tuple[str, ...] = ()
    protocol_version: tuple[int, int] = PROTOCOL_VERSION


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


def _configured_rig(opts: SimOptions) -> RigConfig:
    rig = load_rig(opts.rig)
    return with_assignments(rig, list(opts.assignments)) if opts.assignments else rig


class SimProcess:
    """The simulated card on its transport, with its log. Construct, :meth:`run`, close.

    Args:
        opts: what to run.
        sinks: consumers of every message of the log (``hil sim --foxglove``: a
            :class:`hil.runlog.live.LiveView`; the caller opens and closes them). Without
            a log they get nothing.

    Raises:
        ConfigError: a bad rig file, override, option or log path.
        BackendUnavailable: the transport cannot be opened (no pty; vcan0 missing or
            down), or ``firmware="c"`` and the C firmware cannot be built (no C compiler).
    """

    def __init__(self, opts: SimOptions, *, sinks: Sequence[MessageSink] = ()) -> None:
        if opts.transport not in TRANSPORTS:
            raise ConfigError(
                f"unknown transport {opts.transport!r}; known: {', '.join(TRANSPORTS)}"
            )
        if opts.duration_s is not None and not opts.duration_s > 0.0:
            raise ConfigError(f"--duration must be positive, got {opts.duration_s}")
        if not math.isfinite(opts.initial_angle_rad):
            raise ConfigError(f"--initial-angle must be finite, got {opts.initial_angle_rad}")
        if opts.firmware not in FIRMWARES:
            raise ConfigError(f"unknown firmware {opts.firmware!r}; known: {', '.join(FIRMWARES)}")
        self.opts = opts
        self.rig = _configured_rig(opts)
        params = sim_params(self.rig)
        self.faults = rig_fault_plan(self.rig, opts.faults, FAULT_TRANSPORTS[opts.transport])
        firmware_cls = firmware_class(opts.firmware)  # the C one is built here, if needed
        try:
            operator = parse_operator(opts.operator)
        except ValueError as err:
            raise ConfigError(str(err)) from err
        try:
            firmware: Firmware = firmware_cls(
                params,
                node_id=self.rig.node_id,
                lockstep=opts.lockstep,
                seed=opts.seed,
                initial_angle_rad=opts.initial_angle_rad,
                disturbances=pulse_disturbances(self.rig),
                watchdog_timeout_ms=self.rig.safety.watchdog_ms,
                faults=self.faults,
                operator=operator,
                protocol_version=opts.protocol_version,
            )
        except ValueError as err:
            raise ConfigError(f"{self.rig.source}: {err}") from err
        raise_s = None if operator is None or operator.pole_raise is None else operator.pole_raise
        self.firmware = (
            firmware
            if opts.lockstep or not opts.hold
            else HeldFirmware(firmware, until_s=None if raise_s is None else raise_s.t_start_s)
        )
        self._closed = False
        self.endpoint = ""
        self.backend_uri = ""
        self.announcement = ""
        self._recorder: McapRecorder | None = None
        self._node: SimNode | None = None
        self._simlog = SimLog(None, self.rig.node_id, self._events, self._truth_for, opts.lockstep)
        # The transport first: a missing vcan0 must not leave an empty log behind.
        self._node = self._open_transport()
        try:
            self._recorder = self._open_recorder(opts.log_path, sinks)
        except BaseException:
            self.close()
            raise
        self._simlog.recorder = self._recorder

    # --- construction -----------------------------------------------------------

    @staticmethod
    def _open_recorder(path: Path | None, sinks: Sequence[MessageSink]) -> McapRecorder | None:
        if path is None:
            return None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return McapRecorder(path, sinks=sinks)
        except OSError as err:
            raise ConfigError(f"cannot write the log {path}: {err.strerror or err}") from err

    def _open_transport(self) -> SimNode:
        opened = open_transport(self.opts.transport, self.firmware, self._simlog.tap)
        self.endpoint = opened.endpoint
        self.backend_uri = opened.backend_uri
        self.announcement = opened.announcement
        return opened.node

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
            "format": SIM_FORMAT,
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
            "firmware": opts.firmware,
            "operator": list(opts.operator),
            "protocol_version": list(opts.protocol_version),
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
        t_start = time.monotonic()
        error: BaseException | None = None
        with stop_on_signals(stop, handle_signals) as reason:
            try:
                rec = self._recorder
                if rec is not None:
                    rec.metadata(SIM_METADATA, self._metadata())
                self._simlog.wall0_ns = time.time_ns() - round(self.firmware.time_s * 1e9)
                if rec is not None:
                    self._process_event(rec, self.firmware.time_s, "start", self.announcement)
                # The recorder is not thread-safe: once the node's thread runs, only its tap
                # writes, until node.stop() in _finish.
                if not self.opts.lockstep:
                    node.start()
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
        if outcome == "stopped" and reason:
            outcome = reason[0]
        if outcome == "error" and error is None:
            error = HilError(f"sim card stopped: {node.error}")
        return self._finish(outcome, time.monotonic() - t_start, error)

    def _process_event(
        self, rec: McapRecorder, t_s: float, kind: str, message: str, level: str | None = None
    ) -> None:
        # /events is flushed at once by the recorder; t is simulation time, as in /sim/*
        payload: dict[str, Any] = {"t": t_s, "kind": kind, "message": message}
        if level is not None:
            payload["level"] = level
        rec.write("/events", self._simlog.log_ns(t_s), payload)

    def _loop(self, node: SimNode, stop: threading.Event, t_start: float) -> str:
        duration = self.opts.duration_s
        deadline = math.inf if duration is None else t_start + duration
        lockstep = self.opts.lockstep
        wait_fd = node_fileno(node) if lockstep else None
        while True:
            if lockstep:
                if isinstance(node, StreamNode):
                    node.poll(_WAIT_S)
                else:
                    wait_for_frames(wait_fd, _WAIT_S)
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
                # A stop is routine (INFO) unless the card or its transport failed.
                level = "error" if outcome == "error" else None
                self._process_event(rec, sim_time_s, "stop", message, level)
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


def run_sim(
    opts: SimOptions,
    *,
    stop: threading.Event | None = None,
    announce: Callable[[str], None] | None = None,
    handle_signals: bool = True,
    sinks: Sequence[MessageSink] = (),
) -> SimResult:
    """Build a :class:`SimProcess` from ``opts`` (and ``sinks``) and run it (see
    :meth:`SimProcess.run`).

    Raises:
        ConfigError, BackendUnavailable: before anything runs.
    """
    if opts.firmware == "qemu":
        from hil.sim.qemu_sim import run_qemu_sim

        ended = run_qemu_sim(
            opts, stop=stop, announce=announce, handle_signals=handle_signals, sinks=sinks
        )
        return SimResult(*ended)
    proc = SimProcess(opts, sinks=sinks)
    try:
        return proc.run(stop, announce=announce, handle_signals=handle_signals)
    finally:
        proc.close()
