"""The output-error fit of ``hil identify`` (``scipy.optimize.least_squares``).

The model (:class:`hil.identify.model.ModelSpace`) is simulated over each experiment from
its first sample, driven by the setpoints the card held, and its encoder positions are
compared with the measured ones sample by sample. The residuals of a channel are divided
by its noise level (the RMS of a first fit's residuals). The covariance of the estimates
is the HAC (Newey-West) sandwich of the Jacobian and the residuals at the optimum
(:mod:`hil.identify.covariance`): it holds when the residuals are correlated from sample
to sample, and is ``s^2 (J^T J)^-1`` when they are not. The intervals are ±1.96 standard
deviations (95 %), relative for the parameters fitted as logarithms. The last part of
each record (``holdout``) is not fitted: the model's simulation over it, from the fitted
parameters, gives the fit quality on held-out data (NRMSE fit % and VAF).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from hil.errors import HilError
from hil.identify.covariance import Block, Covariance, hac_covariance
from hil.identify.model import ModelSpace, Param
from hil.identify.records import Record

__all__ = ["Estimate", "FitFailed", "FitResult", "Segment", "fit", "quality"]

log = logging.getLogger(__name__)

Z95 = 1.959963984540054


class FitFailed(HilError):
    """The fit did not converge or the data do not determine the model (exit code 1)."""


@dataclass(frozen=True)
class Segment:
    """One record in the fit.

    Attributes:
        record: the samples.
        channels: the columns of ``record.y`` that are fitted (0 = x, 1.. = links).
        holdout: the fraction at the end that is held out.
        decimate: every ``decimate``-th sample enters the fit.
    """

    record: Record
    channels: tuple[int, ...]
    holdout: float = 0.25
    decimate: int = 2

    @property
    def name(self) -> str:
        """The record's name."""
        return self.record.name

    @property
    def fit_stop(self) -> int:
        """Samples ``[0, fit_stop)`` are fitted."""
        return max(2, round(self.record.n * (1.0 - self.holdout)))


@dataclass(frozen=True)
class Estimate:
    """One fitted value with its 95 % confidence interval (SI); ``low`` and ``high`` NaN
    for a value the data do not fix on its own (it carries an identified combination
    with the values kept at the preset): no interval is claimed for it."""

    name: str
    value: float
    low: float
    high: float
    unit: str = ""
    note: str = ""

    @classmethod
    def point(cls, name: str, value: float, unit: str = "", note: str = "") -> Estimate:
        """A value without an interval (``note``: why, if not that it carries one)."""
        return cls(name, value, math.nan, math.nan, unit, note)

    @property
    def has_interval(self) -> bool:
        """An interval is claimed."""
        return math.isfinite(self.low) and math.isfinite(self.high)

    @property
    def rel_halfwidth(self) -> float:
        """Half the interval over the value."""
        return 0.5 * (self.high - self.low) / abs(self.value) if self.value else math.inf

    def covers(self, true: float) -> bool:
        """``true`` lies in the interval (False without one)."""
        return self.low <= true <= self.high


@dataclass
class FitResult:
    """What :func:`fit` found.

    Attributes:
        params: every free parameter's estimate, by name.
        values: every parameter's value (free and fixed), by name.
        x: the fit's coordinates of the free parameters.
        cov: their covariance (fit coordinates, the HAC sandwich).
        free: the free parameters.
        noise: each segment's channel noise levels used as weights.
        sims: each segment's simulated positions over the whole record.
        nfev: model simulations of the Jacobian-free evaluations.
        rms: each segment's weighted residual RMS on the fitted part.
        covariance: the sandwich and its independent-residual counterpart.
    """

    params: dict[str, Estimate]
    values: dict[str, float]
    x: np.ndarray
    cov: np.ndarray
    free: list[Param]
    noise: dict[str, np.ndarray]
    sims: dict[str, np.ndarray] = field(default_factory=dict)
    nfev: int = 0
    rms: dict[str, float] = field(default_factory=dict)
    covariance: Covariance | None = None

    def derived(
        self, fn: Callable[[Mapping[str, float]], float], name: str, unit: str = ""
    ) -> Estimate:
        """A function of the parameters with its interval (the delta method)."""
        base = fn(self.values)
        grad = np.zeros(len(self.x))
        for i, p in enumerate(self.free):
            h = 1e-6 * max(1.0, abs(self.x[i]))
            vals = dict(self.values)
            vals[p.name] = p.from_x(self.x[i] + h)
            grad[i] = (fn(vals) - base) / h
        sd = math.sqrt(max(float(grad @ self.cov @ grad), 0.0))
        return Estimate(name, base, base - Z95 * sd, base + Z95 * sd, unit)


