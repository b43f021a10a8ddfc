"""Figures of one recorded run: the metric functions on plain signals
(:func:`steady_state_offset`, :func:`recovery_time`, :func:`rms`) and
:func:`metrics_from_log`, which computes a :class:`RunMetrics` from a run's MCAP file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.campaigns.experiments.settings import RECOVERY_BAND_M, Pulse
from hil.control.adaptive_eta import EtaStats, eta_statistics
from hil.control.loop import ROUTINE_EVENTS
from hil.errors import ConfigError
from hil.runlog.mcap_read import RunLog

_BENIGN_LOOP_EVENTS = ROUTINE_EVENTS
_BENIGN_SIM_EVENTS = frozenset({"enable", "disable", "clear_fault"})


@dataclass(frozen=True)
class RunMetrics:
    """Figures of one run, computed from its MCAP file.

    Attributes:
        duration_s: time of the last feedback sample, s.
        completed: the run lasted its full duration without a safety event.
        steady_offset_m: mean x over the last ``steady_window_s`` of the run, m.
        steady_std_m: standard deviation of x over the same window, m.
        max_abs_x_m: max |x| over the run, m.
        max_dev_after_pulse_m: max |x - steady_offset| after the pulse start, m (None
            without a pulse).
        recovery_time_s: s from the pulse start until x is back within
            :data:`RECOVERY_BAND_M` of the steady offset and stays there (None without a
            pulse or when not recovered by the end; see ``recovered``).
        recovered: whether it recovered (None without a pulse).
        rms_theta_rad: RMS of each angle from ``settle_s`` on, rad.
        max_abs_theta_rad: max |angle| from ``settle_s`` on, rad.
        safety_events: ``"kind: message"`` of every non-routine loop or card event.
        initial_weights: PIDNNC ``[w1, w2, w3]`` rows at k = 0 (None for the LQR).
        final_weights: PIDNNC rows after the last update (None for the LQR).
        max_rel_weight_change: max over active weights of ``|w - w(0)| / |w(0)|``.
        learning_active_fraction: fraction of the steady-window cycles with ``p != 0``
            (a weight update happens only then); None for the LQR.
        rms_theta_true_rad: RMS of each *true* link angle (``/sim/truth``) from
            ``settle_s`` on, rad; None without ground truth. The measured angles above
            carry the encoders' zero errors and quantisation.
        chatter_mps2: RMS of the change of the command between cycles, ``Δu``, over the
            steady window, m/s^2 (the encoder's quantisation shows here).
        eta_stats: Theorem 1 and the learning rate over the run (PIDNNC only).
    """

    duration_s: float
    completed: bool
    steady_offset_m: float
    steady_std_m: float
    max_abs_x_m: float
    max_dev_after_pulse_m: float | None
    recovery_time_s: float | None
    recovered: bool | None
    rms_theta_rad: tuple[float, ...]
    max_abs_theta_rad: tuple[float, ...]
    safety_events: tuple[str, ...]
    initial_weights: tuple[tuple[float, ...], ...] | None = None
    final_weights: tuple[tuple[float, ...], ...] | None = None
    max_rel_weight_change: float | None = None
    learning_active_fraction: float | None = None
    rms_theta_true_rad: tuple[float, ...] | None = None
    chatter_mps2: float | None = None
    eta_stats: EtaStats | None = None

    @property
    def safety_event(self) -> bool:
        """Whether any safety event occurred."""
        return bool(self.safety_events)


def _arrays(t_s: Sequence[float] | npt.ArrayLike, x: Sequence[float] | npt.ArrayLike) -> Any:
    t = np.asarray(t_s, dtype=np.float64).ravel()
    v = np.asarray(x, dtype=np.float64).ravel()
    if t.shape != v.shape:
        raise ValueError(f"t and x differ in length: {t.size} != {v.size}")
    return t, v


def steady_state_offset(
    t_s: Sequence[float] | npt.ArrayLike, x_m: Sequence[float] | npt.ArrayLike, window_s: float
) -> float:
    """Mean of ``x_m`` over the samples with ``t >= t_last - window_s`` (m).

    Returns NaN for empty input.

    Raises:
        ValueError: ``t_s`` and ``x_m`` differ in length, or ``window_s < 0``.
    """
    if window_s < 0:
        raise ValueError(f"window_s must be >= 0, got {window_s}")
    t, x = _arrays(t_s, x_m)
    if t.size == 0:
        return math.nan
    sel = t >= t[-1] - window_s - 1e-12
    return float(np.mean(x[sel]))


def recovery_time(
    t_s: Sequence[float] | npt.ArrayLike,
    x_m: Sequence[float] | npt.ArrayLike,
    t_event_s: float,
    x_ref_m: float,
    band_m: float = RECOVERY_BAND_M,
) -> float | None:
    """Seconds from ``t_event_s`` until ``x`` is within ``band_m`` of ``x_ref_m`` and stays.

    The recovery instant is the first sample at or after ``t_event_s`` from which every
    later sample satisfies ``|x - x_ref| <= band_m``; if x never leaves the band after
    the event the recovery time is 0.

    Returns:
        The time in s, or None when the last sample is outside the band (not recovered)
        or there is no sample at or after ``t_event_s``.

    Raises:
        ValueError: lengths differ or ``band_m <= 0``.
    """
    if band_m <= 0:
        raise ValueError(f"band_m must be > 0, got {band_m}")
    t, x = _arrays(t_s, x_m)
    after = np.nonzero(t >= t_event_s - 1e-12)[0]
    if after.size == 0:
        return None
    dev = np.abs(x[after] - x_ref_m)
    outside = np.nonzero(dev > band_m)[0]
    if outside.size == 0:
        return 0.0
    last_out = int(outside[-1])
    if last_out == after.size - 1:
        return None
    return float(t[after[last_out + 1]] - t_event_s)


def rms(values: Sequence[float] | npt.ArrayLike) -> float:
    """Root mean square (NaN for empty input)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    return math.nan if v.size == 0 else float(np.sqrt(np.mean(v * v)))


def _safety_events(runlog: RunLog) -> tuple[str, ...]:
    out = [
        f"{m.get('kind')}: {m.get('message', '')}"
        for m in runlog.topic("/events")
        if m.get("kind") not in _BENIGN_LOOP_EVENTS
    ]
    out += [
        f"card {m.get('kind')}: {m.get('message', '')}"
        for m in runlog.topic("/sim/events")
        if m.get("kind") not in _BENIGN_SIM_EVENTS
    ]
    return tuple(out)


def _weights(rows: Any) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in rows)


