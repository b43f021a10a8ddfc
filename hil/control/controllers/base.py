"""The controller interface shared by the loop, replay and the tests.

Controllers are pure objects: no I/O, no clocks, no logging side effects that
change behaviour. The loop feeds them one :class:`Measurement` per period and
applies limits to the :class:`ControlOutput` they return.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Measurement:
    """What the controller sees at cycle ``k``.

    Attributes:
        k: cycle index (0 at the first controlled cycle).
        t_s: time of the encoder latch, seconds since the start of the run.
        y: measured outputs in SI, ``[x_m, theta_rad]`` (single) or
           ``[x_m, theta1_rad, theta2_rad]`` (double).
        x_hat: state estimate in the paper's ordering
           ``[x, xdot, theta, thetadot, ...]`` (m, m/s, rad, rad/s), velocities by
           backward difference.
    """

    k: int
    t_s: float
    y: FloatArray
    x_hat: FloatArray


@dataclass(frozen=True)
class ControlOutput:
    """A controller's command and its internals for ``/controller``.

    Attributes:
        u: commanded cart acceleration in m/s^2, *before* the loop's limits.
        internals: JSON-serialisable internal state (lists of floats, floats, str).
    """

    u: float
    internals: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """A pure discrete-time controller."""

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