def initial_state(rec: Record, values: Mapping[str, float], prefix: str) -> list[float]:
    """A segment's initial state (paper ordering) from its nuisance parameters (the cart's
    position: the first sample's when it is not one)."""
    x0 = float(values.get(f"{prefix}.x_0", rec.y[0, 0]))
    state = [x0, float(values.get(f"{prefix}.xdot_0", 0.0))]
    for j in range(rec.n_links):
        state += [values[f"{prefix}.theta{j + 1}_0"], values[f"{prefix}.thetadot{j + 1}_0"]]
    return state


def simulate_segment(
    space: ModelSpace, seg: Segment, values: Mapping[str, float], stop: int | None = None
) -> np.ndarray:
    """The model's positions over the record (its first ``stop`` samples), with the angle
    offsets added."""
    rec = seg.record
    u, drive = rec.u[:stop], rec.drive[:stop]
    sim = space.simulate(values, initial_state(rec, values, rec.name), u, drive)
    for j in range(rec.n_links):
        sim[:, 1 + j] += values.get(f"theta{j + 1}_offset", 0.0)
    return sim


def _indices(seg: Segment, stop: int | None = None) -> np.ndarray:
    stop = seg.fit_stop if stop is None else stop
    idx = np.arange(0, stop, seg.decimate)
    ok = np.all(np.isfinite(seg.record.y[idx][:, list(seg.channels)]), axis=1)
    return idx[ok]


def fit(
    space: ModelSpace,
    segments: Sequence[Segment],
    free: Sequence[Param],
    fixed: Mapping[str, float],
    *,
    noise: Mapping[str, np.ndarray] | None = None,
    horizon: float = 1.0,
    max_nfev: int = 60,
    tol: float = 1e-7,
    project: Sequence[int] = (),
) -> FitResult:
    """Fit ``free`` (the rest at ``fixed``) to ``segments`` (module docstring).

    Args:
        noise: each segment's channel noise levels (the weights); None: the channels'
            spread, for a first fit.
        horizon: the share of each segment's fitted part that is used (a first pass on
            the start of a long oscillation keeps the fit out of a wrong period's valley).
        max_nfev: the most residual evaluations.
        tol: ``ftol`` and ``xtol`` of ``least_squares`` (a rough first pass: larger).
        project: the angle channels (1 = theta1, ...) whose encoder offset is not a
            parameter of the search but solved for at each step (the mean residual: a
            constant offset enters linearly; variable projection), and returned as
            ``thetaJ_offset`` on top of the value in ``fixed``.

    Raises:
        FitFailed: the model cannot be simulated at the start, or the Jacobian is singular.
    """
    from scipy.optimize import least_squares

    free = list(free)
    names = [p.name for p in free]
    x0 = np.array([p.to_x(p.value) for p in free])
    lo = np.array([p.x_bounds[0] for p in free])
    hi = np.array([p.x_bounds[1] for p in free])
    room = np.where(np.isfinite(hi - lo), 1e-9 * (hi - lo), 0.0)
    x0 = np.clip(x0, lo + room, hi - room)
    idx = {s.name: _indices(s, max(2, round(s.fit_stop * horizon))) for s in segments}
    weights: dict[str, np.ndarray] = {}
    for s in segments:
        if noise is not None:
            weights[s.name] = 1.0 / np.asarray(noise[s.name])
        else:
            ys = s.record.y[idx[s.name]][:, list(s.channels)]
            weights[s.name] = 1.0 / np.maximum(np.std(ys, axis=0), 1e-6)
    count = [0]

    def values_of(x: np.ndarray) -> dict[str, float]:
        vals = dict(fixed)
        vals.update({n: p.from_x(float(v)) for n, p, v in zip(names, free, x, strict=True)})
        return vals

    # the projected offsets of the last evaluation: per channel, per segment
    shift: dict[int, list[float]] = {c: [] for c in project}

    def residuals(x: np.ndarray) -> np.ndarray:
        count[0] += 1
        vals = values_of(x)
        out = []
        for c in project:
            shift[c] = []
        for s in segments:
            i = idx[s.name]
            ch = list(s.channels)
            try:
                sim = simulate_segment(space, s, vals, int(i[-1]) + 1 if len(i) else 2)
            except (ValueError, ZeroDivisionError, OverflowError):
                out.append(np.full(len(i) * len(ch), 1e3))
                continue
            d = s.record.y[i][:, ch] - sim[i][:, ch]
            for c in project:
                if c in ch:
                    k = ch.index(c)
                    mean = float(np.mean(d[:, k]))
                    d[:, k] -= mean
                    shift[c].append(mean)
            r = d * weights[s.name]
            out.append(np.nan_to_num(r, nan=1e3, posinf=1e3, neginf=-1e3).ravel())
        return np.concatenate(out)

    if not np.all(np.isfinite(x0)):
        bad = [n for n, v in zip(names, x0, strict=True) if not math.isfinite(v)]
        raise FitFailed(f"no starting value for {', '.join(bad)} (too few complete samples?)")
    try:
        residuals(x0)
    except Exception as err:  # any failure of the model at the start
        raise FitFailed(f"the model cannot be simulated from its starting values: {err}") from err
    try:
        sol = least_squares(
            residuals,
            x0,
            bounds=(lo, hi),
            method="trf",
            x_scale="jac",
            max_nfev=max_nfev,
            ftol=tol,
            xtol=tol,
        )
    except (ValueError, np.linalg.LinAlgError) as err:
        raise FitFailed(f"the fit failed: {err}") from err
    blocks, row = [], 0
    for s in segments:
        blk = Block(row, len(idx[s.name]), len(s.channels))
        blocks.append(blk)
        row = blk.stop
    try:
        covariance = hac_covariance(np.asarray(sol.jac), sol.fun, blocks)
    except np.linalg.LinAlgError as err:
        raise FitFailed("the data do not determine the model (singular Jacobian)") from err
    cov = covariance.cov
    residuals(sol.x)  # the projected offsets at the optimum
    vals = values_of(sol.x)
    for c, means in shift.items():
        if means:  # one encoder: the segments' mean
            key = f"theta{c}_offset"
            vals[key] = vals.get(key, 0.0) + float(np.mean(means))
    params = {}
    for i, prm in enumerate(free):
        sd = math.sqrt(max(cov[i, i], 0.0))
        lo_v = prm.from_x(sol.x[i] - Z95 * sd)
        hi_v = prm.from_x(sol.x[i] + Z95 * sd)
        params[prm.name] = Estimate(prm.name, vals[prm.name], lo_v, hi_v, prm.unit)
    result = FitResult(
        params, vals, sol.x, cov, free, dict(weights), nfev=count[0], covariance=covariance
    )
    for s in segments:
        sim = simulate_segment(space, s, vals)
        result.sims[s.name] = sim
        ii = idx[s.name]
        r = (s.record.y[ii][:, list(s.channels)] - sim[ii][:, list(s.channels)]) * weights[s.name]
        result.rms[s.name] = float(np.sqrt(np.mean(r * r)))
    result.noise = {k: 1.0 / w for k, w in weights.items()}
    log.info(
        "fit: %d simulations (%d Jacobians), cost %.4g, %s; HAC lags %s, sd / white sd %s",
        count[0],
        sol.njev or 0,
        sol.cost,
        sol.message,
        covariance.lags,
        np.round(covariance.inflation, 2),
    )
    return result


