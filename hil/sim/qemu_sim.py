"""``hil sim --firmware qemu``: the card firmware's STM32F4 image on an emulated MCU.

:class:`QemuSim` is :class:`hil.sim.sim_process.SimProcess` for the processor-in-the-loop
card (:class:`sim_backend.pil_card.PilCard`): it builds the image (cached), starts
``qemu-system-arm -M netduinoplus2`` with it and the plant (the rig's physics, from the
rig file exactly as ``hil sim`` builds it) in the chain process
(:mod:`sim_backend.pil_chain`: the plant and USART1's bridge in one loop, sharing no GIL
with this process's log writer), and exposes the card's USART1 on a pty for
``hil run --backend serial:PATH``. It writes the same log as ``hil sim``
(:mod:`hil.sim.sim_log`: ``/sim/truth``, ``/sim/command``, ``/sim/events``, ``/events``
and the ``sim`` metadata, with ``firmware = "qemu"``).

Only the pty transport and the real-time clock exist here (the emulated MCU keeps its
own time; the plant follows it), and no ``--fault``: the lab faults are the host
simulation's. A missing QEMU or cross compiler is a :class:`hil.errors.BackendUnavailable`
(one line, exit 3). QEMU and the chain process die with this process
(``PR_SET_PDEATHSIG``) and are ended on every other way out.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final, NamedTuple

from hil.errors import BackendUnavailable, ConfigError, HilError
from hil.provenance import git_revision, versions
from hil.rig.backends import sim_params
from hil.rig.config import RigConfig, load_rig, with_assignments
from hil.runlog.recording import McapRecorder, MessageSink
from hil.sim.sim_log import SIM_FORMAT, SIM_METADATA, SimLog
from hil.sim.stop_signals import stop_on_signals
from sim_backend.card_types import CardEvent, FirmwareStats

__all__ = ["QemuResult", "QemuSim", "run_qemu_sim"]

log = logging.getLogger(__name__)

# The run loop's period, s: it writes the frames reported meanwhile into the log.
_WAIT_S: Final = 0.01
_BOOT_WAIT_S: Final = 20.0


class QemuResult(NamedTuple):
    """How the run ended: the fields of :class:`hil.sim.sim_process.SimResult`, in its
    order (``run_sim`` makes one of it; this module does not import ``sim_process``)."""

    stop_reason: str
    sim_time_s: float
    wall_time_s: float
    stats: FirmwareStats
    events: tuple[CardEvent, ...]
    log_path: Path | None
    error: BaseException | None = None


class QemuSim:
    """The PIL card with its log. Construct, :meth:`run`, close.

    Args:
        opts: a :class:`hil.sim.sim_process.SimOptions` with ``firmware="qemu"``.
        sinks: consumers of every logged message (as for ``SimProcess``).

    Raises:
        ConfigError: a bad rig file, override, option or log path; lockstep, a transport
            other than pty, or ``--fault``.
        BackendUnavailable: no QEMU or cross compiler, a failed build, QEMU did not
            start or its card did not boot.
    """

    def __init__(self, opts: Any, *, sinks: Sequence[MessageSink] = ()) -> None:
        from sim_backend.pil_card import PilCard, PilUnavailable

        if opts.transport != "pty":
            raise ConfigError("--firmware qemu runs on --transport pty only")
        if opts.lockstep:
            raise ConfigError("--firmware qemu runs in real time (the emulated MCU's clock)")
        if opts.faults:
            raise ConfigError("--fault goes into the host simulation, not --firmware qemu")
        if opts.duration_s is not None and not opts.duration_s > 0.0:
            raise ConfigError(f"--duration must be positive, got {opts.duration_s}")
        if not math.isfinite(opts.initial_angle_rad):
            raise ConfigError(f"--initial-angle must be finite, got {opts.initial_angle_rad}")
        self.opts = opts
        rig = load_rig(opts.rig)
        self.rig: RigConfig = (
            with_assignments(rig, list(opts.assignments)) if opts.assignments else rig
        )
        if self.rig.tables.get("fault"):
            log.warning("%s: [[fault]] ignored: --firmware qemu has no lab faults", self.rig.source)
        self._closed = False
        self._recorder: McapRecorder | None = None
        self._simlog = SimLog(None, self.rig.node_id, self._events, self._truth_for, False)
        # what the host sent the card, counted at the pty (the card's own counters stay
        # on the emulated MCU)
        self._sync_id = 0x02 << 4 | self.rig.node_id
        self._command_id = 0x18 << 4 | self.rig.node_id
        self._syncs = self._commands = self._frames_rx = 0
        # The frames the chain process reported (PilCard's reader thread) for the log:
        # written by the run loop's thread every 10 ms, the recorder's only one
        # (McapRecorder is not thread-safe). The chain itself (the plant and USART1's
        # bridge) runs in a process of its own: nothing here can stall it.
        self._tapped: deque[tuple[str, float, int, bytes]] = deque()
        try:
            self.card = PilCard(
                sim_params(self.rig),
                node_id=self.rig.node_id,
                seed=opts.seed,
                initial_angle_rad=opts.initial_angle_rad,
                hold=opts.hold,
                tap=self._tap,
            )
            self.card.start()
        except PilUnavailable as err:
            raise BackendUnavailable(str(err)) from err
        except ValueError as err:
            raise ConfigError(f"{self.rig.source}: {err}") from err
        except OSError as err:
            raise BackendUnavailable(f"--firmware qemu: {err}") from err
        try:
            if not self.card.wait_started(_BOOT_WAIT_S):
                raise BackendUnavailable("the STM32F4 image did not boot in QEMU within 20 s")
            if opts.log_path is not None:
                try:
                    opts.log_path.parent.mkdir(parents=True, exist_ok=True)
                    self._recorder = McapRecorder(opts.log_path, sinks=sinks)
                except OSError as err:
                    raise ConfigError(
                        f"cannot write the log {opts.log_path}: {err.strerror or err}"
                    ) from err
        except BaseException:
            self.close()
            raise
        self._simlog.recorder = self._recorder
        self.endpoint = self.card.pty_path
        self.backend_uri = f"serial:{self.endpoint}"
        self.announcement = (
            f"hil sim: serial card (STM32F4 image in QEMU netduinoplus2, pid {self.card.pid}) "
            f"on {self.endpoint} (use: hil run --backend {self.backend_uri})"
        )

    def _tap(self, direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        if direction == "rx":
            self._frames_rx += 1
            if arb_id == self._sync_id:
                self._syncs += 1
            elif arb_id == self._command_id:
                self._commands += 1
        self._tapped.append((direction, t_s, arb_id, data))

    def _log_frames(self) -> None:
        """The frames tapped since the last call into the log, then the card's events."""
        tapped = self._tapped
        while tapped:
            self._simlog.tap(*tapped.popleft())
        self._simlog.poll_events()

    def _events(self) -> list[Any]:
        return self.card.plant.events

    def _truth_for(self, seq: int) -> Any:
        return self.card.plant.truth_for(seq)

    def _metadata(self) -> dict[str, str]:
        rig, opts = self.rig, self.opts
        meta: dict[str, Any] = {
            "format": SIM_FORMAT,
            "rig": rig.to_dict(),
            "transport": "pty",
            "endpoint": self.endpoint,
            "backend_uri": self.backend_uri,
            "lockstep": False,
            "hold": opts.hold,
            "initial_angle_rad": opts.initial_angle_rad,
            "seed": opts.seed,
            "period_s": rig.period_s,
            "node_id": rig.node_id,
            "watchdog_ms": 100,
            "rk4_hz": self.card.plant.params.rk4_hz,
            "faults": [],
            "firmware": "qemu",
            "image": str(self.card.image),
            "units": {"t": "s (simulation time = the emulated card's clock)", "state": "SI"},
            "versions": versions(),
            "git_revision": git_revision(),
        }
        return {key: json.dumps(value) for key, value in meta.items()}

    def _process_event(self, t_s: float, kind: str, message: str, level: str | None = None) -> None:
        rec = self._recorder
        if rec is None or rec.closed:
            return
        payload: dict[str, Any] = {"t": t_s, "kind": kind, "message": message}
        if level is not None:
            payload["level"] = level
        rec.write("/events", self._simlog.log_ns(t_s), payload)

    def run(
        self,
        stop: threading.Event | None = None,
        *,
        announce: Callable[[str], None] | None = None,
        handle_signals: bool = False,
    ) -> QemuResult:
        """Run until the duration, ``stop`` or SIGINT/SIGTERM (``handle_signals``); then
        kill QEMU and the chain process and close the log. A failure of the card or of
        the chain is returned in ``error``."""
        stop = stop if stop is not None else threading.Event()
        t_start = time.monotonic()
        error: BaseException | None = None
        plant = self.card.plant
        with stop_on_signals(stop, handle_signals) as reason:
            try:
                if self._recorder is not None:
                    self._recorder.metadata(SIM_METADATA, self._metadata())
                plant.sync()  # the chain's plant time as of now, not its last report
                self._simlog.wall0_ns = time.time_ns() - round(plant.time_s * 1e9)
                self._process_event(plant.time_s, "start", self.announcement)
                log.info("%s (real time)", self.announcement)
                if announce is not None:
                    announce(self.announcement)
                duration = self.opts.duration_s
                deadline = math.inf if duration is None else t_start + duration
                outcome = "stopped"
                while not stop.wait(_WAIT_S):
                    self._log_frames()
                    if self.card.error is not None or not self.card.running:
                        outcome = "error"
                        why = self.card.error or "QEMU exited"
                        error = HilError(f"PIL card stopped: {why}")
                        break
                    if time.monotonic() >= deadline:
                        outcome = "duration"
                        break
            except (HilError, OSError, ValueError) as err:
                outcome, error = "error", err if isinstance(err, HilError) else HilError(str(err))
        if outcome == "stopped" and reason:
            outcome = reason[0]
        wall_s = time.monotonic() - t_start
        self.card.close()  # QEMU killed first: nothing moves while the log is closed
        try:
            self._log_frames()
        except (OSError, ValueError) as err:
            log.warning("logging the last card events failed: %s", err)
        chain = plant.chain_status
        message = (
            f"stopped ({outcome}) at t={plant.time_s:.3f} s: {plant.exchanges} plant "
            f"exchanges, {self._simlog.n_events} card events"
            + (f", fatal: {plant.fatal_reason}" if plant.fatal_reason else "")
            + f"; chain: {chain.get('tx_dropped', 0)} bytes to the host dropped (not read), "
            f"{chain.get('log_dropped', 0)} log records dropped, {chain.get('gc_runs', 0)} "
            f"collections (longest {chain.get('gc_max_ms', 0.0):.2f} ms, "
            f"{chain.get('gc_collected', 0)} objects freed)"
        )
        try:
            self._process_event(plant.time_s, "stop", message, "error" if error else None)
        except (OSError, ValueError) as err:
            log.warning("logging the stop failed: %s", err)
        result = QemuResult(
            stop_reason=outcome,
            sim_time_s=plant.time_s,
            wall_time_s=wall_s,
            stats=FirmwareStats(
                frames_rx=self._frames_rx, syncs=self._syncs, commands=self._commands
            ),
            events=tuple(plant.events),
            log_path=self.opts.log_path if self._recorder is not None else None,
            error=error,
        )
        self.close()
        return result

    def close(self) -> None:
        """Kill QEMU and close the log. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            card = getattr(self, "card", None)
            if card is not None:
                card.close()
        finally:
            if self._recorder is not None:
                try:
                    self._recorder.close()
                except OSError as err:
                    log.warning("closing the sim log: %s", err)

    def __enter__(self) -> QemuSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_qemu_sim(
    opts: Any,
    *,
    stop: threading.Event | None = None,
    announce: Callable[[str], None] | None = None,
    handle_signals: bool = True,
    sinks: Sequence[MessageSink] = (),
) -> QemuResult:
    """Build a :class:`QemuSim` and run it (see :meth:`QemuSim.run`).

    Raises:
        ConfigError, BackendUnavailable: before anything runs.
    """
    sim = QemuSim(opts, sinks=sinks)
    try:
        return sim.run(stop, announce=announce, handle_signals=handle_signals)
    finally:
        sim.close()
