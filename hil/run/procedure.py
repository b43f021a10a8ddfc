"""A session with a card outside ``hil run``: what ``hil zero``, ``hil home`` and ``hil jog``
share.

:class:`CardSession` opens the backend (for ``vcan`` the simulated rig, hanging at rest
unless told otherwise), shakes hands, sets the card's watchdog and then runs cycles at the
rig's period, in lockstep or on the period grid of the wall clock: a Sync, the feedback set
(waiting at most 0.8 T, as the loop does; ``[safety] feedback_timeout_periods`` misses in a
row stop it), a Command when the drive is on (which feeds the card's watchdog) and a
heartbeat every 20 cycles. Its safety monitor is the loop's
(:class:`hil.control.safety.SafetyMonitor`), with the checks the procedure asks for.

Whatever ends a session (its work done, a trip, an error, Ctrl-C), the drive ends disabled
if it was ever enabled, a lost or refused disable is escalated to EStops until the card's
watchdog must have fired (the loop's rule, docs/safety.md "When the disable's Ack is late
or lost"; a late disable Ack still proves the drive off), and the reason is an event: in
the Python log and, with a log path, on ``/events`` of an MCAP log that also holds
``/feedback``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from drivers.types import Feedback
from firmware_protocol import CommandMode
from hil.control.loop import FEEDBACK_WAIT_FRACTION, HANDSHAKE_TIMEOUT_S, HEARTBEAT_EVERY
from hil.control.safety import SafetyMonitor
from hil.control.shutdown import ESTOP_REASON_DISABLE_FAILED, disable_acked_in, estop_attempts
from hil.errors import CardTimeout, ConfigError, DisableFailed, HilError, NoCard
from hil.rig.backends import Backend, open_backend
from hil.rig.config import RigConfig
from hil.runlog.recording import McapRecorder

__all__ = ["CardSession"]

log = logging.getLogger(__name__)

DRIVE_AXES = 0x1
#: The end's Ack waits (the disable's, each EStop's) are a period, but at least this, s.
ACK_WAIT_MIN_S = 0.05


class CardSession:
    """A card, cycle by cycle, with the drive disabled at every way out (module docstring).

    Args:
        uri: the backend (``vcan`` or a hardware URI, as for ``hil run``).
        rig: the rig configuration.
        name: what the session is (``zero``, ``home``, ``jog``), for its events.
        lockstep: simulated card only: one period per Sync.
        seed: simulated card only: the encoder-noise seed.
        initial_angle_rad: simulated card only: where the pendulum starts (hanging).
        sim_options: simulated card only: more keyword arguments of its firmware.
        log_path: an MCAP log of the session (None: the Python log only).
        confirm: called after the handshake, before anything is enabled (the question
            ``hil home`` and ``hil jog`` ask at a real rig); what it raises ends the
            session, nothing enabled.

    Raises:
        ConfigError, BackendUnavailable: from :func:`hil.rig.backends.open_backend`.
    """

    def __init__(
        self,
        uri: str,
        rig: RigConfig,
        name: str,
        *,
        lockstep: bool = False,
        seed: int = 0,
        initial_angle_rad: float = math.pi,
        sim_options: Mapping[str, Any] | None = None,
        log_path: Path | None = None,
        confirm: Callable[[], None] | None = None,
    ) -> None:
        self.uri = uri
        self._confirm = confirm
        self.rig = rig
        self.name = name
        self.lockstep = lockstep
        self.period_s = rig.period_s
        self.safety = SafetyMonitor(rig)
        self.events: list[dict[str, Any]] = []
        self.k = 0
        self.enabled = False
        #: the card's (major, minor) protocol version, from the handshake
        self.card_protocol = (0, 0)
        self._enable_sent = False
        self._missed_run = 0
        self._syncs_since_sample = 0  # Syncs since the sample periods_since_last() last saw
        self._sync_s = 0.0  # the host's clock when the last Sync went out, s
        self._t0 = 0.0  # the log's time origin: the session's start (t_s)
        self._grid0 = 0.0  # the period grid's origin: after the handshake and the question
        self._recorder: McapRecorder | None = None
        self._log_path = log_path
        self._backend_args: dict[str, Any] = {
            "lockstep": lockstep,
            "seed": seed,
            "initial_angle_rad": initial_angle_rad,
            "sim_options": dict(sim_options or {}),
        }
        self.backend: Backend | None = None

    # -- the session's frame -------------------------------------------------------

    def __enter__(self) -> CardSession:
        # One clock for the whole log, the handshake's event included (it was stamped
        # with the machine's uptime).
        self._t0 = time.monotonic()
        self.backend = open_backend(self.uri, self.rig, **self._backend_args)
        try:
            if self._log_path is not None:
                try:
                    self._log_path.parent.mkdir(parents=True, exist_ok=True)
                    self._recorder = McapRecorder(self._log_path)
                except OSError as err:
                    raise ConfigError(
                        f"cannot write the log {self._log_path}: {err.strerror}"
                    ) from err
                meta = {
                    "procedure": json.dumps(self.name),
                    "rig": json.dumps(self.rig.to_dict()),
                    "backend": json.dumps(self.uri),
                    "backend_description": json.dumps(self.backend.description),
                    "lockstep": json.dumps(self.lockstep),
                    "period_s": json.dumps(self.period_s),
                }
                self._recorder.metadata("run", meta)
            self._handshake()
            if self._confirm is not None:
                self._confirm()
        except BaseException:
            self._close()
            raise
        self._grid0 = time.monotonic()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        stopped = ""
        if isinstance(exc, KeyboardInterrupt):  # Ctrl-C, or a stop signal by name
            stopped = f"{self.name} stopped: interrupted by {exc or 'Ctrl-C'}"
        elif exc is not None:
            kind = getattr(exc, "kind", None) or type(exc).__name__
            stopped = f"{self.name} stopped: {kind}: {exc}"
        if stopped:
            self.event("stopped", stopped)
        try:
            not_off = self._disable_at_end(stopped)
        finally:
            self._close()
        if not_off is not None:
            raise not_off from exc

    def _handshake(self) -> None:
        assert self.backend is not None
        card = self.backend.card
        try:
            info = card.handshake(HANDSHAKE_TIMEOUT_S)
        except CardTimeout as err:
            raise NoCard(
                f"no card (node {self.rig.node_id}) answered the handshake on {self.uri} "
                f"within {HANDSHAKE_TIMEOUT_S * 1e3:.0f} ms"
            ) from err
        self.boot_counter = info.boot_counter
        self.card_protocol = (info.proto_major, info.proto_minor)
        self.event(
            "handshake",
            f"card protocol {info.proto_major}.{info.proto_minor}, firmware "
            f"{'.'.join(map(str, info.fw_version))}, boot {info.boot_counter}",
        )
        card.set_watchdog(self.rig.safety.watchdog_ms / 1000.0)
        self.safety.arm(info.boot_counter, drive_enabled=False)

    def _disable_at_end(self, stopped: str = "") -> DisableFailed | None:
        """The loop's end of a run (docs/fault-policy.md, "The end of a run"), with an Ack
        wait of a period but at least :data:`ACK_WAIT_MIN_S`: one disable; if it is lost
        or refused, EStops one wait apart until the card's watchdog must have fired
        (:func:`hil.control.shutdown.estop_attempts`; in lockstep a Sync between two moves
        the card's clock on, as a real card's moves while the host waits), ended early by
        an EStop's Ack, or by the disable's own Ack come late (then the drive is off by
        it: not a failure). Returns the error to raise (exit 8), whose one line also
        says what ``stopped`` the session, if anything did."""
        if self.backend is None or not (self._enable_sent or self.safety.drive_unexpected):
            return None
        card = self.backend.card
        wait_s = max(self.period_s, ACK_WAIT_MIN_S)
        try:
            card.disable(0xF, timeout_s=wait_s)
        except HilError as err:
            first = err
        else:
            self.enabled = False
            self.event("disabled", "drive disabled")
            return None
        self.event("disable_failed", f"{first}: sending EStop")
        card.take_late_acks()  # only Acks from now on can be the disable's
        after = f" ({stopped})" if stopped else ""
        attempts = estop_attempts(self.rig.safety.watchdog_ms / 1000.0, wait_s)
        last: HilError = first
        for attempt in range(1, attempts + 1):
            try:
                card.estop(ESTOP_REASON_DISABLE_FAILED, timeout_s=wait_s)
            except HilError as err:
                last = err
                if self._disable_acked_late():
                    return None
                if self.lockstep and attempt < attempts:
                    self._let_the_wait_pass(wait_s)
                continue
            if self._disable_acked_late():
                return None
            again = f" (try {attempt})" if attempt > 1 else ""
            self.event("estop", f"EStop acknowledged{again}: drive off, ESTOP latched")
            return DisableFailed(
                f"the drive's disable was not acknowledged ({first}); the EStop that "
                f"followed was{again}: drive off, ESTOP latched{after}",
                estop_acked=True,
            )
        watchdog = f"only the card's watchdog ({self.rig.safety.watchdog_ms} ms) stops it"
        self.event(
            "estop_failed",
            f"EStop not acknowledged after {attempts} tries ({last}): the drive may still "
            f"be enabled; {watchdog}",
        )
        return DisableFailed(
            f"drive not confirmed disabled: the disable and {attempts} EStops went "
            f"unacknowledged ({last}); {watchdog}. Check the rig{after}",
            estop_acked=False,
        )

    def _disable_acked_late(self) -> bool:
        """Whether the disable's Ack came after all (a stall of the host, the link or a
        card starved of CPU): the drive is off by the disable; logged as such."""
        assert self.backend is not None
        if not disable_acked_in(self.backend.card.take_late_acks()):
            return False
        self.enabled = False
        self.event("disabled", "drive disabled (its Ack came late, after the EStop)")
        return True

    def _let_the_wait_pass(self, wait_s: float) -> None:
        """Lockstep: the Syncs of ``wait_s`` (s) between two EStops, so that the card's
        clock, and its watchdog, moves on as a real card's does while the host waits
        (the feedback they bring is stale to the host and dropped)."""
        assert self.backend is not None
        for _ in range(max(1, round(wait_s / self.period_s))):
            try:
                self.backend.card.sync(self.k)
            except HilError as err:
                log.debug("shutdown Sync not sent: %s", err)
            self.k += 1

    def _close(self) -> None:
        try:
            if self.backend is not None:
                try:
                    self.backend.close()
                except HilError as err:
                    log.warning("closing the backend: %s", err)
                self._log_sim_events()  # the close's
        finally:
            if self._recorder is not None:
                self._recorder.close()
                self._recorder = None

    # -- what a procedure does ---------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Time since the session started: ``k * period_s`` (lockstep) or the wall clock."""
        if self.lockstep:
            return self.k * self.period_s
        return time.monotonic() - self._t0

    def event(self, kind: str, message: str) -> None:
        """Log an event (the Python log, ``/events``)."""
        t_s = self.t_s if self.backend is not None else 0.0
        self.events.append({"t": t_s, "kind": kind, "message": message})
        log.info("%s event %s at t=%.3f s: %s", self.name, kind, t_s, message)
        if self._recorder is not None:
            payload = {"t": t_s, "kind": kind, "message": message}
            self._recorder.write("/events", round(t_s * 1e9), payload)

    def _log_sim_events(self) -> None:
        """A simulated card's new events to ``/sim/events`` as they happen (each cycle),
        at the session's time (``t``: the card's clock), so the log stays in log-time
        order and a killed session's log has them."""
        if self._recorder is None or self.backend is None:
            return
        for t_s, kind, message in self.backend.take_sim_events():
            payload = {"t": t_s, "kind": kind, "message": message}
            self._recorder.write("/sim/events", round(self.t_s * 1e9), payload)

    def record(self, topic: str, payload: dict[str, Any]) -> None:
        """Write ``payload`` on ``topic`` of the session's MCAP log at the session's time
        (nothing without a log): what a procedure logs besides ``/feedback`` and
        ``/events`` (``hil identify``'s commands)."""
        if self._recorder is not None:
            self._recorder.write(topic, round(self.t_s * 1e9), payload)

    def enable(self, *, clear: bool = True) -> None:
        """Clear the card's faults (``clear``) and enable the drive; the safety monitor
        expects it on. ``clear=False``: the card's homing mode drives the cart off the
        switch of its latched limit fault (PROTOCOL.md §6.9), which stays latched.

        Raises:
            CardError: the card refused (a fault still present, a limit switch pressed).
        """
        assert self.backend is not None
        card = self.backend.card
        if clear:
            card.clear_fault(0xF)
        self._enable_sent = True
        card.enable(DRIVE_AXES)
        self.enabled = True
        self.safety.arm(self.boot_counter, drive_enabled=True)
        self.event("enabled", "drive enabled on axis 0")

    def drive_stopped_by_card(self) -> None:
        """The card disabled the drive itself (an expected limit switch): the safety
        monitor no longer expects it on."""
        self.enabled = False
        self.safety.arm(self.boot_counter, drive_enabled=False)

    def cycle(
        self, setpoint: float = 0.0, mode: CommandMode = CommandMode.VELOCITY
    ) -> Feedback | None:
        """One cycle: wait for its slot (real time), Sync, the feedback set, then (drive
        on) the Command ``setpoint`` in ``mode`` (m/s or m/s^2). Returns the feedback, or
        None when it was missed (the previous command is not repeated: the procedures
        command a velocity, which the card holds).

        Raises:
            CardTimeout: ``feedback_timeout_periods`` cycles in a row without feedback.
        """
        assert self.backend is not None
        card = self.backend.card
        k = self.k
        if not self.lockstep:
            deadline = self._grid0 + k * self.period_s
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self._sync_s = time.monotonic()
        self._syncs_since_sample += 1
        card.sync(k)
        fb: Feedback | None
        try:
            fb = card.read_feedback(k, FEEDBACK_WAIT_FRACTION * self.period_s)
        except CardTimeout as err:
            self._missed_run += 1
            if self._missed_run >= self.rig.safety.feedback_timeout_periods:
                raise CardTimeout(
                    f"no valid feedback for {self._missed_run} consecutive cycles: {err}"
                ) from err
            fb = None
        if fb is not None:
            self._missed_run = 0
            if self._recorder is not None:
                self._recorder.write(
                    "/feedback",
                    round(self.t_s * 1e9),
                    {
                        "k": k,
                        "t": self.t_s,
                        "seq": fb.seq,
                        "card_time_s": fb.card_time_s,
                        "counts": list(fb.counts),
                        "y": list(fb.y[: self.rig.n_outputs]),
                    },
                )
        if self.enabled:
            card.command(k, setpoint, axis=0, mode=mode)
        if k % HEARTBEAT_EVERY == 0:
            card.heartbeat()
        self._log_sim_events()
        self.k += 1
        return fb

    def periods_since_last(self, fb: Feedback) -> float:
        """Periods between this feedback (the last cycle's) and the previous one passed
        here, by the card's clock (:meth:`hil.control.safety.SafetyMonitor.card_periods`).

        Raises:
            ProtocolError: the card's clock stepped back, stood still or jumped.
        """
        cycles, self._syncs_since_sample = max(1, self._syncs_since_sample), 0
        return self.safety.card_periods(fb, self._sync_s, cycles)