def _true_angle_rms(runlog: RunLog, settle_s: float) -> tuple[float, ...] | None:
    """RMS of each link angle of ``/sim/truth`` from ``settle_s`` on (None: no truth)."""
    truth = [m for m in runlog.topic("/sim/truth") if isinstance(m.get("theta_rad"), list)]
    if not truth:
        return None
    t = np.array([float(m["t"]) for m in truth])
    theta = np.array([[float(v) for v in m["theta_rad"]] for m in truth])
    later = t >= settle_s
    return tuple(rms(theta[later, j]) for j in range(theta.shape[1]))


def _chatter(runlog: RunLog, steady_window_s: float) -> float | None:
    """RMS of ``Δu`` between consecutive commands over the last ``steady_window_s``."""
    cmd = runlog.topic("/command")
    if len(cmd) < 3:
        return None
    t = np.array([float(m["t"]) for m in cmd])
    u = np.array([float(m["u"]) for m in cmd])
    sel = t >= t[-1] - steady_window_s - 1e-12
    return rms(np.diff(u[sel])) if sel.sum() > 1 else None


def metrics_from_log(
    runlog: RunLog,
    *,
    expected_duration_s: float,
    steady_window_s: float,
    settle_s: float,
    pulse: Pulse | None = None,
) -> RunMetrics:
    """Compute the :class:`RunMetrics` of one recorded run.

    Args:
        runlog: the run as read by :func:`hil.runlog.mcap_read.read_run`.
        expected_duration_s: the duration asked for, s (to tell a full run from a trip).
        steady_window_s: window of the steady-state offset, s.
        settle_s: the angle statistics start here, s.
        pulse: the disturbance of the run, if any.

    Raises:
        ConfigError: the log holds no feedback.
    """
    fb = runlog.topic("/feedback")
    if not fb:
        raise ConfigError(f"{runlog.path}: no /feedback messages")
    t = np.array([float(m["t"]) for m in fb])
    y = np.array([[float(v) for v in m["y"]] for m in fb])
    x = y[:, 0]
    events = _safety_events(runlog)
    period = float(t[1] - t[0]) if t.size > 1 else 0.0
    completed = not events and t[-1] >= expected_duration_s - 1.5 * period - 1e-9
    x_ss = steady_state_offset(t, x, steady_window_s)
    sel = t >= t[-1] - steady_window_s - 1e-12
    steady_std = float(np.std(x[sel]))
    later = t >= settle_s
    rms_th = tuple(rms(y[later, j]) for j in range(1, y.shape[1]))
    max_th = tuple(
        float(np.max(np.abs(y[later, j]))) if later.any() else math.nan
        for j in range(1, y.shape[1])
    )
    max_dev: float | None = None
    rec: float | None = None
    recovered: bool | None = None
    if pulse is not None:
        after = t >= pulse.t_start_s
        max_dev = float(np.max(np.abs(x[after] - x_ss))) if after.any() else math.nan
        rec = recovery_time(t, x, pulse.t_start_s, x_ss) if completed else None
        recovered = rec is not None
    ctl = runlog.topic("/controller")
    w0 = w_end = None
    rel: float | None = None
    active: float | None = None
    if ctl and "w" in ctl[0]:
        w0 = _weights(ctl[0]["w"])
        w_end = _weights(ctl[-1].get("w_next", ctl[-1]["w"]))
        changes = [
            abs(b - a) / abs(a)
            for r0, r1 in zip(w0, w_end, strict=True)
            for a, b in zip(r0, r1, strict=True)
            if a != 0.0
        ]
        rel = max(changes) if changes else 0.0
        t_ctl = np.array([float(m["t"]) for m in ctl])
        p = np.array([float(m.get("p", 0.0)) for m in ctl])
        csel = t_ctl >= t_ctl[-1] - steady_window_s - 1e-12
        active = float(np.mean(p[csel] != 0.0))
    return RunMetrics(
        rms_theta_true_rad=_true_angle_rms(runlog, settle_s),
        chatter_mps2=_chatter(runlog, steady_window_s),
        eta_stats=eta_statistics(ctl),
        duration_s=float(t[-1]),
        completed=bool(completed),
        steady_offset_m=x_ss,
        steady_std_m=steady_std,
        max_abs_x_m=float(np.max(np.abs(x))),
        max_dev_after_pulse_m=max_dev,
        recovery_time_s=rec,
        recovered=recovered,
        rms_theta_rad=rms_th,
        max_abs_theta_rad=max_th,
        safety_events=events,
        initial_weights=w0,
        final_weights=w_end,
        max_rel_weight_change=rel,
        learning_active_fraction=active,
    )
