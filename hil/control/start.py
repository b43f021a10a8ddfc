"""How a run starts: ``hil run --start catch|swing-up|now``, its phases and their checks.

A lab pendulum hangs when the drive is off. A run starts in one of three ways:

* ``now``: balance from the first cycle (the pendulum already upright: the simulated
  rig's ``--initial-angle``). One phase, ``balance``; no phase events. The default on the
  simulated rig.
* ``catch``: the drive stays **off** while the operator raises the pendulum by hand
  (phase ``waiting``). Once every link has been inside the :class:`CaptureWindow` for
  ``cycles`` cycles in a row, the drive is enabled and the balancing controller takes
  over (phase ``balance``). The default on a real backend.
* ``swing-up`` (single rig): the drive is on and the energy-based swing-up
  (:mod:`hil.control.controllers.swingup`) pumps the pendulum up from hanging (phase
  ``swing-up``); inside the capture window the balancing controller takes over.

The handover is bumpless: the balancing controller is reset at the first ``balance``
cycle (its history starts there: with ``history_init = "first-sample"``, which ``hil run``
sets for these two starts, its first derivative is zero), and the state estimate it gets
is the one of the last samples, all inside the window.

Which safety checks apply (:class:`hil.control.safety.SafetyMonitor`): the rail's soft
limit, the command limit ``u_max_mps2`` and its saturation trip, the card's status,
non-finite values and encoder glitches **always**; the angle limit ``theta_max_rad``
(``fallen``) only in ``balance``: a pendulum being raised or swung up is beyond it by
design. While ``waiting`` the drive is off, the host sends it no Command, and a card that
reports it enabled trips at once (``drive_unexpected``, a card fault).

Each phase change is an ``/events`` message of kind ``phase`` (``waiting``, ``swing-up``,
``balance``, with the state at the change), except for ``now``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

from hil.control.controllers.base import Controller, Measurement
from hil.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "BALANCE",
    "START_MODES",
    "SWING_UP",
    "WAITING",
    "CaptureWindow",
    "Decision",
    "StartSequence",
]

START_MODES: Final = ("catch", "swing-up", "now")
#: The capture window keeps the cart this far inside the soft limit, m: room to balance.
CAPTURE_MARGIN_M: Final = 0.1
WAITING: Final = "waiting"
SWING_UP: Final = "swing-up"
BALANCE: Final = "balance"


@dataclass(frozen=True)
class CaptureWindow:
    """Where the balancing controller may take over: every link within ``theta_rad`` of
    upright, turning slower than ``thetadot_radps``, the cart near rest (slower than
    ``xdot_mps``) and inside ``|x| < x_max_m`` (the soft limit less a margin: room to
    balance), for ``cycles`` cycles in a row.

    Raises:
        ConfigError: a bound not positive, or ``cycles`` < 2 (the first cycle of the
            window must not be the one whose rate came across the ±pi wrap).
    """

    theta_rad: float = 0.1
    thetadot_radps: float = 1.5
    cycles: int = 5
    xdot_mps: float = math.inf
    x_max_m: float = math.inf

    def __post_init__(self) -> None:
        if not (0.0 < self.theta_rad <= 0.5 and math.isfinite(self.theta_rad)):
            raise ConfigError(
                f"capture window: theta_rad must be in (0, 0.5], got {self.theta_rad}"
            )
        if not (self.thetadot_radps > 0.0 and math.isfinite(self.thetadot_radps)):
            raise ConfigError(
                f"capture window: thetadot_radps must be > 0, got {self.thetadot_radps}"
            )
        if not 2 <= self.cycles <= 1000:
            raise ConfigError(f"capture window: cycles must be 2..1000, got {self.cycles}")
        if not self.xdot_mps > 0.0:
            raise ConfigError(f"capture window: xdot_mps must be > 0, got {self.xdot_mps}")
        if not self.x_max_m > 0.0:
            raise ConfigError(f"capture window: x_max_m must be > 0, got {self.x_max_m}")

    def contains(
        self,
        thetas: Iterable[float],
        rates: Iterable[float],
        x_m: float = 0.0,
        xdot_mps: float = 0.0,
    ) -> bool:
        """Whether one sample is inside the window."""
        return (
            abs(x_m) < self.x_max_m
            and abs(xdot_mps) < self.xdot_mps
            and all(abs(t) < self.theta_rad for t in thetas)
            and all(abs(w) < self.thetadot_radps for w in rates)
        )

    def describe(self) -> str:
        """One line, with units."""
        cart = f", |ẋ| < {self.xdot_mps:g} m/s" if math.isfinite(self.xdot_mps) else ""
        if math.isfinite(self.x_max_m):
            cart += f", |x| < {self.x_max_m:g} m"
        return (
            f"|θ| < {self.theta_rad} rad and |θ̇| < {self.thetadot_radps} rad/s{cart} "
            f"for {self.cycles} cycles"
        )

    @classmethod
    def for_catch(cls, soft_limit_m: float) -> CaptureWindow:
        """``--start catch``'s window on a rig whose soft limit is ``soft_limit_m``: the
        pendulum held nearly still (|θ̇| < 0.1 rad/s), the cart near rest (|ẋ| < 0.05 m/s)
        and inside the soft limit less :data:`CAPTURE_MARGIN_M` (or half of it, if
        smaller). Measured by tools/catch_window.py: with the angles-only window
        (|θ̇| < 1.5 rad/s) the double rig took over on the way up, its first commands
        reached 11.5 of 12 m/s^2 and the cart 0.17 m; with this one 5.5 m/s^2 and
        0.034 m (the single rig: 5.5 of 10 m/s^2 before; see docs/lab.md)."""
        margin = min(CAPTURE_MARGIN_M, 0.5 * soft_limit_m)
        return cls(thetadot_radps=0.1, xdot_mps=0.05, x_max_m=soft_limit_m - margin)


@dataclass(frozen=True)
class Decision:
    """What the start sequence says for one cycle.

    Attributes:
        phase: ``waiting``, ``swing-up`` or ``balance``.
        changed: the phase began at this cycle (log it, reset the controller at balance).
        drive_on: the drive must be enabled from this cycle on.
        u: the command, m/s^2; None: the balancing controller's.
        internals: for ``/controller`` when ``u`` is not None.
    """

    phase: str
    changed: bool
    drive_on: bool
    u: float | None
    internals: dict[str, Any] = field(default_factory=dict)


class StartSequence:
    """The phases of one run (module docstring).

    Args:
        mode: ``catch``, ``swing-up`` or ``now``.
        period_s: the control period, s.
        n_outputs: measured outputs (x and one angle per link).
        window: the capture window.
        swing_up: the swing-up controller (``swing-up`` only).

    Raises:
        ConfigError: an unknown mode, or ``swing-up`` without a swing-up controller.
    """

    def __init__(
        self,
        mode: str,
        period_s: float,
        n_outputs: int,
        window: CaptureWindow | None = None,
        swing_up: Controller | None = None,
    ) -> None:
        if mode not in START_MODES:
            raise ConfigError(f"--start must be one of {', '.join(START_MODES)}, got {mode!r}")
        if mode == "swing-up" and swing_up is None:
            raise ConfigError("--start swing-up needs a swing-up controller")
        self.mode = mode
        self.period_s = period_s
        self.n_outputs = n_outputs
        self.window = window or CaptureWindow()
        self.swing_up = swing_up
        self.reset()

    def reset(self) -> None:
        """Back to the first phase."""
        self.phase = {"catch": WAITING, "swing-up": SWING_UP, "now": BALANCE}[self.mode]
        self._inside = 0
        self._prev: np.ndarray | None = None
        # Plain zeros until the first step: a run that starts balancing (``now``) never
        # steps, and needs no numpy (issue #24's lazy start).
        self.x_hat: Any = [0.0] * (2 * self.n_outputs)

    @property
    def drive_at_start(self) -> bool:
        """Whether the drive is enabled before the first cycle (not for ``catch``)."""
        return self.mode != "catch"

    @property
    def active(self) -> bool:
        """Whether :meth:`step` has anything left to do (not once balancing)."""
        return self.phase != BALANCE

    def first_phase_message(self) -> str:
        """The ``phase`` event's message at the start."""
        if self.phase == WAITING:
            return f"waiting: drive off until the pendulum is caught ({self.window.describe()})"
        return f"swing-up: energy-based swing-up until {self.window.describe()}"

    def _state(self, y: Sequence[float], periods: float) -> np.ndarray:
        """Position, rates: the angle rates by wrap-safe differences (the pendulum swings
        through ±pi while it is raised or swung up)."""
        import numpy as np

        y_arr = np.asarray(y[: self.n_outputs], dtype=np.float64)
        dt = self.period_s * (periods if periods > 0 else 1)
        if self._prev is None:
            rates = np.zeros_like(y_arr)
        else:
            d = y_arr - self._prev
            d[1:] = np.remainder(d[1:] + math.pi, math.tau) - math.pi
            rates = d / dt
        self._prev = y_arr
        x_hat = np.empty(2 * self.n_outputs)
        x_hat[0::2] = y_arr
        x_hat[1::2] = rates
        self.x_hat = x_hat
        return x_hat

    def step(self, k: int, t_s: float, y: Sequence[float], periods: float = 1) -> Decision:
        """The decision for cycle ``k`` with outputs ``y`` (m, rad), ``periods`` periods
        after the previous sample."""
        if self.phase == BALANCE:
            return Decision(BALANCE, False, True, None)
        x_hat = self._state(y, periods)
        thetas, rates = x_hat[2::2], x_hat[3::2]
        inside = self.window.contains(thetas, rates, x_hat[0], x_hat[1])
        self._inside = self._inside + 1 if inside else 0
        if self._inside >= self.window.cycles:
            self.phase = BALANCE
            return Decision(BALANCE, True, True, None)
        if self.phase == WAITING:
            return Decision(WAITING, False, False, 0.0, {"phase": WAITING})
        assert self.swing_up is not None
        import numpy as np

        out = self.swing_up.step(
            Measurement(k=k, t_s=t_s, y=np.asarray(y), x_hat=x_hat, periods=periods)
        )
        return Decision(SWING_UP, False, True, out.u, out.internals)

    def handover_message(self) -> str:
        """The ``phase`` event's message at the handover, with the state."""
        x_hat = self.x_hat
        angles = ", ".join(
            f"θ{i + 1} = {x_hat[2 + 2 * i]:+.4f} rad, θ̇{i + 1} = {x_hat[3 + 2 * i]:+.3f} rad/s"
            for i in range(self.n_outputs - 1)
        )
        return f"balance: caught ({angles}, x = {x_hat[0]:+.4f} m); drive on, controller reset"


def start_sequence_for(mode: str, rig: Any) -> StartSequence:
    """How a run starts (``now``, ``catch`` or ``swing-up``) on ``rig`` (a
    :class:`hil.rig.config.RigConfig`): the catch's capture window inside the rig's soft
    limit, the swing-up for ``swing-up``. The one builder of the loop's start sequence and
    of the replay's, so that both hand over at the same cycle.

    Raises:
        ConfigError: an unknown ``mode``, or ``swing-up`` on a double rig.
    """
    swing_up = None
    if mode == "swing-up":  # (its module only then)
        from hil.control.controllers.swingup import SwingUp, SwingUpConfig

        swing_up = SwingUp(SwingUpConfig.for_rig(rig))
    window = CaptureWindow.for_catch(rig.rail.soft_limit_m) if mode == "catch" else None
    return StartSequence(mode, rig.period_s, rig.n_outputs, window=window, swing_up=swing_up)
