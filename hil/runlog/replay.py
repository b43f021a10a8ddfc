"""Offline replay of a recorded run: bit-exact verification, counterfactuals, bus replay.

Three things can be done with a run log (:func:`hil.runlog.mcap_read.read_run`):

* :func:`verify` rebuilds the estimator, the controller and the safety limits from the
  run's metadata, feeds them the logged ``/feedback`` outputs ``y`` and checks that every
  logged ``/command`` (``u``, ``u_raw``, ``saturated``) comes out *bit for bit* the same.
  Floats are compared by their IEEE-754 bits; JSON stores floats with ``repr`` so they
  survive the round trip exactly.
* :func:`counterfactual` runs another controller over the logged feedback, *open loop*:
  the commands it computes were never applied, so the feedback does not react to them.
  :func:`write_counterfactual` stores the result as a new MCAP file.
* :func:`replay_to_bus` re-sends the logged host-to-card frames (``/can/tx``) on a
  python-can bus with their original relative timing.

The per-cycle command path replayed here is the loop's (:mod:`hil.control.loop`)::

    check_outputs(y) -> x_hat = estimator.update(y, periods) -> out = controller.step(...)
    -> lim = SafetyMonitor.limit(out.u) -> logged u = lim.u, u_raw = lim.u_raw

Nothing here prints; :mod:`hil.cli.logs` does.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import can
import numpy as np

from hil.control.controllers.base import Controller, Measurement
from hil.control.controllers.lqr import LqrController
from hil.control.controllers.pidnnc import Pidnnc
from hil.control.estimator import BackwardDifference, HistoryInit
from hil.control.loop import NON_TRIP_EVENTS
from hil.control.safety import LimitedCommand, SafetyMonitor
from hil.errors import BackendUnavailable, ConfigError, HilError, SafetyStop
from hil.rig.config import RigConfig, parse_rig
from hil.runlog.mcap_read import RunLog, RunLogError
from hil.runlog.recording import RUN_METADATA, McapRecorder

__all__ = [
    "COUNTERFACTUAL_MODE",
    "NON_TRIP_EVENT_KINDS",
    "BusTarget",
    "Comparison",
    "CounterfactualResult",
    "Divergence",
    "ReplayStop",
    "ReplayedCycle",
    "VerifyResult",
    "compare_commands",
    "controller_from_description",
    "controller_from_log",
    "counterfactual",
    "estimator_from_log",
    "logged_frames",
    "parse_target",
    "replay_commands",
    "replay_to_bus",
    "rig_from_log",
    "run_metadata",
    "same_float",
    "send_frames",
    "stop_event",
    "verify",
    "write_counterfactual",
]

log = logging.getLogger(__name__)

COUNTERFACTUAL_MODE: Final = "open-loop counterfactual"
"""Value of the metadata key ``mode`` (and text printed) for a counterfactual run."""

NON_TRIP_EVENT_KINDS: Final = NON_TRIP_EVENTS | {"counterfactual"}
"""``/events`` kinds that are part of every run; any other kind is what stopped it."""

DEFAULT_REPLAY_CHANNEL: Final = "hil-replay"
"""python-can virtual channel used by ``--to vcan``."""

_DOUBLE: Final = struct.Struct("<d")


# -- metadata ----------------------------------------------------------------------------


def run_metadata(runlog: RunLog) -> dict[str, Any]:
    """The ``"run"`` metadata with each value JSON-decoded where it is JSON.

    Lenient on purpose: a value that is not valid JSON (a plain string such as
    ``backend = "vcan"``) is returned as the string itself, so that a log is never
    unreadable because of one badly encoded field. Empty dict if there is no metadata.
    """
    raw = runlog.metadata.get(RUN_METADATA, {})
    out: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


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
        rig = replace(rig, period_s=float(period))
    return rig


def controller_from_description(desc: Mapping[str, Any]) -> Controller:
    """Rebuild a controller from its ``describe()`` output.

    Raises:
        ConfigError: unknown ``type`` or an invalid description.
    """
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
    return controller_from_description(desc)


def estimator_from_log(runlog: RunLog, rig: RigConfig) -> BackwardDifference:
    """The run's state estimator (metadata ``estimator``: ``{kind, history_init}``).

    A log without ``estimator`` metadata gets the loop's default (``first-sample``).

    Raises:
        ConfigError: an unknown estimator kind or history_init.
    """
    est = run_metadata(runlog).get("estimator")
    history: HistoryInit = "first-sample"
    if isinstance(est, Mapping):
        kind = est.get("kind", "backward_difference")
        if kind != "backward_difference":
            raise ConfigError(f"cannot rebuild an estimator of kind {kind!r}")
        h = est.get("history_init", "first-sample")
        if h not in ("first-sample", "zero"):
            raise ConfigError(f"unknown estimator history_init {h!r}")
        history = h
    else:
        log.warning("%s: no estimator metadata; assuming first-sample history", runlog.path)
    return BackwardDifference(rig.period_s, rig.n_outputs, history_init=history)


def stop_event(runlog: RunLog) -> dict[str, Any] | None:
    """The first ``/events`` message that is a trip or stop (not handshake/enable/...)."""
    for ev in runlog.topic("/events"):
        if ev.get("kind") not in NON_TRIP_EVENT_KINDS:
            return ev
    return None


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


def replay_commands(
    feedback: Sequence[Mapping[str, Any]],
    controller: Controller,
    estimator: BackwardDifference,
    rig: RigConfig,
    *,
    open_loop: bool = False,
) -> tuple[list[ReplayedCycle], list[ReplayStop]]:
    """Recompute the commands of the loop for the logged ``/feedback`` messages.

    Resets ``controller`` and ``estimator`` first, then runs the loop's command path for
    each message in order, with a fresh :class:`SafetyMonitor` of ``rig``.

    Args:
        feedback: ``/feedback`` payloads (``k``, ``t``, ``y``; ``log_time_ns`` if read).
        controller: the controller to run.
        estimator: the state estimator.
        rig: limits (``[safety]``, ``[rail]``) and period.
        open_loop: counterfactual mode: a ``saturation`` trip is recorded (``continued``)
            and the command is still clamped, instead of ending the replay, because a
            controller that was never in the loop is not judged by the original run's trip.

    Returns:
        The cycles that produced a command, and the trips met (the last one ends the
        replay unless it was ``continued``).
    """
    controller.reset()
    estimator.reset()
    safety = SafetyMonitor(rig)
    u_max = rig.safety.u_max_mps2
    n_out = rig.n_outputs
    cycles: list[ReplayedCycle] = []
    stops: list[ReplayStop] = []
    prev_k: int | None = None
    for fb in feedback:
        k = int(fb["k"])
        # Cycles whose feedback was missed (and tolerated) are not in /feedback; the
        # live run's glitch check allowed for the periods since the last sample.
        periods = 1 if prev_k is None else max(1, k - prev_k)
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
            out = controller.step(Measurement(k=k, t_s=t_s, y=y_arr, x_hat=x_hat))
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
            lim = _clamp(out.u, u_max)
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


# -- verification ------------------------------------------------------------------------


def same_float(a: Any, b: Any) -> bool:
    """True if ``a`` and ``b`` are numbers with identical IEEE-754 double bits.

    Unlike ``==`` this tells ``0.0`` from ``-0.0`` and treats equal NaNs as the same.
    """
    if isinstance(a, bool) or isinstance(b, bool):
        return False
    if not isinstance(a, int | float) or not isinstance(b, int | float):
        return False
    return _DOUBLE.pack(float(a)) == _DOUBLE.pack(float(b))


@dataclass(frozen=True)
class Divergence:
    """The first cycle where the replay does not reproduce the log.

    Attributes:
        k: cycle index.
        field: ``u``, ``u_raw``, ``saturated``, ``trip`` (the replay tripped where the
            log has a command), ``missing_command`` or ``missing_feedback``.
        logged: the logged value (None if absent).
        replayed: the recomputed value (None if absent; the trip text for ``trip``).
    """

    k: int
    field: str
    logged: Any
    replayed: Any

    def describe(self) -> str:
        """One line: the cycle and both values (floats with ``repr``, i.e. all digits)."""
        return f"cycle k={self.k}: {self.field} logged {self.logged!r}, replayed {self.replayed!r}"


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :func:`verify`.

    Attributes:
        ok: every logged command was reproduced bit for bit.
        cycles: commands compared and found identical (before any divergence).
        divergence: the first difference, or None.
        end: how the replay ended, in words.
        truncated: the log file was truncated.
        logged_stop: the run's logged stop/trip event, if any.
        replay_stop: the trip the replay met, if any.
    """

    ok: bool
    cycles: int
    divergence: Divergence | None
    end: str
    truncated: bool
    logged_stop: dict[str, Any] | None = None
    replay_stop: ReplayStop | None = None