def residual_noise(seg: Segment, sim: np.ndarray, horizon: float = 1.0) -> np.ndarray:
    """Each fitted channel's residual RMS on the first ``horizon`` of the fitted part (the
    next pass's weights)."""
    i = _indices(seg, max(2, round(seg.fit_stop * horizon)))
    r = seg.record.y[i][:, list(seg.channels)] - sim[i][:, list(seg.channels)]
    return np.maximum(np.sqrt(np.mean(r * r, axis=0)), 1e-7)


def quality(seg: Segment, sim: np.ndarray) -> dict[int, tuple[float, float]]:
    """Per fitted channel on the held-out part: ``(NRMSE fit %, VAF %)``.

    NRMSE fit = ``100 (1 - ||y - y_model|| / ||y - mean(y)||)``; VAF =
    ``100 (1 - var(y - y_model) / var(y))``.
    """
    y = seg.record.y[seg.fit_stop :]
    s = sim[seg.fit_stop :]
    out = {}
    for c in seg.channels:
        ok = np.isfinite(y[:, c])
        if ok.sum() < 3:
            continue
        yc, sc = y[ok, c], s[ok, c]
        den = float(np.linalg.norm(yc - yc.mean()))
        fit_pct = 100.0 * (1.0 - float(np.linalg.norm(yc - sc)) / den) if den > 0 else math.nan
        var = float(np.var(yc))
        vaf = 100.0 * (1.0 - float(np.var(yc - sc)) / var) if var > 0 else math.nan
        out[c] = (fit_pct, vaf)
    return out
