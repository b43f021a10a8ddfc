"""The two experiments of ``hil identify`` on a card (a real rig or the simulated one).

One :class:`hil.run.procedure.CardSession` (the drive disabled at every way out, every
trip an event, an MCAP log with ``/feedback``, ``/events`` and ``/identify/command``):

1. **Rest** (drive off, :data:`REST_S`): where the cart and the hanging pendulum rest.
   The cart must be far enough inside the soft limit for the excitation's travel.
2. **Free swing** (drive off): the person at the rig is asked to give the pendulum a
   small swing by hand and let go, and the procedure waits (at most ``wait_s``) until a
   link moves more than :data:`SWING_DETECT_RAD` from its rest. The swing is recorded
   from the moment the hand has let go (the deviation has fallen below
   :data:`RELEASE_FRACTION` of its largest) for ``swing_s``. The procedure does not know
   who swings: on the simulated rig it is the scripted operator (``--operator swing=T``).
3. **Cart excitation** (drive on, pendulum hanging): a chirp about the cart's rest
   position (:class:`hil.identify.excitation.Chirp`), its command clamped to
   ``[safety] u_max_mps2``; it stops with a ``SafetyStop`` if the cart leaves its travel
   by more than :data:`TRAVEL_MARGIN_M`, and the session's safety monitor applies the
   soft limit and every card check. Then the drive is disabled.

A stop callback (the stop key) is asked every cycle; a stop ends the session with the
drive disabled and the reason an event (:class:`Stopped`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.types import Feedback
from firmware_protocol import CommandMode
from hil.errors import ConfigError, HilError, SafetyStop
from hil.identify.excitation import Chirp
from hil.identify.records import Record
from hil.rig.config import RigConfig
from hil.run.procedure import CardSession

__all__ = ["Experiments", "NoSwing", "Stopped", "run_experiments"]

#: How long the rest is read before the swing, s.
REST_S = 1.0
#: A link further than this from its rest has been taken by the hand, rad.
SWING_DETECT_RAD = 0.02
#: The swing is free once the deviation has fallen below this share of its largest.
RELEASE_FRACTION = 0.8
#: How far the cart may leave the excitation's travel before it is stopped, m.
TRAVEL_MARGIN_M = 0.02
#: A hanging pendulum at rest is within this of pi, rad.
HANGING_RAD = 0.3


class NoSwing(HilError):
    """Nobody swung the pendulum in time, or it never came free (exit code 1)."""


class Stopped(HilError):
    """The person at the rig stopped ``hil identify`` (exit code 1): drive disabled."""


@dataclass
class Experiments:
    """What :func:`run_experiments` measured.

    Attributes:
        swing: the free swing (drive off).
        excitation: the cart excitation (drive on); None if it was skipped.
        rest: the rest positions (x m, theta_j rad).
        events: the session's events.
    """

    swing: Record
    excitation: Record | None
    rest: tuple[float, ...]
    events: list[dict[str, Any]] = field(default_factory=list)


class _Rows:
    """Samples as they come: positions (counts to SI, unwrapped), setpoint, drive."""

    def __init__(self, rig: RigConfig) -> None:
        self.cpu = [e.counts_per_unit for e in rig.encoders[: 1 + rig.n_links]]
        self.zero = [e.zero_count for e in rig.encoders[: 1 + rig.n_links]]
        self.y: list[list[float]] = []
        self.u: list[float] = []
        self.on: list[bool] = []

    def add(self, fb: Feedback | None, u: float, drive: bool) -> list[float] | None:
        if fb is None:
            pos = [math.nan] * len(self.cpu)
        else:
            # a count n is a position in [n, n + 1): its middle
            pos = [
                (fb.counts[i] + 0.5 - z) / c
                for i, (c, z) in enumerate(zip(self.cpu, self.zero, strict=True))
            ]
        self.y.append(pos)
        self.u.append(u)
        self.on.append(drive)
        return None if fb is None else pos

    def record(self, name: str, period_s: float, start: int, stop: int) -> Record:
        y = np.array(self.y[start:stop], dtype=float)
        u = np.array(self.u[start:stop], dtype=float)
        # the drive during the period after a sample: as the next sample's status saw it
        on = np.array(self.on[start + 1 : stop + 1] + self.on[stop : stop + 1], dtype=bool)[
            : len(y)
        ]
        return Record(name, period_s, start, y, u, on)


def run_experiments(
    uri: str,
    rig: RigConfig,
    *,
    chirp: Chirp,
    swing_s: float = 10.0,
    wait_s: float = 120.0,
    excite: bool = True,
    lockstep: bool = False,
    seed: int = 0,
    sim_options: Mapping[str, Any] | None = None,
    log_path: Path | None = None,
    prompt: Callable[[str], None] = lambda _msg: None,
    confirm: Callable[[], None] | None = None,
    should_stop: Callable[[], str | None] = lambda: None,
) -> Experiments:
    """Run the free swing and the cart excitation (module docstring).

    Raises:
        ConfigError: the cart too close to the soft limit for the excitation's travel, or
            the excitation's travel or acceleration beyond the rig's limits.
        NoSwing: no swing within ``wait_s``, or it never came free.
        Stopped: the stop key.
        SafetyStop, CardFault, CardTimeout, NoCard, ...: as for a run (drive disabled).
    """
    soft = rig.rail.soft_limit_m
    if chirp.travel_m + TRAVEL_MARGIN_M >= soft:
        raise ConfigError(
            f"the excitation's travel ±{chirp.travel_m} m (+{TRAVEL_MARGIN_M} m margin) "
            f"does not fit in the soft limit ±{soft} m"
        )
    if chirp.u_limit_mps2 > rig.safety.u_max_mps2:
        raise ConfigError(
            f"the excitation's command limit {chirp.u_limit_mps2} m/s^2 is beyond "
            f"[safety] u_max_mps2 = {rig.safety.u_max_mps2}"
        )
    T = rig.period_s
    n = rig.n_links
    rows = _Rows(rig)
    with CardSession(
        uri,
        rig,
        "identify",
        lockstep=lockstep,
        seed=seed,
        sim_options=sim_options,
        log_path=log_path,
        confirm=confirm,
    ) as s:
        s.safety.set_checks(angle_limit=False)

        def cycle(u: float = 0.0) -> list[float] | None:
            why = should_stop()
            if why is not None:
                raise Stopped(f"stopped at the rig ({why}): drive disabled")
            fb = s.cycle(u, CommandMode.ACCELERATION)
            if fb is not None:
                s.safety.check_feedback(fb, s.periods_since_last(fb))
            drive = bool(fb.status[0].enabled) if fb is not None else s.enabled
            s.record("/identify/command", {"k": s.k - 1, "t": s.t_s, "u": u, "drive": drive})
            return rows.add(fb, u if s.enabled else 0.0, drive)

        # 1. rest
        for _ in range(max(3, round(REST_S / T))):
            cycle()
        rest = np.nanmedian(np.array(rows.y), axis=0)
        if not np.all(np.isfinite(rest)):
            raise HilError("no feedback arrived while reading the rest")
        for j in range(n):
            if abs(math.remainder(rest[1 + j] - math.pi, math.tau)) > HANGING_RAD:
                raise HilError(
                    f"{rig.encoders[1 + j].name} reads {rest[1 + j]:+.3f} rad at rest, not "
                    "hanging (pi): let the pendulum hang and check the zero (hil zero)"
                )
        if abs(rest[0]) + chirp.travel_m + TRAVEL_MARGIN_M > soft:
            raise ConfigError(
                f"the cart rests at x = {rest[0]:+.4f} m: the excitation's ±{chirp.travel_m} m "
                f"would reach the soft limit ±{soft} m; move it to the centre (hil jog)"
            )
        s.event(
            "identify",
            f"at rest: x = {rest[0]:+.4f} m, "
            + ", ".join(f"{rig.encoders[1 + j].name} = {rest[1 + j]:.4f} rad" for j in range(n)),
        )

        # 2. free swing
        prompt(
            "give the pendulum a small swing by hand (about 0.1 rad, 6 degrees) and let "
            "go; keep your hands off the cart"
        )
        s.event("identify", "waiting for the pendulum to be swung (drive off)")
        dev_max = 0.0
        taken = False
        start = None
        for _ in range(math.ceil(wait_s / T)):
            pos = cycle()
            if pos is None:
                continue
            dev = max(abs(pos[1 + j] - rest[1 + j]) for j in range(n))
            dev_max = max(dev_max, dev)
            if not taken and dev > SWING_DETECT_RAD:
                taken = True
                s.event("identify", "the pendulum is taken: waiting for it to swing free")
            if taken and dev < RELEASE_FRACTION * dev_max:
                start = len(rows.y) - 1
                break
        if start is None:
            raise NoSwing(
                f"no free swing within {wait_s:g} s (largest deviation {dev_max:.3f} rad): "
                "swing the pendulum by hand and let go"
            )
        s.event("identify", f"free swing from {dev_max:.3f} rad: recording {swing_s:g} s")
        for _ in range(round(swing_s / T)):
            cycle()
        stop = len(rows.y)
        excitation = None
        if excite:
            # 3. cart excitation, about where the cart is now
            x_c = float(np.nanmedian(np.array(rows.y[-round(0.5 / T) :])[:, 0]))
            if abs(x_c) + chirp.travel_m + TRAVEL_MARGIN_M > soft:
                raise SafetyStop("travel", f"the cart moved to x = {x_c:+.4f} m during the swing")
            xr, vr, ar = chirp.reference(T)
            s.event(
                "identify",
                f"cart excitation: chirp {chirp.f0_hz:g}-{chirp.f1_hz:g} Hz, "
                f"±{chirp.travel_m} m about x = {x_c:+.4f} m, ~{chirp.accel_mps2:g} m/s^2 "
                f"(clamp {chirp.u_limit_mps2:g}), {chirp.duration_s:g} s",
            )
            e_start = len(rows.y) - 1
            s.enable()
            last = rows.y[-1]
            prev = last[0]
            u = 0.0
            for k in range(len(xr)):
                pos = cycle(u)
                if pos is not None:
                    x = pos[0] - x_c
                    v = (pos[0] - prev) / T
                    prev = pos[0]
                    if abs(x) > chirp.travel_m + TRAVEL_MARGIN_M:
                        raise SafetyStop(
                            "travel",
                            f"the cart left the excitation's travel: x = {pos[0]:+.4f} m "
                            f"({x:+.4f} m from its centre)",
                        )
                    nxt = min(k + 1, len(xr) - 1)
                    u = chirp.command(xr[nxt], vr[nxt], ar[nxt], x, v)
            cycle(0.0)
            excitation = rows.record("excitation", T, e_start, len(rows.y) - 1)
            s.event("identify", "excitation done: disabling the drive")
        swing = rows.record("swing", T, start, stop)
        result = Experiments(swing, excitation, tuple(float(v) for v in rest))
    result.events = list(s.events)
    return result