def _by_k(messages: Sequence[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    for m in messages:
        if isinstance(m.get("k"), int):
            out.setdefault(int(m["k"]), m)
    return out


def verify(runlog: RunLog) -> VerifyResult:
    """Check every logged command against an offline replay of the run, bit for bit.

    A run that ended in a trip has feedback without a command for its last cycle(s): the
    replay must stop there too (or at least not produce a command the log lacks). A
    counterfactual file (metadata ``mode``) is replayed open-loop, as it was made.

    Raises:
        RunLogError: the log lacks the metadata, or has no feedback/commands to verify.
        ConfigError: the metadata does not describe a rebuildable run.
    """
    meta = run_metadata(runlog)
    rig = rig_from_log(runlog)
    controller = controller_from_log(runlog)
    estimator = estimator_from_log(runlog, rig)
    feedback = runlog.topic("/feedback")
    commands = _by_k(runlog.topic("/command"))
    if not feedback or not commands:
        raise RunLogError(f"{runlog.path}: no /feedback and /command messages to verify")
    open_loop = meta.get("mode") == COUNTERFACTUAL_MODE
    cycles, stops = replay_commands(feedback, controller, estimator, rig, open_loop=open_loop)
    final_stop = stops[-1] if stops and not stops[-1].continued else None
    logged_stop = stop_event(runlog)
    checked = 0
    replayed_ks: set[int] = set()
    last_cmd_k = max(commands)

    def result(div: Divergence | None, end: str) -> VerifyResult:
        return VerifyResult(
            ok=div is None,
            cycles=checked,
            divergence=div,
            end=end,
            truncated=runlog.truncated,
            logged_stop=logged_stop,
            replay_stop=final_stop,
        )

    for cyc in cycles:
        replayed_ks.add(cyc.k)
        cmd = commands.get(cyc.k)
        if cmd is None:
            if cyc.k < last_cmd_k:
                return result(Divergence(cyc.k, "missing_command", None, cyc.u), "")
            continue  # after the last logged command: the run stopped or the file was cut
        for name, replayed in (("u", cyc.u), ("u_raw", cyc.u_raw)):
            if not same_float(cmd.get(name), replayed):
                return result(Divergence(cyc.k, name, cmd.get(name), replayed), "")
        if cmd.get("saturated") is not cyc.saturated:
            return result(Divergence(cyc.k, "saturated", cmd.get("saturated"), cyc.saturated), "")
        checked += 1
    if final_stop is not None and final_stop.k in commands:
        cmd = commands[final_stop.k]
        trip = f"safety trip {final_stop.kind}: {final_stop.message}"
        return result(Divergence(final_stop.k, "trip", cmd.get("u"), trip), "")
    missing = sorted(set(commands) - replayed_ks)
    if missing:
        return result(
            Divergence(missing[0], "missing_feedback", commands[missing[0]].get("u"), None), ""
        )
    return result(None, _end_text(runlog, final_stop, logged_stop, len(feedback), checked))


def _end_text(
    runlog: RunLog,
    final_stop: ReplayStop | None,
    logged_stop: dict[str, Any] | None,
    n_feedback: int,
    checked: int,
) -> str:
    logged = f"{logged_stop['kind']}" if logged_stop is not None else None
    if final_stop is not None:
        text = f"replay stops at cycle k={final_stop.k} with trip '{final_stop.kind}'"
        if logged is not None:
            same = "as logged" if logged == final_stop.kind else f"logged: '{logged}'"
            text += f" ({same})"
        return text
    extra = n_feedback - checked
    if runlog.truncated and logged is None:
        # The recorder never closed the file: the run went on past what was recovered.
        text = "file truncated: the rest of the run is not in the file"
        if extra > 0:
            text += f" ({extra} last feedback sample(s) without their command)"
        return text
    if extra > 0:
        why = f"run stopped: '{logged}'" if logged is not None else "no stop event"
        text = f"{extra} last feedback sample(s) without a command ({why})"
    else:
        text = f"run stopped: '{logged}'" if logged is not None else "run complete"
    if runlog.truncated:
        text += "; file truncated"
    return text


# -- counterfactual ----------------------------------------------------------------------


@dataclass(frozen=True)
class Comparison:
    """Commands of two controllers over the same cycles, m/s^2.

    Attributes:
        cycles: number of cycles compared (both have a command).
        rms_a: RMS of the first (original) commands.
        rms_b: RMS of the second (counterfactual) commands.
        rms_difference: RMS of ``b - a``.
        max_abs_difference: ``max |b - a|``.
        max_difference_k: the cycle of that maximum (None if no cycles).
        correlation: Pearson correlation of a and b (NaN if either is constant).
        identical: every pair is bit-for-bit identical and no cycle is missing.
    """

    cycles: int
    rms_a: float
    rms_b: float
    rms_difference: float
    max_abs_difference: float
    max_difference_k: int | None
    correlation: float
    identical: bool


def compare_commands(a: Mapping[int, float], b: Mapping[int, float]) -> Comparison:
    """Compare two command sequences keyed by cycle ``k`` over their common cycles."""
    ks = sorted(set(a) & set(b))
    identical = set(a) == set(b) and all(same_float(a[k], b[k]) for k in ks)
    if not ks:
        nan = math.nan
        return Comparison(0, nan, nan, nan, nan, None, nan, identical)
    ua = np.asarray([a[k] for k in ks], dtype=np.float64)
    ub = np.asarray([b[k] for k in ks], dtype=np.float64)
    diff = ub - ua
    i_max = int(np.argmax(np.abs(diff)))
    sa = float(np.std(ua))
    sb = float(np.std(ub))
    corr = math.nan
    if sa > 0.0 and sb > 0.0:
        corr = float(np.mean((ua - ua.mean()) * (ub - ub.mean())) / (sa * sb))
    return Comparison(
        cycles=len(ks),
        rms_a=float(np.sqrt(np.mean(ua * ua))),
        rms_b=float(np.sqrt(np.mean(ub * ub))),
        rms_difference=float(np.sqrt(np.mean(diff * diff))),
        max_abs_difference=float(abs(diff[i_max])),
        max_difference_k=ks[i_max],
        correlation=corr,
        identical=identical,
    )


@dataclass(frozen=True)
class CounterfactualResult:
    """Outcome of :func:`counterfactual`.

    Attributes:
        controller: ``describe()`` of the counterfactual controller.
        original_controller: the run's controller description (None if absent).
        cycles: the recomputed cycles.
        stops: trips met (a ``continued`` saturation trip, or the one that ended it).
        comparison: original commands (a) vs counterfactual (b).
    """

    controller: dict[str, Any]
    original_controller: dict[str, Any] | None
    cycles: list[ReplayedCycle]
    stops: list[ReplayStop]
    comparison: Comparison


def counterfactual(
    runlog: RunLog,
    controller_name: str,
    *,
    eta: float | None = None,
    eta_mode: str | None = None,
    gains: str = "designed",
) -> CounterfactualResult:
    """Run another controller, open loop, over the logged feedback.

    The controller is built by :func:`hil.control.design.build_controller` for the run's rig;
    the estimator is the run's. Only the feedback cycles the original run accepted are
    used: the replay stops where the safety check of the logged outputs trips.

    Raises:
        RunLogError: the log lacks the metadata or feedback.
        ConfigError: invalid controller settings or rig.
    """
    from hil.control.design import build_controller  # control's import is slow; only when needed

    rig = rig_from_log(runlog)
    controller = build_controller(controller_name, rig, eta=eta, eta_mode=eta_mode, gains=gains)
    estimator = estimator_from_log(runlog, rig)
    feedback = runlog.topic("/feedback")
    if not feedback:
        raise RunLogError(f"{runlog.path}: no /feedback messages to replay")
    cycles, stops = replay_commands(feedback, controller, estimator, rig, open_loop=True)
    original = {
        int(c["k"]): float(c["u"])
        for c in runlog.topic("/command")
        if isinstance(c.get("k"), int) and isinstance(c.get("u"), int | float)
    }
    comparison = compare_commands(original, {c.k: c.u for c in cycles})
    orig_desc = run_metadata(runlog).get("controller")
    return CounterfactualResult(
        controller=controller.describe(),
        original_controller=dict(orig_desc) if isinstance(orig_desc, Mapping) else None,
        cycles=cycles,
        stops=stops,
        comparison=comparison,
    )


def _strip(payload: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in payload.items() if k != "log_time_ns"}


def write_counterfactual(
    runlog: RunLog, result: CounterfactualResult, out_path: str | Path
) -> Path:
    """Write the counterfactual as an MCAP run log.

    It holds the original ``/feedback``, the counterfactual's ``/command`` and
    ``/controller``, the original commands as ``/original/command``, and ``/events``
    saying it is an open-loop counterfactual. Its ``"run"`` metadata is the original's
    with ``controller`` replaced, ``mode = "open-loop counterfactual"`` and a
    ``counterfactual`` record (source file, original controller).

    Raises:
        HilError: the output cannot be written (or would overwrite the input).
    """
    out = Path(out_path)
    if out.resolve() == Path(runlog.path).resolve():
        raise HilError(f"refusing to overwrite the input log {runlog.path}")
    meta = run_metadata(runlog)
    meta["controller"] = result.controller
    meta["mode"] = COUNTERFACTUAL_MODE
    meta["counterfactual"] = {
        "source": str(runlog.path),
        "source_truncated": runlog.truncated,
        "original_controller": result.original_controller,
        "note": "open loop: these commands were never applied; /feedback is the original run's",
    }
    encoded = {k: json.dumps(v) for k, v in meta.items()}
    first_ns = result.cycles[0].log_time_ns if result.cycles else 0
    try:
        with McapRecorder(out) as rec:
            rec.metadata(RUN_METADATA, encoded)
            rec.write(
                "/events",
                first_ns,
                {
                    "t": 0.0,
                    "kind": "counterfactual",
                    "message": f"{COUNTERFACTUAL_MODE} of {runlog.path} with "
                    f"{result.controller.get('type')}",
                },
            )
            cmd_by_k = {int(c["k"]): c for c in runlog.topic("/command") if "k" in c}
            by_k = {c.k: c for c in result.cycles}
            stops = {s.k: s for s in result.stops}
            for fb in runlog.topic("/feedback"):
                k = int(fb["k"])
                ns = int(fb.get("log_time_ns", first_ns))
                rec.write("/feedback", ns, _strip(fb))
                cyc = by_k.get(k)
                if cyc is not None:
                    rec.write("/controller", ns, {"k": k, "t": cyc.t_s, **cyc.internals})
                    rec.write(
                        "/command",
                        ns,
                        {
                            "k": k,
                            "t": cyc.t_s,
                            "u": cyc.u,
                            "u_raw": cyc.u_raw,
                            "saturated": cyc.saturated,
                        },
                    )
                orig = cmd_by_k.get(k)
                if orig is not None:
                    rec.write("/original/command", ns, _strip(orig))
                stop = stops.get(k)
                if stop is not None:
                    what = "would trip (open loop, continued)" if stop.continued else "trip"
                    rec.write(
                        "/events",
                        ns,
                        {
                            "t": float(fb.get("t", 0.0)),
                            "kind": stop.kind,
                            "message": f"{what}: {stop.message}",
                        },
                    )
    except OSError as err:
        raise HilError(f"cannot write {out}: {err.strerror or err}") from err
    return out


# -- re-sending frames on a bus ----------------------------------------------------------


@dataclass(frozen=True)
class BusTarget:
    """Where :func:`replay_to_bus` sends.

    Attributes:
        uri: as given.
        interface: python-can interface name.
        channel: python-can channel.
        bitrate: bit/s for interfaces that take one (None: virtual/SocketCAN).
        hardware: True for a real bus (refused without ``force``).
    """

    uri: str
    interface: str
    channel: str
    bitrate: int | None
    hardware: bool


def parse_target(
    uri: str, *, channel: str = DEFAULT_REPLAY_CHANNEL, bitrate: int = 1_000_000
) -> BusTarget:
    """Parse ``--to``: ``vcan`` (python-can virtual bus ``channel``), ``virtual:NAME``,
    SocketCAN ``vcanN`` (kernel virtual, allowed) or a hardware URI of
    :func:`drivers.registry.parse_uri` (``canN``, ``slcan:...``, ``pcan:...``,
    ``can:IF:CH``), marked ``hardware``.

    Raises:
        BackendUnavailable: an unknown or malformed URI.
    """
    from drivers.registry import parse_uri

    uri = uri.strip()
    if uri == "vcan":
        return BusTarget(uri, "virtual", channel, None, hardware=False)
    parsed = parse_uri(uri)
    if parsed.scheme == "virtual" or (parsed.scheme == "can" and parsed.interface == "virtual"):
        return BusTarget(uri, "virtual", parsed.channel, None, hardware=False)
    if parsed.scheme == "socketcan":
        is_virtual = parsed.channel.startswith("vcan")
        return BusTarget(uri, "socketcan", parsed.channel, None, hardware=not is_virtual)
    rate = parsed.bitrate if parsed.bitrate is not None else bitrate
    return BusTarget(uri, parsed.interface, parsed.channel, rate, hardware=True)


def logged_frames(
    runlog: RunLog, topic: str = "/can/tx", *, cycle_timing: bool = False
) -> list[can.Message]:
    """The frames of ``topic`` as :class:`can.Message`, in logged order.

    ``timestamp`` is the frame's logged host time ``t`` (s, relative to the start of the
    run's frame clock); ``is_rx`` is True for ``/can/rx``.

    With ``cycle_timing`` the timestamp is instead the cycle's log time plus the frame's
    offset from the first frame of its cycle: a lockstep run ran as fast as the CPU
    allowed, so only its cycle grid (``k * T``) has the rig's timing.

    Raises:
        RunLogError: a frame record is malformed.
    """
    out: list[can.Message] = []
    is_rx = topic.endswith("rx")
    for msg in runlog.topic(topic):
        cycle_s = int(msg.get("log_time_ns", 0)) / 1e9
        first_t: float | None = None
        for fr in msg.get("frames", []):
            try:
                data = bytes.fromhex(str(fr["data"]))
                arb_id = int(fr["id"])
                t_s = float(fr["t"])
            except (KeyError, TypeError, ValueError) as err:
                raise RunLogError(f"{runlog.path}: malformed frame on {topic}: {fr!r}") from err
            if cycle_timing:
                first_t = t_s if first_t is None else first_t
                t_s = cycle_s + (t_s - first_t)
            out.append(
                can.Message(
                    timestamp=t_s,
                    arbitration_id=arb_id,
                    is_extended_id=arb_id > 0x7FF,
                    data=data,
                    is_rx=is_rx,
                )
            )
    return out


def send_frames(
    bus: can.BusABC,
    frames: Sequence[can.Message],
    *,
    speed: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Send ``frames`` in order, keeping their relative timestamps.

    Args:
        bus: an open bus.
        frames: messages with timestamps in seconds.
        speed: time scale; 2.0 replays twice as fast; 0 sends without waiting.
        clock: monotonic clock, s (injectable for tests).
        sleep: sleep function, s (injectable for tests).

    Returns:
        The number of frames sent.

    Raises:
        ConfigError: a negative or non-finite speed.
        HilError: the bus refused a frame.
    """
    if not (math.isfinite(speed) and speed >= 0.0):
        raise ConfigError(f"--speed must be >= 0, got {speed}")
    if not frames:
        return 0
    t_first = frames[0].timestamp
    start = clock()
    for i, msg in enumerate(frames):
        if speed > 0.0:
            delay = start + (msg.timestamp - t_first) / speed - clock()
            if delay > 0.0:
                sleep(delay)
        try:
            bus.send(msg)
        except can.CanError as err:
            raise HilError(
                f"sending frame {i} (id 0x{msg.arbitration_id:x}) failed: {err}"
            ) from err
    return len(frames)


def replay_to_bus(
    runlog: RunLog,
    target: BusTarget,
    *,
    force: bool = False,
    speed: float = 1.0,
    cycle_timing: bool = False,
) -> int:
    """Re-send the run's ``/can/tx`` frames on ``target`` with their original timing
    (or the cycle grid's, see :func:`logged_frames`).

    Returns:
        The number of frames sent.

    Raises:
        ConfigError: ``target`` is real hardware and ``force`` is False.
        BackendUnavailable: the bus cannot be opened.
        HilError: a send failed.
        RunLogError: malformed frames in the log.
    """
    if target.hardware and not force:
        raise ConfigError(
            f"refusing to send logged frames to real hardware '{target.uri}' "
            "(they command a drive); pass --force if that is really wanted"
        )
    frames = logged_frames(runlog, "/can/tx", cycle_timing=cycle_timing)
    kwargs: dict[str, Any] = {}
    if target.bitrate is not None:
        kwargs["bitrate"] = target.bitrate
    try:
        bus = can.Bus(interface=target.interface, channel=target.channel, **kwargs)
    except (ImportError, can.CanError, OSError, ValueError) as err:
        raise BackendUnavailable(
            f"cannot open {target.interface} channel '{target.channel}': {err}"
        ) from err
    try:
        return send_frames(bus, frames, speed=speed)
    finally:
        bus.shutdown()
