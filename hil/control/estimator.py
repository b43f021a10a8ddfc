"""State estimate from measured outputs: the velocities the controllers feed on.

Three estimators, chosen by the rig file's ``[estimator]`` table (:class:`EstimatorConfig`,
:func:`estimator_for_rig`), all with the :class:`StateEstimator` interface:

* ``backward_difference`` (default, the paper's): ``v = (y(k) - y(k-1)) / dt``.
* ``filtered_derivative``: that difference through a first-order low-pass of cutoff
  ``cutoff_hz``, its pole discretised exactly over each interval:
  ``v(k) = a v(k-1) + (1 - a) (y(k) - y(k-1)) / dt``, ``a = exp(-2 pi f_c dt)``.
* ``observer``: a steady-state Kalman filter of the design model
  (:class:`hil.control.observer.KalmanObserver`).

The time between two samples, ``dt``, is the card's (:func:`sample_periods`): the card
latches its encoders when a Sync reaches it and stamps the set with its own clock, so a
Sync the host sent late (a host stall), or a cycle whose feedback was missed, shows in
the card's time and not in the host's cycle count.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Final, Literal, Protocol, cast, runtime_checkable

from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.control.controllers.base import FloatArray
    from hil.rig.config import RigConfig

__all__ = [
    "DEFAULT_ACCEL_NOISE",
    "DEFAULT_INPUT_NOISE",
    "ESTIMATOR_KINDS",
    "MIN_SAMPLE_PERIODS",
    "ON_GRID_TOLERANCE_S",
    "BackwardDifference",
    "EstimatorConfig",
    "EstimatorKind",
    "FilteredDerivative",
    "HistoryInit",
    "StateEstimator",
    "estimator_for_rig",
    "estimator_from_description",
    "make_estimator",
    "sample_periods",
]

HistoryInit = Literal["first-sample", "zero"]
EstimatorKind = Literal["backward_difference", "filtered_derivative", "observer"]
ESTIMATOR_KINDS: Final = ("backward_difference", "filtered_derivative", "observer")

#: Two card times this close (s) to a whole number of periods apart are that whole
#: number: the card clock counts µs, and its float seconds carry rounding noise.
ON_GRID_TOLERANCE_S: Final = 1e-6
#: The shortest interval (periods) a backward difference divides by. A Sync sent late
#: and the next one on time put two latches close together; dividing the encoder's
#: quantisation step by that sliver would turn it into a velocity spike.
MIN_SAMPLE_PERIODS: Final = 0.5

_np: Any = None
_F64_DTYPE: Any = None


def _numpy() -> Any:
    """numpy, imported on first use: the loop's plain-float path (``update_floats``)
    needs none, and a run whose controller takes floats imports none (issue #24)."""
    global _np, _F64_DTYPE
    if _np is None:
        import numpy

        _F64_DTYPE = numpy.dtype(numpy.float64)
        _np = numpy
    return _np


def outputs_and_estimate(
    estimator: StateEstimator, floats: bool
) -> tuple[Callable[[Sequence[float]], Any], Callable[[Any, float], Any]]:
    """The loop's two per-cycle calls: the outputs ``y`` as the controller takes them,
    and the estimator's update. ``floats`` (a controller that ``takes_floats``) and an
    estimator with ``update_floats``: ``list`` (the card's ``Feedback.y`` are Python
    floats already: the one copy of a cycle, the controller's own) and that update, which
    the loop hands the card's tuple itself (immutable: the estimator keeps it as its
    history without a copy; the same values as the arrays' :meth:`update`); else a
    float64 array and :meth:`update` (given that array)."""
    update_floats = getattr(estimator, "update_floats", None)
    # (a subclass that overrides update() alone must have its update called)
    if floats and update_floats is not None and _same_class(estimator, "update", "update_floats"):
        return list, update_floats
    np = _np or _numpy()
    as_array, f64 = np.asarray, np.float64
    return (lambda y: as_array(y, f64)), estimator.update


def _same_class(obj: object, name: str, other: str) -> bool:
    """Whether the class that defines ``obj``'s method ``name`` defines ``other`` too."""
    for cls in type(obj).__mro__:
        if name in vars(cls) or other in vars(cls):
            return name in vars(cls) and other in vars(cls)
    return False


def sample_periods(
    card_time_s: float, prev_card_time_s: float | None, period_s: float, cycles: int = 1
) -> float:
    """Periods between two feedback samples, by the card's clock.

    Args:
        card_time_s: the card time of this sample (``Feedback.card_time_s``), s.
        prev_card_time_s: the card time of the previous valid sample, s, or None.
        period_s: the control period, s.
        cycles: host cycles since the previous valid sample (1 + missed ones), used
            when the card's clock gives no interval (first sample, or a clock that did
            not advance, as after a reboot: the safety check trips on that anyway).

    Returns:
        An ``int`` when the interval is a whole number of periods (within
        :data:`ON_GRID_TOLERANCE_S`), else the interval in periods, at least
        :data:`MIN_SAMPLE_PERIODS`. The same inputs (the logged ``card_time_s`` of
        ``/feedback``) give the same result, so an offline replay can reproduce it.
    """
    if prev_card_time_s is None:
        return cycles
    dt_s = card_time_s - prev_card_time_s
    if not dt_s > 0.0:
        return cycles
    periods = dt_s / period_s
    whole = round(periods)
    if whole >= 1 and abs(periods - whole) * period_s <= ON_GRID_TOLERANCE_S:
        return whole
    return max(periods, MIN_SAMPLE_PERIODS)


@runtime_checkable
class StateEstimator(Protocol):
    """What the loop and the replay call, once per valid sample and once per command."""

    @property
    def kind(self) -> str:
        """The ``[estimator] kind`` this estimator implements."""
        ...

    @property
    def history_init(self) -> str:
        """What the estimate assumes before the first sample (``first-sample``, ``zero``)."""
        ...

    def reset(self) -> None:
        """Forget the history."""
        ...

    def update(self, y: FloatArray, periods: float = 1) -> FloatArray:
        """The state estimate ``[x, xdot, theta, thetadot, ...]`` (SI) for sample ``y``,
        ``periods`` (:func:`sample_periods`) after the previous valid one."""
        ...

    def command_applied(self, u_mps2: float) -> None:
        """The command (after the loop's limits) the card applies from this sample on.
        An estimator whose ``uses_command`` attribute is False (one that needs no model)
        may not be called (the attribute is optional: without it, it is called)."""
        ...

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable configuration, for the run's metadata ``estimator``."""
        ...


class BackwardDifference:
    """``x_hat = [y0, (y0 - y0_prev)/dt, y1, (y1 - y1_prev)/dt, ...]``, ``dt = periods * T``.

    Args:
        period_s: sampling period T in seconds.
        n_outputs: number of measured outputs s.
        history_init: what ``y(-1)`` is. ``"first-sample"`` (default) takes
            ``y(-1) = y(0)`` so the first velocity is 0, the bumpless choice for a
            rig. ``"zero"`` takes ``y(-1) = 0``, matching the paper's initial
            conditions ``e_j(-1) = 0`` (section V-A step 3).

    Raises:
        ValueError: ``period_s`` not positive.
    """

    def __init__(
        self, period_s: float, n_outputs: int, history_init: HistoryInit = "first-sample"
    ) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        self.period_s = period_s
        self.n_outputs = n_outputs
        self.history_init: HistoryInit = history_init
        self._prev: Sequence[float] | None = None

    kind = "backward_difference"
    #: :meth:`command_applied` does nothing: the loop need not call it.
    uses_command = False

    def reset(self) -> None:
        """Forget the history."""
        self._prev = None

    def command_applied(self, u_mps2: float) -> None:
        """Not used: a difference needs no model."""

    def describe(self) -> dict[str, Any]:
        """``{"kind": "backward_difference", "history_init": ...}``."""
        return {"kind": self.kind, "history_init": self.history_init}

    def update(self, y: FloatArray, periods: float = 1) -> FloatArray:
        """Return the state estimate for this sample and remember ``y``.

        Args:
            y: the measured outputs (SI), one dimension.
            periods: periods since the previous sample (:func:`sample_periods`: more
                than 1 after missed samples or a host stall, a fraction when two
                latches came closer): the difference is divided by the time that
                really passed. Not positive counts as 1.
        """
        np = _np or _numpy()
        return np.array(self._difference(y, periods), dtype=np.float64)

    def update_floats(self, ys: Sequence[float], periods: float = 1) -> list[float]:
        """:meth:`update` for Python floats, returning a list of them: the same values
        (the loop's path for a controller that takes floats, without numpy).

        ``ys`` is remembered as the previous sample: a tuple as it is (immutable: the
        loop hands over the card's ``Feedback.y``), anything else copied first (a list
        its caller may change, or hand to a controller that does)."""
        if ys.__class__ is not tuple:
            ys = list(ys)
        # The difference itself here, not in a function of its own: the loop calls this
        # once a cycle (_difference, for arrays, comes here too).
        prev = self._prev
        if prev is None:
            prev = ys if self.history_init == "first-sample" else [0.0] * len(ys)
        elif len(prev) != len(ys):
            raise ValueError(f"y has {len(ys)} entries, the previous sample {len(prev)}")
        dt = self.period_s * (periods if periods > 0 else 1)
        self._prev = ys
        n = len(ys)
        if dt == 0.0:  # an interval so short it underflows: numpy's inf/nan, not an error
            x_hat = [0.0] * (2 * n)
            x_hat[0::2] = ys
            np = _np or _numpy()
            x_hat[1::2] = ((np.asarray(ys) - np.asarray(prev)) / dt).tolist()
            return x_hat
        # The rigs' s = 2 and 3 written out (a loop's bookkeeping costs more than the
        # arithmetic); the same subtraction and division for each output.
        if n == 2:
            y0, y1 = ys
            return [y0, (y0 - prev[0]) / dt, y1, (y1 - prev[1]) / dt]
        if n == 3:
            y0, y1, y2 = ys
            return [y0, (y0 - prev[0]) / dt, y1, (y1 - prev[1]) / dt, y2, (y2 - prev[2]) / dt]
        x_hat = []
        for yj, pj in zip(ys, prev, strict=True):
            x_hat.append(yj)
            x_hat.append((yj - pj) / dt)
        return x_hat

    def _difference(self, y: FloatArray, periods: float) -> list[float]:
        """``[y0, v0, y1, v1, ...]``: this sample's positions and backward-difference
        velocities, as Python floats (with s <= 3 outputs, numpy's per-call overhead would
        be most of the cost; each element's subtraction and division are the same IEEE
        operations)."""
        # An f64 array (what the loop hands over) straight to floats; anything else as
        # np.asarray makes it one (the identity test: a byte-swapped one goes that way).
        np = _np or _numpy()
        if type(y) is np.ndarray and y.dtype is _F64_DTYPE:
            ys: list[float] = y.tolist()
        else:
            ys = np.asarray(y, dtype=np.float64).tolist()
        return BackwardDifference.update_floats(self, ys, periods)


class FilteredDerivative:
    """The backward difference through a first-order low-pass (module docstring).

    ``v(k) = a v(k-1) + (1 - a) (y(k) - y(k-1)) / dt``, ``a = exp(-2 pi f_c dt)``,
    ``dt = periods * T``: the exact discretisation of ``1 / (1 + s / (2 pi f_c))`` with
    the difference quotient held over the interval. A constant velocity V is returned
    as V once the filter has settled (time constant ``1 / (2 pi f_c)``); a position
    step D gives ``(1 - a) D / T`` at once, decaying by ``a`` a period.

    Args:
        period_s: sampling period T, s.
        n_outputs: number of measured outputs s.
        cutoff_hz: the low-pass cutoff f_c, Hz (> 0).
        history_init: ``"first-sample"`` (``y(-1) = y(0)``, v(-1) = 0) or ``"zero"``
            (``y(-1) = 0``, v(-1) = 0).

    Raises:
        ValueError: ``period_s`` or ``cutoff_hz`` not positive.
    """

    kind = "filtered_derivative"
    #: :meth:`command_applied` does nothing: the loop need not call it.
    uses_command = False

    def __init__(
        self,
        period_s: float,
        n_outputs: int,
        cutoff_hz: float,
        history_init: HistoryInit = "first-sample",
    ) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
            raise ValueError(f"cutoff_hz must be finite and > 0, got {cutoff_hz}")
        self._diff = BackwardDifference(period_s, n_outputs, history_init)
        self.period_s = period_s
        self.n_outputs = n_outputs
        self.cutoff_hz = float(cutoff_hz)
        self.history_init: HistoryInit = history_init
        self._omega = 2.0 * math.pi * self.cutoff_hz
        self._a1 = math.exp(-self._omega * period_s)
        self._v: list[float] | None = None

    def reset(self) -> None:
        """Forget the history."""
        self._diff.reset()
        self._v = None

    def command_applied(self, u_mps2: float) -> None:
        """Not used: a filter needs no model."""

    def update(self, y: FloatArray, periods: float = 1) -> FloatArray:
        """The estimate for this sample (see the class docstring)."""
        np = _np or _numpy()
        return np.array(self._filter(self._diff._difference(y, periods), periods), np.float64)

    def update_floats(self, ys: Sequence[float], periods: float = 1) -> list[float]:
        """:meth:`update` for Python floats, returning a list (the same values); ``ys``
        is kept as :meth:`BackwardDifference.update_floats` keeps it."""
        return self._filter(self._diff.update_floats(ys, periods), periods)

    def _filter(self, x_hat: list[float], periods: float) -> list[float]:
        raw = x_hat[1::2]
        p = periods if periods > 0 else 1
        a = self._a1 if p == 1 else math.exp(-self._omega * self.period_s * p)
        one_minus_a = 1.0 - a
        v_prev = self._v
        if v_prev is None:
            v = [one_minus_a * r for r in raw]
        else:
            v = [a * v_prev[j] + one_minus_a * raw[j] for j in range(len(raw))]
        self._v = v
        x_hat[1::2] = v
        return x_hat

    def describe(self) -> dict[str, Any]:
        """Kind, cutoff and history (JSON-serialisable)."""
        return {"kind": self.kind, "history_init": self.history_init, "cutoff_hz": self.cutoff_hz}


#: The observer's default process noise (``accel_noise``), per degree of freedom:
#: cart m/s^2, then each angle rad/s^2. See docs/pidnnc.md ("Velocity estimates").
DEFAULT_ACCEL_NOISE: Final = {"cart": 0.1, "angle": 1.0}
#: The observer's default noise on the cart's acceleration against the command, m/s^2.
DEFAULT_INPUT_NOISE: Final = 1.0


def _positive_floats(name: str, value: Any, n: int) -> tuple[float, ...]:
    items = list(value) if isinstance(value, list | tuple) else [value]
    if len(items) == 1:
        items *= n
    if len(items) != n:
        raise ConfigError(f"[estimator] {name} must have {n} entries, got {len(items)}")
    out: list[float] = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ConfigError(f"[estimator] {name} must be finite numbers > 0, got {v!r}")
        out.append(float(v))
    return tuple(out)


@dataclass(frozen=True)
class EstimatorConfig:
    """The ``[estimator]`` table: which velocity estimate the controllers get.

    Attributes:
        kind: ``backward_difference`` (default; the paper's), ``filtered_derivative``
            or ``observer``.
        history_init: ``first-sample`` (default, bumpless) or ``zero`` (``y(-1) = 0``).
        cutoff_hz: the filtered derivative's cutoff, Hz (required for that kind, else
            not allowed).
        accel_noise: the observer's process noise per degree of freedom (one number, or
            one entry, for all, or s numbers: m/s^2 for the cart, rad/s^2 for the angles); None:
            :data:`DEFAULT_ACCEL_NOISE`. Observer only.
        measurement_noise: the observer's measurement noise per output, SI; None: the
            encoder's quantisation ``1 / (counts_per_unit sqrt(12))``. Observer only.
        input_noise: the observer's noise on the cart's acceleration against the command,
            m/s^2, entering through the model's B (>= 0); None:
            :data:`DEFAULT_INPUT_NOISE`. Observer only.

    Raises:
        ConfigError: an unknown kind or history, a key the kind does not use, or an
            invalid value.
    """

    kind: EstimatorKind = "backward_difference"
    history_init: HistoryInit = "first-sample"
    cutoff_hz: float | None = None
    accel_noise: tuple[float, ...] | float | None = None
    measurement_noise: tuple[float, ...] | float | None = None
    input_noise: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ESTIMATOR_KINDS:
            raise ConfigError(
                f"[estimator] kind must be one of {', '.join(ESTIMATOR_KINDS)}, got {self.kind!r}"
            )
        if self.history_init not in ("first-sample", "zero"):
            raise ConfigError(
                f"[estimator] history_init must be 'first-sample' or 'zero', "
                f"got {self.history_init!r}"
            )
        if self.kind == "filtered_derivative":
            if self.cutoff_hz is None:
                raise ConfigError("[estimator] kind 'filtered_derivative' needs cutoff_hz")
            _positive_floats("cutoff_hz", self.cutoff_hz, 1)
            object.__setattr__(self, "cutoff_hz", float(self.cutoff_hz))
        elif self.cutoff_hz is not None:
            raise ConfigError(f"[estimator] cutoff_hz does not apply to kind {self.kind!r}")
        if self.kind != "observer":
            for key in ("accel_noise", "measurement_noise", "input_noise"):
                if getattr(self, key) is not None:
                    raise ConfigError(f"[estimator] {key} does not apply to kind {self.kind!r}")

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> EstimatorConfig:
        """From a ``[estimator]`` table or a :meth:`StateEstimator.describe` record (whose
        results, such as an observer's gain, are ignored: they are rebuilt).

        Raises:
            ConfigError: see the class docstring, or an unknown key.
        """
        known = {f.name for f in fields(cls)}
        results = {"gain", "eigenvalues_re", "eigenvalues_im", "poles_hz"}
        unknown = sorted(set(table) - known - results)
        if unknown:
            raise ConfigError(f"[estimator]: unknown key(s) {', '.join(unknown)}")
        kw: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in table.items() if k in known
        }
        return cls(**kw)


