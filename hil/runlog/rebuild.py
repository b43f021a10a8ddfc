"""The run rebuilt offline from its log, and the loop's command path replayed over it.

:func:`rig_from_log`, :func:`controller_from_log` and :func:`estimator_from_log` rebuild
what ran from the ``"run"`` metadata; :func:`replay_commands` feeds logged ``/feedback``
through the loop's per-cycle command path (:mod:`hil.control.loop`)::

    check_outputs(y) -> x_hat = estimator.update(y, periods)
    -> out = controller.step(Measurement(..., x_hat, periods))
    -> lim = SafetyMonitor.limit(out.u) -> logged u = lim.u, u_raw = lim.u_raw

Used by :mod:`hil.runlog.verify` (the same controller, bit for bit) and
:mod:`hil.runlog.counterfactual` (another controller, open loop).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from hil.control.controllers.base import Controller, ControlOutput, Measurement
from hil.control.controllers.lqr import LqrController
from hil.control.controllers.pidnnc import Pidnnc
from hil.control.estimator import (
    BackwardDifference,
    StateEstimator,
    estimator_from_description,
    sample_periods,
)
from hil.control.safety import LimitedCommand, SafetyMonitor
from hil.control.start import START_MODES, StartSequence
from hil.control.tuning import AppliedChange, apply_change
from hil.errors import ConfigError, SafetyStop
from hil.rig.config import RigConfig, parse_rig
from hil.rig.specs import Num
from hil.runlog.contents import run_metadata
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = [
    "ReplayStop",
    "ReplayedCycle",
    "controller_from_description",
    "controller_from_log",
    "estimator_from_log",
    "replay_commands",
    "rig_from_log",
    "start_from_log",
]

log = logging.getLogger(__name__)


def _required(meta: Mapping[str, Any], key: str, runlog: RunLog) -> Any:
    if key not in meta:
        raise RunLogError(
            f"{runlog.path}: run metadata has no '{key}': cannot rebuild the run offline"
        )
    return meta[key]


def rig_from_log(runlog: RunLog) -> RigConfig:
    """Rebuild the run's :class:`RigConfig` from metadata ``rig`` (``RigConfig.to_dict()``).

    The logged ``period_s`` wins over the rig tables' if they differ (a CLI override).

    Raises:
        RunLogError: no ``rig`` metadata, or it is not a rig description.
        ConfigError: the logged rig tables do not parse.
    """
    meta = run_metadata(runlog)
    rig_d = _required(meta, "rig", runlog)
    if not isinstance(rig_d, Mapping) or not isinstance(rig_d.get("tables"), Mapping):
        raise RunLogError(f"{runlog.path}: metadata 'rig' holds no rig tables")
    rig = parse_rig(rig_d["tables"], str(rig_d.get("source") or runlog.path))
    period = meta.get("period_s", rig_d.get("period_s"))
    if isinstance(period, int | float) and float(period) != rig.period_s:
        # the rig file's own range ([rig] period_s): a damaged value is refused here
        from hil.rig.schema import spec_at

        spec = spec_at(["rig", "period_s"])
        problem = spec.problem(period) if isinstance(spec, Num) else None
        if problem is not None:
            raise RunLogError(f"{runlog.path}: metadata 'period_s' {problem}")
        rig = replace(rig, period_s=float(period))
    return rig


def controller_from_description(
    desc: Mapping[str, Any], rig: RigConfig | None = None
) -> Controller:
    """Rebuild a controller from its ``describe()`` output (a plug-in's, with its
    ``plugin`` record, on ``rig``: :func:`hil.control.controllers.plugin.rebuild`).

    Raises:
        ConfigError: unknown ``type`` or an invalid description.
    """
    if "plugin" in desc and rig is not None:
        from hil.control.controllers.plugin import rebuild

        return rebuild(desc, rig)
    kind = desc.get("type")
    if kind == "lqr":
        return LqrController.from_describe(dict(desc))
    if kind == "pidnnc":
        return Pidnnc.from_describe(desc)
    raise ConfigError(f"cannot rebuild a controller of type {kind!r} (known: lqr, pidnnc)")


def controller_from_log(runlog: RunLog) -> Controller:
    """The run's controller, rebuilt from metadata ``controller``.

    Raises:
        RunLogError: no ``controller`` metadata.
        ConfigError: it does not describe a known controller.
    """
    desc = _required(run_metadata(runlog), "controller", runlog)
    if not isinstance(desc, Mapping):
        raise RunLogError(f"{runlog.path}: metadata 'controller' is not an object")
    return controller_from_description(desc, rig_from_log(runlog) if "plugin" in desc else None)


def estimator_from_log(runlog: RunLog, rig: RigConfig) -> StateEstimator:
    """The run's state estimator from its metadata ``estimator`` (the estimator's
    ``describe()``: kind, history_init and the kind's settings; an observer is designed
    again on the logged rig's design model).

    A log without ``estimator`` metadata gets the loop's default (backward difference,
    ``first-sample``).

    Raises:
        ConfigError: an unknown estimator kind, key or value.
    """
    est = run_metadata(runlog).get("estimator")
    if isinstance(est, Mapping):
        return estimator_from_description(est, rig)
    log.warning("%s: no estimator metadata; assuming first-sample history", runlog.path)
    return BackwardDifference(rig.period_s, rig.n_outputs, history_init="first-sample")


def start_from_log(runlog: RunLog, rig: RigConfig) -> StartSequence | None:
    """The run's start sequence (``--start catch`` or ``swing-up``: metadata ``start``),
    rebuilt by :func:`hil.control.start.start_sequence_for`, as the run built it; None
    for ``now`` (or a log without it, from before phases).

    Raises:
        RunLogError: ``start`` is not one of :data:`hil.control.start.START_MODES`.
        ConfigError: ``swing-up`` on a rig that has no swing-up (a double rig).
    """
    mode = run_metadata(runlog).get("start", "now")
    if mode not in START_MODES:
        raise RunLogError(f"{runlog.path}: metadata 'start' is {mode!r}, not one of {START_MODES}")
    if mode == "now":
        return None
    from hil.control.start import start_sequence_for

    return start_sequence_for(mode, rig)


# -- the replayed command path -----------------------------------------------------------


@dataclass(frozen=True)
class ReplayedCycle:
    """One cycle recomputed offline.

    Attributes:
        k: cycle index.
        t_s: the logged cycle time, s.
        log_time_ns: the ``/feedback`` message's log time, ns.
        u: command after the limits, m/s^2.
        u_raw: controller output before the limits, m/s^2.
        saturated: whether ``u`` was clamped.
        internals: the controller's internals of this cycle.
    """

    k: int
    t_s: float
    log_time_ns: int
    u: float
    u_raw: float
    saturated: bool
    internals: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ReplayStop:
    """A safety trip met during the replay.

    Attributes:
        k: cycle at which it happened (no command was produced for it unless
            ``continued``).
        kind: the :class:`SafetyStop` kind (``fallen``, ``saturation``, ...).
        message: its text.
        continued: True if an open-loop replay carried on past it (saturation only).
    """

    k: int
    kind: str
    message: str
    continued: bool = False


def _y_of(fb: Mapping[str, Any]) -> list[float] | None:
    """``y`` as floats; None if a value was non-finite (logged as null) or absent."""
    ys = fb.get("y")
    if not isinstance(ys, list) or any(not isinstance(v, int | float) for v in ys):
        return None
    return [float(v) for v in ys]


def _clamp(u_raw: float, u_max: float) -> LimitedCommand:
    if u_raw > u_max:
        return LimitedCommand(u=u_max, u_raw=u_raw, saturated=True)
    if u_raw < -u_max:
        return LimitedCommand(u=-u_max, u_raw=u_raw, saturated=True)
    return LimitedCommand(u=u_raw, u_raw=u_raw, saturated=False)


def _phase_step(
    start: StartSequence | None,
    controller: Controller,
    safety: SafetyMonitor,
    meas: Measurement,
    periods: float,
) -> ControlOutput:
    """The loop's ``PhasesMixin._control``: the start sequence's command before the
    handover; at the handover the controller reset and the angle limit on."""
    if start is None or not start.active:
        return controller.step(meas)
    dec = start.step(meas.k, meas.t_s, meas.y.tolist(), periods)
    if dec.changed:
        controller.reset()
        safety.set_checks(angle_limit=True)
    if dec.u is not None:
        return ControlOutput(dec.u, dec.internals)
    return controller.step(meas)


def replay_commands(
    feedback: Sequence[Mapping[str, Any]],
    controller: Controller,
    estimator: StateEstimator,
    rig: RigConfig,
    *,
    open_loop: bool = False,
    start: StartSequence | None = None,
    tuning: Sequence[AppliedChange] = (),
) -> tuple[list[ReplayedCycle], list[ReplayStop]]:
    """Recompute the commands of the loop for the logged ``/feedback`` messages.

    Resets ``controller`` and ``estimator`` first, then runs the loop's command path for
    each message in order, with a fresh :class:`SafetyMonitor` of ``rig``.

    Args:
        feedback: ``/feedback`` payloads (``k``, ``t``, ``y``; ``log_time_ns`` if read).
        controller: the controller to run.
        estimator: the state estimator (told each replayed command, as in the loop).
        rig: limits (``[safety]``, ``[rail]``) and period.
        open_loop: counterfactual mode: a ``saturation`` trip is recorded (``continued``)
            and the command is still clamped, instead of ending the replay, because a
            controller that was never in the loop is not judged by the original run's trip.
        start: the run's phases (:func:`start_from_log`), replayed as the loop runs them
            (:class:`hil.control.phases.PhasesMixin`): the start sequence's command and no
            angle limit until the handover, where the controller is reset.
        tuning: the run's live-tuning changes (its ``/tuning`` log,
            :func:`hil.control.tuning.applied_changes`), each applied as the loop did:
            before the first cycle at or after its ``k``.

    Returns:
        The cycles that produced a command, and the trips met (the last one ends the
        replay unless it was ``continued``).
    """
    controller.reset()
    estimator.reset()
    safety = SafetyMonitor(rig)
    if start is not None:
        start.reset()
        if start.active:
            safety.set_checks(angle_limit=False)  # not balancing yet
    n_out = rig.n_outputs
    cycles: list[ReplayedCycle] = []
    stops: list[ReplayStop] = []
    prev_k: int | None = None
    prev_card_t: float | None = None
    changes = list(tuning)
    for fb in feedback:
        k = int(fb["k"])
        while changes and changes[0].k <= k:
            apply_change(changes.pop(0), controller, safety)
        # Cycles whose feedback was missed (and tolerated) are not in /feedback; the live
        # run took the periods since the last sample from the card's clock, as here when
        # the log has it (hil.control.estimator.sample_periods).
        cycles_since = 1 if prev_k is None else max(1, k - prev_k)
        card_t = fb.get("card_time_s")
        if isinstance(card_t, int | float) and not isinstance(card_t, bool):
            periods = sample_periods(float(card_t), prev_card_t, rig.period_s, cycles_since)
            prev_card_t = float(card_t)
        else:
            periods = cycles_since
        prev_k = k
        t_s = float(fb.get("t", k * rig.period_s))
        y = _y_of(fb)
        try:
            if y is None:
                raise SafetyStop("non_finite", f"feedback y of cycle {k} is {fb.get('y')!r}")
            y = y[:n_out]
            safety.check_outputs(y, periods)
            y_arr = np.asarray(y, dtype=np.float64)
            x_hat = estimator.update(y_arr, periods)
            meas = Measurement(k=k, t_s=t_s, y=y_arr, x_hat=x_hat, periods=periods)
            out = _phase_step(start, controller, safety, meas, periods)
        except SafetyStop as err:
            stops.append(ReplayStop(k, err.kind, err.message))
            break
        try:
            lim = safety.limit(out.u)
        except SafetyStop as err:
            if not (open_loop and err.kind == "saturation"):
                stops.append(ReplayStop(k, err.kind, err.message))
                break
            if not any(s.kind == "saturation" for s in stops):
                stops.append(ReplayStop(k, err.kind, err.message, continued=True))
            lim = _clamp(out.u, safety.u_max_mps2)
        estimator.command_applied(lim.u)
        cycles.append(
            ReplayedCycle(
                k=k,
                t_s=t_s,
                log_time_ns=int(fb.get("log_time_ns", round(k * rig.period_s * 1e9))),
                u=lim.u,
                u_raw=lim.u_raw,
                saturated=lim.saturated,
                internals=dict(out.internals),
            )
        )
    return cycles, stops
