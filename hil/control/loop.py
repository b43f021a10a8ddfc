"""The 200 Hz control loop.

One cycle: wait for the deadline → SYNC → feedback (with a timeout) → safety
check → state estimate (backward differences) → controller → limits → command →
log. Deadlines are absolute on a monotonic clock (sleep, then spin for the last
few hundred microseconds); a late cycle is counted and the loop re-joins the
period grid, it never catches up with a burst of cycles. In lockstep the
simulated card advances one period per SYNC and nothing sleeps.

Missed feedback (docs/fault-policy.md): the loop waits at most
:data:`FEEDBACK_WAIT_FRACTION` of a period for a cycle's feedback set. A cycle without
one sends the previous command again (with its own seq), is counted in
:attr:`RunSummary.missed_feedback` and logged as a ``feedback_missed`` event (the first
and every :data:`MISSED_EVENT_EVERY`-th); the controller does not run and nothing is
written to ``/feedback``, ``/controller`` or ``/command`` for it. ``[safety]
feedback_timeout_periods`` such cycles in a row stop the run (CardTimeout).

Sample times: the velocity estimate and the glitch limits use the card's time between
two samples (``Feedback.card_time_s``, :func:`hil.control.estimator.sample_periods`), not
the host's cycle count: a Sync the host sent late latched late.

The end of a run (docs/fault-policy.md): if an enable was sent, the drive is disabled,
waiting one period for the Ack. A disable that is lost or refused is escalated at once
to an EStop, retried every period until the card's own watchdog must have fired, and
raised as :class:`DisableFailed` (exit 8) with ``disable_failed`` and ``estop`` /
``estop_failed`` events. The frames of the end (controlled stop, disable, EStop) and
their replies are written to ``/can/tx`` and ``/can/rx`` like those of a cycle. A card
that never answered the handshake is a ``no_card`` stop (:class:`NoCard`), and nothing
is disabled because nothing was enabled.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, Protocol

from drivers.base import Card
from drivers.types import Feedback
from firmware_protocol import CommandMode
from hil.control.controllers.base import (
    FAST_MEASUREMENT,
    Controller,
    Measurement,
    measurement,
    new_object,
    set_log_internals,
)
from hil.control.cycle_log import HEARTBEAT_EVERY as HEARTBEAT_EVERY
from hil.control.cycle_log import CycleLogMixin
from hil.control.estimator import StateEstimator, estimator_for_rig, outputs_and_estimate

# The /events kinds live in a module without imports (the run log uses them); re-exported.
from hil.control.events import NON_TRIP_EVENTS as NON_TRIP_EVENTS
from hil.control.events import ROUTINE_EVENTS as ROUTINE_EVENTS
from hil.control.events import TOLERATED_EVENTS as TOLERATED_EVENTS
from hil.control.frames import FrameCollector as FrameCollector
from hil.control.frames import LoopWriters, Put
from hil.control.loop_health import BUS_ERROR_EVENT_CYCLES as BUS_ERROR_EVENT_CYCLES
from hil.control.loop_health import HealthMixin
from hil.control.phases import LoopStatus, PhasesMixin
from hil.control.safety import CONTROLLED_STOP_KINDS, SafetyMonitor
from hil.control.shutdown import ShutdownMixin
from hil.control.start import StartSequence
from hil.control.stats import median, percentile
from hil.control.summary import RunSummary
from hil.control.tuning import Tuner
from hil.errors import CardError, CardTimeout, HilError, Interrupted, NoCard, SafetyStop
from hil.rig.config import RigConfig

log = logging.getLogger(__name__)

#: How long the handshake waits for the card's HelloReply, s.
HANDSHAKE_TIMEOUT_S = 0.5
#: Per-cycle feedback wait, in periods: a missed set never costs more than its own slot.
FEEDBACK_WAIT_FRACTION = 0.8
#: A ``feedback_missed`` event at the first miss and at every this many.
MISSED_EVENT_EVERY = 100


class Recorder(Protocol):
    """What the loop needs from a run log (see :mod:`hil.runlog.recording`). Its payloads
    are built in the log's shape (but ``/controller``'s weight rows): a recorder's
    ``writer(topic)``, where it has one, or its ``write_shaped``, is given them
    (:func:`hil.control.frames.topic_writer`); a recorder whose ``topics`` lacks a topic
    is not given it."""

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None: ...


class ControlLoop(PhasesMixin, CycleLogMixin, ShutdownMixin, HealthMixin):
    """Runs a controller against a card at the rig's period.

    Args:
        card: an open card (handshake not yet done).
        controller: a pure controller object.
        rig: rig configuration (period, safety limits, outputs).
        recorder: run log, or None.
        lockstep: True when the card is simulated and advances one period per
            SYNC: no sleeping, time is ``k * period_s``.
        frames: collector whose tap the card was opened with (for ``/can/*``).
        truth: ``(k, t_s) -> dict | None``: cycle ``k``'s ``/sim/truth`` record, ``k`` and
            ``t`` first, in the log's shape (:meth:`hil.rig.backends.Backend.truth_lookup`).
        sim_events: ``() -> [(t_s, kind, message)]``, a simulated card's new events: to
            ``/sim/events`` at the log time of the cycle that saw them (``t``: card clock).
        on_status: called every ``status_every`` cycles (live display).
        estimator: state estimator (default: the rig's ``[estimator]`` table, whose
            default is the backward difference, first-sample).
        clock: monotonic clock in seconds.
        sleep: sleeps for the given number of seconds (tests pass a simulated clock's).
        backend: the backend's name, for messages (``no card answered ... on BACKEND``).
        start: how the run starts (:class:`hil.control.start.StartSequence`; None: ``now``).
        confirm: called after the handshake, before anything is enabled (``hil run``
            asks the person at a real rig); what it raises ends the run, nothing enabled.
        tuning: live tuning (:mod:`hil.control.tuning`): its changes applied between cycles.
    """

    summary: RunSummary

    def __init__(
        self,
        card: Card,
        controller: Controller,
        rig: RigConfig,
        *,
        recorder: Recorder | None = None,
        lockstep: bool = False,
        frames: FrameCollector | None = None,
        truth: Callable[[int, float], dict[str, Any] | None] | None = None,
        sim_events: Callable[[], list[tuple[float, str, str]]] | None = None,
        on_status: Callable[[LoopStatus], None] | None = None,
        status_every: int = 20,
        estimator: StateEstimator | None = None,
        clock: Callable[[], float] = time.monotonic,
        spin_s: float = 0.0003,
        sleep: Callable[[float], None] = time.sleep,
        backend: str = "",
        start: StartSequence | None = None,
        confirm: Callable[[], None] | None = None,
        tuning: Tuner | None = None,
    ) -> None:
        self.card = card
        self.tuning = tuning
        self.confirm = confirm
        self.controller = controller
        self.rig = rig
        self.recorder = recorder
        self.lockstep = lockstep
        self.frames = frames
        self.truth = truth
        self.sim_events = sim_events
        self.on_status = on_status
        self.status_every = max(1, status_every)
        self.period_s = rig.period_s
        self.estimator = estimator or estimator_for_rig(rig)
        self.safety = SafetyMonitor(rig)
        self.clock = clock
        self.spin_s = spin_s
        self.sleep = sleep
        self.backend = backend
        self.summary = RunSummary(eta_mode=controller.describe().get("eta_mode"))
        self._stop_reason: str | None = None
        self.wall0_ns = time.time_ns()
        self._t0 = 0.0
        #: real time: the log time of the cycle under way, which its events take too
        self._cycle_ns: int | None = None
        self._late_us: list[float] = []
        self._sq_sum: list[float] = []
        self._compute_us: list[float] = []
        self._bus_errors_logged = 0
        self._next_bus_event_k = 0
        self._enable_sent = False
        #: the next cycle number (seq) free for a Sync, and the last one frames belong to
        self._next_k = 0
        #: the run's writers of the frames and the recorder's flush check (_cycles)
        self._put_rx: Put | None = None
        self._put_tx: Put | None = None
        self._flush_if_due: Callable[[], None] | None = None
        self._init_phases(start)
        self._init_health()

    # -- control -----------------------------------------------------------------

    def request_stop(self, reason: str, *, operator: bool = False) -> None:
        """Ask the loop to stop at the next cycle (safe from a signal handler, or another
        thread); ``operator``: the stop key (:meth:`PhasesMixin.stop_for_the_operator`)."""
        if operator:
            self._operator_stop = reason
        else:
            self._stop_reason = reason

    # -- logging helpers ---------------------------------------------------------

    def _log_time_ns(self, k: int, mono_s: float) -> int:
        if self.lockstep:
            return round(k * self.period_s * 1e9)
        return self.wall0_ns + int((mono_s - self._t0) * 1e9)

    def _event(self, k: int, t_s: float, kind: str, message: str) -> None:
        cycle_ns = None if self.lockstep else self._cycle_ns
        if cycle_ns is not None:
            # Inside a real-time cycle: the cycle's time, as its messages written after
            # this one have it (the log stays in log-time order).
            t_s = (cycle_ns - self.wall0_ns) / 1e9
        elif not self.lockstep and self._next_k:  # one clock in the log: the /feedback's
            t_s = self.clock() - self._t0
        self.summary.events.append({"t": t_s, "kind": kind, "message": message})
        self._last_event = f"{kind}: {message}"
        log.info("event %s at t=%.3f s: %s", kind, t_s, message)
        if self.recorder is not None:
            self.recorder.write(
                "/events",
                self._log_time_ns(k, self._t0 + t_s) if cycle_ns is None else cycle_ns,
                {"t": t_s, "kind": kind, "message": message},
            )

    # -- the run -----------------------------------------------------------------

    def start(self) -> None:
        """Handshake, set the card watchdog, clear faults and enable the drive.

        Raises:
            NoCard: no HelloReply within :data:`HANDSHAKE_TIMEOUT_S`.
            CardError: see :class:`drivers.base.Card`.
        """
        try:
            info = self.card.handshake(HANDSHAKE_TIMEOUT_S)
        except CardTimeout as err:
            where = f" on {self.backend}" if self.backend else ""
            raise NoCard(
                f"no card (node {self.rig.node_id}) answered the handshake{where} "
                f"within {HANDSHAKE_TIMEOUT_S * 1e3:.0f} ms"
            ) from err
        self._event(
            0,
            0.0,
            "handshake",
            f"card protocol {info.proto_major}.{info.proto_minor}, "
            f"firmware {'.'.join(map(str, info.fw_version))}, {info.axis_count} axes, "
            f"boot {info.boot_counter}",
        )
        if self.confirm is not None:
            self.confirm()
        self.card.set_watchdog(self.rig.safety.watchdog_ms / 1000.0)
        self.card.clear_fault(0xF)
        self._begin_phases(info.boot_counter)  # enables the drive, unless catching

    def run(self, duration_s: float) -> RunSummary:
        """Run for ``duration_s`` on the card's clock (lockstep: cycles × period, the
        same); always ends with the drive disabled (if ever enabled), the reason logged.

        Raises:
            DisableFailed: the disable at the end was lost or refused (whatever else
                stopped the run, which is its ``__cause__``).
            SafetyStop, CardError (NoCard, CardTimeout, CardFault, ProtocolError ...),
            Interrupted: after the drive was disabled and the event logged.
        """
        n_cycles = max(1, round(duration_s / self.period_s))
        self.controller.reset()
        self.estimator.reset()
        self.safety.reset()
        self._t0 = self.clock()
        self._enable_sent = False
        self._next_k = 0
        self._reset_phases()
        self._reset_health(duration_s)
        failure: BaseException | None = None
        try:
            self.start()
            self._t0 = self.clock()
            self._cycles(n_cycles)
            self._cycle_ns = None
            self._check_caught()  # --start catch: the end of the duration, never raised
        except BaseException as err:  # every way out goes through the shutdown below
            failure = self._on_stop(err)
        not_off = self._shutdown()
        self._finish_summary()
        if not_off is not None:
            raise not_off from failure
        if failure is not None:
            raise failure
        return self.summary

    def _on_stop(self, err: BaseException) -> BaseException:
        """Log what stopped the run (and brake first where the kind asks for it);
        returns the exception to raise once the drive is off."""
        self._cycle_ns = None  # what follows is stamped by the clock (real time)
        k = min(self.summary.cycles, self._card_k())  # the cycle cut short, if one was
        t_s = k * self.period_s
        self.flush_frames(k)  # its frames
        if isinstance(err, SafetyStop):
            self._trip(k, t_s, err.kind, err.message)
            if err.kind in CONTROLLED_STOP_KINDS and self._drive_on:
                self._controlled_stop(self._next_k)
        elif isinstance(err, NoCard):
            self._trip(k, t_s, "no_card", str(err))
        elif isinstance(err, CardTimeout):
            self._trip(k, t_s, "feedback_timeout", str(err))
        elif isinstance(err, CardError):
            self._trip(k, t_s, type(err).__name__, str(err))
        elif isinstance(err, KeyboardInterrupt | Interrupted):
            reason = self._stop_reason or "interrupted"
            self._trip(k, t_s, "interrupted", reason)
            if isinstance(err, KeyboardInterrupt):
                wrapped = Interrupted(reason)
                wrapped.__cause__ = err
                return wrapped
        elif isinstance(err, Exception):
            # A bug or an unexpected error still gets its reason logged.
            self._trip(k, t_s, type(err).__name__, str(err))
        return err

    def _trip(self, k: int, t_s: float, kind: str, message: str) -> None:
        self.summary.stop_kind = kind
        self.summary.stop_message = message
        self._event(k, t_s, kind, message)

    def _controlled_stop(self, k: int) -> None:
        """Brake the cart with a zero-velocity setpoint for up to stop_ramp_s, cycles
        ``k``, ``k + 1``, ... (their frames logged like a cycle's)."""
        n = max(1, round(self.rig.safety.stop_ramp_s / self.period_s))
        prev_x: float | None = None
        timeout = self.rig.safety.feedback_timeout_periods * self.period_s
        try:
            for i in range(n):
                kk = k + i
                self._next_k = kk + 1
                if not self.lockstep:
                    self._wait(kk)
                self.card.sync(kk)
                fb = self.card.read_feedback(kk, timeout)
                self.card.command(kk, 0.0, axis=0, mode=CommandMode.VELOCITY)
                self.flush_frames(kk)
                x = fb.y[0]
                if prev_x is not None and abs(x - prev_x) / self.period_s < 0.005:
                    break
                prev_x = x
        except HilError as err:
            log.warning("controlled stop cut short: %s", err)

    def _cycles(self, n_cycles: int) -> int:
        card = self.card
        rec = self.recorder
        # One writer per topic, found once (None: no recorder, or one that does not keep
        # the topic, and its payload is not built); each payload built in its file shape.
        w = LoopWriters.of(rec, truth=self.truth is not None, frames=self.frames is not None)
        put_fb, put_ctl, put_cmd, put_timing, put_truth = w.fb, w.ctl, w.cmd, w.timing, w.truth
        put_cycle = w.cycle  # the five in one call (None: each its own)
        # /feedback's counts and y as the Feedback's tuples into put_cycle's recorder (its
        # JSON arrays, its scene takes any sequence), lists for any other (in memory)
        tuples = put_cycle is not None
        self._put_rx, self._put_tx, self._flush_if_due = w.rx, w.tx, w.flush
        period = self.period_s
        wait_s = FEEDBACK_WAIT_FRACTION * period
        max_missed = self.rig.safety.feedback_timeout_periods
        missed_run = 0
        u_held = 0.0  # what a newly enabled drive holds until its first Command
        n_out = self.rig.n_outputs
        clock = self.clock
        summary = self.summary
        late_list = self._late_us
        comp_list = self._compute_us
        sq_sum = self._sq_sum = [0.0] * (n_out - 1)
        lockstep = self.lockstep
        slot = 0
        seq = self.start_sequence
        fixed_t = self._fixed_t
        tuning = self.tuning
        self._balance_cycles = 0
        # The methods every cycle calls, looked up once (none changes during a run).
        sync = card.sync
        read_feedback = card.read_feedback
        command = card.command
        check_feedback = self.safety.check_feedback
        card_periods = self.safety.card_periods
        clamp = self.safety.clamp  # (limit()'s (u, saturated))
        est = self.estimator  # (None: it needs no model, and so not the command either)
        command_applied = est.command_applied if getattr(est, "uses_command", True) else None
        step = self.controller.step
        truth_of = self.truth if put_truth is not None else None
        # Internals that are /controller's record (PIDNNC's; not a swing-up's) go as they are
        ctl_as_is = getattr(self.controller, "internals_logged", False) is True and seq is None
        # takes_floats (the PIDNNC): y and x_hat as lists of floats, no numpy (issue #24)
        floats = getattr(self.controller, "takes_floats", False) is True
        set_log_internals(self.controller, put_ctl is not None)  # base.Controller
        as_y, estimate = outputs_and_estimate(est, floats)
        fast_meas = FAST_MEASUREMENT
        fb: Feedback
        for k in range(n_cycles):
            self._next_k = k + 1
            self._cycle_ns = None  # (a stop before the Sync is the clock's)
            if self._stop_reason is not None:
                raise Interrupted(f"stopped by {self._stop_reason}")
            if self._operator_stop is not None:
                self._stop_for_the_operator(k)
                return k
            if tuning is not None and tuning.pending:  # between two cycles, before the wait
                t_now = k * period if lockstep else clock() - self._t0
                log_now = self._log_time_ns(k, self._t0 + t_now)
                tuning.apply_pending(
                    k, t_now, log_now, self.controller, self.safety, self._event, rec
                )
            if lockstep:
                late_s = 0.0
                wake = clock()
                t_s = k * period
            else:
                late_s = self._wait(slot)
                wake = clock()
                t_s = wake - self._t0
            sync(k)
            # _log_time_ns() written out for lockstep (the same expression).
            log_ns = round(k * period * 1e9) if lockstep else self._log_time_ns(k, wake)
            self._cycle_ns = log_ns
            try:
                fb = read_feedback(k, wait_s)
            except CardTimeout as err:
                missed_run += 1
                summary.missed_feedback += 1
                self._check_bus_errors(k, t_s)
                if missed_run >= max_missed:
                    raise CardTimeout(
                        f"no valid feedback for {missed_run} consecutive cycles "
                        f"(feedback_timeout_periods = {max_missed}): {err}"
                    ) from err
                self._hold(k, t_s, u_held, missed_run)
                summary.cycles = k + 1
                slot = self._end_cycle(k, t_s, log_ns, slot, late_s)
                continue
            t_fb = clock()
            y = fb.y[:n_out]
            # Feedback to command first, the log after: /feedback and /controller are written
            # once the command is out (or on the way out of a trip), not in the latency.
            out = None
            done = False
            try:
                # Periods since the previous valid sample, by the card's clock (checked):
                # a host stall or a missed set shows there, not in the cycle count.
                periods = card_periods(fb, wake, missed_run + 1)
                cycles_since = missed_run + 1
                missed_run = 0
                check_feedback(fb, periods)
                if fixed_t and (seq is None or not seq.active):
                    self._check_interval(periods, cycles_since)  # loop_health
                y_arr = as_y(y)  # floats: the estimator keeps y itself (outputs_and_estimate)
                x_hat = estimate(y if floats else y_arr, periods)
                if fast_meas:  # measurement() written out (once a cycle)
                    meas = new_object(Measurement)
                    d = meas.__dict__
                    d["k"] = k
                    d["t_s"] = t_s
                    d["y"] = y_arr
                    d["x_hat"] = x_hat
                    d["periods"] = periods
                else:
                    meas = measurement(k, t_s, y_arr, x_hat, periods)
                out = step(meas) if seq is None else self._control(meas, periods)
                u_raw = out.u
                u, saturated = clamp(u_raw)
                peer_s = card.peer_time_s
                if self._drive_on:  # a drive that is off gets no Command (its watchdog)
                    command(k, u)
                if command_applied is not None:
                    command_applied(u)
                u_held = u
                t_done = clock()
                internals = out.internals
                if internals.get("eta_bound_defined") is True:
                    summary.eta_bound_cycles += 1
                    if internals.get("eta_capped") is True:
                        summary.eta_capped_cycles += 1
                done = True
            finally:
                # (put_cycle writes them below with the others, but on the way out of a trip)
                if put_fb is not None:
                    card_s = fb.card_time_s  # None: not reported, absent as the log has it
                    if card_s is not None:
                        fb_msg = {
                            "k": k,
                            "t": t_s,
                            "seq": fb.seq,
                            "card_time_s": card_s,
                            "counts": fb.counts if tuples else list(fb.counts),
                            "y": y if tuples else list(y),
                        }
                    else:
                        fb_msg = {"k": k, "t": t_s, "seq": fb.seq, "counts": list(fb.counts)}
                        fb_msg["y"] = list(y)
                    if put_cycle is None or not done:
                        put_fb(log_ns, fb_msg)
                if put_ctl is not None and out is not None:  # (the writer puts the rows in)
                    ints = out.internals
                    ctl_msg = ints if ctl_as_is else {"k": k, "t": t_s, **ints}
                    if put_cycle is None or not done:
                        put_ctl(log_ns, ctl_msg)
            # The host's own: an in-process sim's time inside command() is the card's.
            compute_us = (t_done - t_fb - (card.peer_time_s - peer_s)) * 1e6
            late_us = late_s * 1e6
            late_list.append(late_us)
            comp_list.append(compute_us)
            summary.cycles = k + 1
            x = y[0]
            if abs(x) > summary.max_abs_x_m:
                summary.max_abs_x_m = abs(x)
            if seq is None or not seq.active:  # RMS theta: of the balancing cycles only
                self._balance_cycles += 1
                if n_out == 2:  # the single rig's one angle, without the loop
                    theta = y[1]
                    sq_sum[0] += theta * theta
                else:
                    for i in range(n_out - 1):
                        sq_sum[i] += y[i + 1] * y[i + 1]
            summary.final_x_m = x
            if put_cycle is not None:  # the writes of the finally above and of the else below
                late = 0.0 if late_us == 0.0 else round(late_us * 1e3) / 1e3
                put_cycle(
                    log_ns,
                    fb_msg,
                    ctl_msg,
                    {"k": k, "t": t_s, "u": u, "u_raw": u_raw, "saturated": saturated},
                    {"k": k, "late_us": late, "compute_us": round(compute_us * 1e3) / 1e3},
                    truth_of(k, t_s) if truth_of is not None else None,
                )
            else:
                if put_cmd is not None:
                    put_cmd(
                        log_ns,
                        {
                            "k": k,
                            "t": t_s,
                            "u": u,
                            "u_raw": u_raw,
                            "saturated": saturated,
                        },
                    )
                if put_timing is not None:  # to the ns (frames.to_ns_us, written out; 0.0 as it)
                    late = 0.0 if late_us == 0.0 else round(late_us * 1e3) / 1e3
                    comp = round(compute_us * 1e3) / 1e3
                    put_timing(log_ns, {"k": k, "late_us": late, "compute_us": comp})
                if truth_of is not None and (truth := truth_of(k, t_s)) is not None:
                    put_truth(log_ns, truth)  # type: ignore[misc]
            if self.on_status is not None and k % self.status_every == 0:
                self.on_status(self._status(k, t_s, tuple(y), u, late_us))
            slot = self._end_cycle(k, t_s, log_ns, slot, late_s)
            if not lockstep and self._card_time_done(fb.card_time_s):
                return k + 1  # --duration is card time
        return n_cycles

    def _hold(self, k: int, t_s: float, u: float, in_a_row: int) -> None:
        """A cycle without feedback: send the previous command again (the drive on), count
        and log it."""
        if self._drive_on:
            self.card.command(k, u)
        n = self.summary.missed_feedback
        if n == 1 or n % MISSED_EVENT_EVERY == 0:
            self._event(
                k,
                t_s,
                "feedback_missed",
                f"no valid feedback for k={k}: holding u = {u:+.4f} m/s^2 "
                f"({n} missed so far, {in_a_row} in a row)",
            )

    def _finish_summary(self) -> None:
        s = self.summary
        card_s = None if self.lockstep else self.card_duration_s
        s.duration_s = s.cycles * self.period_s if card_s is None else card_s
        s.bus_errors = self.card.stats.bus_errors
        s.saturated_cycles = self.safety.saturated_cycles
        n_valid = getattr(self, "_balance_cycles", 0)  # valid feedback while balancing
        if n_valid:
            s.rms_theta_rad = tuple(math.sqrt(v / n_valid) for v in self._sq_sum)
        if self._late_us:
            late = sorted(self._late_us)
            s.late_p99_us = percentile(late, 99.0)
            s.late_max_us = late[-1]
            if self._compute_us:
                comp = sorted(self._compute_us)
                s.compute_median_us = median(comp)
                s.compute_p99_us = percentile(comp, 99.0)

    @property
    def compute_us(self) -> list[float]:
        """Per-cycle compute times in µs (feedback received → command sent, less the
        time an in-process simulated card spent handling the Command)."""
        return self._compute_us

    @property
    def late_us(self) -> list[float]:
        """Per-cycle wake-up lateness in µs."""
        return self._late_us
