"""The controller interface shared by the loop, replay and the tests.

Controllers are pure objects: no I/O, no clocks, no logging side effects that
change behaviour. The loop feeds them one :class:`Measurement` per period and
applies limits to the :class:`ControlOutput` they return.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, Final, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    FloatArray = npt.NDArray[np.float64]


def __getattr__(name: str) -> Any:
    # ``FloatArray`` at run time, for code that imports it outside annotations: numpy
    # (~0.15 s of imports) is imported only then, not by every run (issue #24: a run
    # whose controller takes plain floats imports no numpy).
    if name == "FloatArray":
        import numpy as np
        import numpy.typing as npt

        return npt.NDArray[np.float64]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class Measurement:
    """What the controller sees at cycle ``k``.

    Attributes:
        k: cycle index (0 at the first controlled cycle).
        t_s: time of the encoder latch, seconds since the start of the run.
        y: measured outputs in SI, ``[x_m, theta_rad]`` (single) or
           ``[x_m, theta1_rad, theta2_rad]`` (double).
        x_hat: state estimate in the paper's ordering
           ``[x, xdot, theta, thetadot, ...]`` (m, m/s, rad, rad/s), from the rig's
           ``[estimator]`` (each velocity divides by the card's interval).
        periods: the interval since the previous valid sample, in periods T, by the
           card's clock (:func:`hil.control.estimator.sample_periods`): ``1`` in lockstep
           and on time, an ``int`` on the period grid (2 after a missed feedback set or
           a skipped slot), else a float (a Sync sent late), at least 0.5. A controller
           whose equations are in samples uses it to stay right across such an interval,
           or declares ``fixed_period = True`` (docs/controllers.md).

    ``y`` and ``x_hat`` given as lists (to a controller that ``takes_floats``) are the
    step's own: the loop makes new ones each cycle and never changes them, so a
    controller may keep them (the PIDNNC keeps ``y`` as ``y(k-1)``, the LQR logs
    ``x_hat``) without a copy. A caller that steps a controller directly hands it new
    lists of floats too, and leaves them alone after the step.
    """

    k: int
    t_s: float
    y: FloatArray
    x_hat: FloatArray
    periods: float = 1


@dataclass(frozen=True)
class ControlOutput:
    """A controller's command and its internals for ``/controller``.

    Attributes:
        u: commanded cart acceleration in m/s^2, *before* the loop's limits.
        internals: JSON-serialisable internal state (lists of floats, floats, str).
    """

    u: float
    internals: dict[str, Any] = field(default_factory=dict)


_new_object = object.__new__


def is_ndarray(value: Any) -> bool:
    """``isinstance(value, numpy.ndarray)`` without importing numpy: where numpy was
    never imported, nothing is an array of it."""
    if value.__class__ is list:
        return False
    np = sys.modules.get("numpy")
    return np is not None and isinstance(value, np.ndarray)


def builds_like_init(cls: type, names: tuple[str, ...]) -> bool:
    """Whether ``cls`` is a frozen dataclass with exactly the fields ``names``, in order,
    kept in its instance ``__dict__`` and set by ``__init__`` alone (no ``__post_init__``):
    then filling the ``__dict__`` of ``object.__new__(cls)`` builds the same object as the
    constructor, which sets each field through ``object.__setattr__`` (~0.4 µs an object
    a cycle). Checked here against the constructor on sample values."""
    if hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
        return False
    if tuple(f.name for f in fields(cls)) != names:
        return False
    values = tuple(object() for _ in names)
    fast: Any = _new_object(cls)
    fast.__dict__.update(zip(names, values, strict=True))
    slow = cls(*values)
    return list(vars(fast).items()) == list(vars(slow).items())


FAST_MEASUREMENT: Final = builds_like_init(Measurement, ("k", "t_s", "y", "x_hat", "periods"))
"""Whether :func:`measurement` fills ``new_object(Measurement).__dict__`` (a caller that
makes one a cycle may do so itself: the loop)."""
FAST_OUTPUT: Final = builds_like_init(ControlOutput, ("u", "internals"))
"""Whether :func:`control_output` fills ``new_object(ControlOutput).__dict__`` (a
controller may do so itself: the PIDNNC)."""
new_object: Final = _new_object
"""``object.__new__``: an instance without its ``__init__`` (:func:`builds_like_init`)."""


def measurement(
    k: int, t_s: float, y: FloatArray, x_hat: FloatArray, periods: float = 1
) -> Measurement:
    """``Measurement(k, t_s, y, x_hat, periods)``, built without the frozen dataclass's
    ``__init__`` where that gives the same object (the loop builds one a cycle)."""
    if not FAST_MEASUREMENT:
        return Measurement(k, t_s, y, x_hat, periods)
    meas = _new_object(Measurement)
    d = meas.__dict__
    d["k"] = k
    d["t_s"] = t_s
    d["y"] = y
    d["x_hat"] = x_hat
    d["periods"] = periods
    return meas


def control_output(u: float, internals: dict[str, Any]) -> ControlOutput:
    """``ControlOutput(u, internals)``, built as :func:`measurement` is (a controller
    returns one a cycle)."""
    if not FAST_OUTPUT:
        return ControlOutput(u, internals)
    out = _new_object(ControlOutput)
    d = out.__dict__
    d["u"] = u
    d["internals"] = internals
    return out


def set_log_internals(controller: object, on: bool) -> None:
    """Set the ``log_internals`` of ``controller`` (see :class:`Controller`), and of the
    controller it guards (``inner``: :class:`hil.control.controllers.plugin.GuardedController`),
    where they have one."""
    for ctl in (controller, getattr(controller, "inner", None)):
        if ctl is not None and hasattr(ctl, "log_internals"):
            ctl.log_internals = on


@runtime_checkable
class Controller(Protocol):
    """A pure discrete-time controller.

    A controller may declare ``takes_floats = True`` (a class attribute; the default is
    False): its :meth:`step` then gets ``meas.y`` and ``meas.x_hat`` as lists of Python
    floats (the same values) instead of float64 arrays, where the estimator can give them
    so (the backward difference, the filtered derivative), and a run needs no numpy.

    A controller may also have a ``log_internals`` attribute (True when it is built):
    the loop sets it at the start of each run, False when the run's log keeps no
    ``/controller`` (logging off, or a recorder without the topic). The controller may
    then leave out of its internals what only the log reads, and keep what the loop
    itself reads (``eta_bound_defined`` and ``eta_capped``, the run summary's counts):
    its command is the same. Replay and every direct caller get the full internals.
    """

    name: str

    def reset(self) -> None:
        """Return to the initial state (initial weights, empty history)."""
        ...

    def step(self, meas: Measurement) -> ControlOutput:
        """Compute the command for one period from the measured outputs.

        Raises:
            hil.errors.SafetyStop: when the controller itself must stop the run
                (e.g. a PIDNNC weight beyond its clamp).
        """
        ...

    def describe(self) -> dict[str, Any]:
        """The full, JSON-serialisable configuration (logged as MCAP metadata,
        and enough to rebuild an identical controller for replay)."""
        ...