def make_estimator(
    config: EstimatorConfig,
    period_s: float,
    n_outputs: int,
    *,
    design: tuple[Any, Any] | None = None,
    resolution: Sequence[float] | None = None,
) -> StateEstimator:
    """Build the estimator ``config`` names.

    Args:
        config: the ``[estimator]`` choice.
        period_s: sampling period T, s.
        n_outputs: number of measured outputs s.
        design: the continuous design model ``(A, B)`` (observer only).
        resolution: each output's quantisation step, SI (``1 / counts_per_unit``), for
            the observer's default measurement noise.

    Raises:
        ConfigError: the observer without a design model, or an invalid design.
    """
    if config.kind == "backward_difference":
        return BackwardDifference(period_s, n_outputs, config.history_init)
    if config.kind == "filtered_derivative":
        return FilteredDerivative(
            period_s, n_outputs, cast(float, config.cutoff_hz), config.history_init
        )
    if design is None:
        raise ConfigError("[estimator] kind 'observer' needs the rig's design model")
    from hil.control.observer import KalmanObserver  # python-control only when used

    if config.accel_noise is None:
        accel = (DEFAULT_ACCEL_NOISE["cart"],) + (DEFAULT_ACCEL_NOISE["angle"],) * (n_outputs - 1)
    else:
        accel = _positive_floats("accel_noise", config.accel_noise, n_outputs)
    if config.measurement_noise is not None:
        noise = _positive_floats("measurement_noise", config.measurement_noise, n_outputs)
    elif resolution is not None:
        noise = tuple(float(q) / math.sqrt(12.0) for q in resolution)
    else:
        raise ConfigError("[estimator] the observer needs measurement_noise or the encoders")
    if config.input_noise is None:
        u_noise = DEFAULT_INPUT_NOISE
    else:
        u_noise = float(config.input_noise)
        if isinstance(config.input_noise, bool) or not (math.isfinite(u_noise) and u_noise >= 0):
            raise ConfigError(
                f"[estimator] input_noise must be a finite number >= 0, got {u_noise}"
            )
    return KalmanObserver(
        design[0], design[1], period_s, accel, noise, config.history_init, u_noise
    )


def estimator_for_rig(rig: RigConfig, table: Mapping[str, Any] | None = None) -> StateEstimator:
    """The estimator of ``rig``'s ``[estimator]`` table (or of ``table``, e.g. a logged
    :meth:`StateEstimator.describe` record); an absent table is the backward difference.

    Raises:
        ConfigError: an invalid table or design model.
    """
    config = EstimatorConfig.from_table(rig.table("estimator") if table is None else table)
    design = None
    if config.kind == "observer":
        from hil.control.design import design_matrices

        design = design_matrices(rig)
    resolution = [1.0 / e.counts_per_unit for e in rig.encoders[: rig.n_outputs]]
    return make_estimator(config, rig.period_s, rig.n_outputs, design=design, resolution=resolution)


def estimator_from_description(desc: Mapping[str, Any], rig: RigConfig) -> StateEstimator:
    """Rebuild a run's estimator from its metadata record (:meth:`StateEstimator.describe`)
    and the run's rig (the observer is designed again on the rig's design model).

    Raises:
        ConfigError: an unknown kind or key, or an invalid value.
    """
    return estimator_for_rig(rig, desc)
