"""Nonlinear cart-pendulum physics of the simulated rig, with the card's cart servo.

Model
-----
Generalised coordinates ``q = [x, theta1(, theta2)]``: cart position along the
track (m) and *absolute* link angles from upright (rad), counter-clockwise
positive with +x to the right, so link ``i``'s tip is at
``x - sum_j L_j sin(theta_j)`` (docs/architecture.md). The links are rigid
bodies with their inertia about the centre of mass. With

* ``h_j = m_j c_j + L_j * sum_{i>j} m_i`` (first moment of everything above joint j),
* ``M_xx = M + sum m``, ``M_xj = -h_j cos(theta_j)``,
* ``M_jj = J_j + m_j c_j^2 + L_j^2 sum_{i>j} m_i``, ``M_jk = L_j h_k cos(theta_j - theta_k)``
  (j < k),

Lagrange's equations (no small-angle shortcut) are ::

    M_xx xdd + sum_j M_xj thdd_j = Q_x - sum_j h_j sin(th_j) thd_j^2 + M_tot g sin(alpha)
    M_xj xdd + sum_k M_jk thdd_k = Q_j - sum_{k!=j} L_min h_max sin(th_j - th_k) thd_k^2
                                   + g h_j sin(th_j - alpha)

where ``alpha`` is the track tilt (positive: the +x end is lower; the angles are
measured from the track normal, as the encoders on the cart see them, so the
balanced position on a tilted track is ``theta = alpha``). ``Q`` holds the drive
force, friction (viscous + tanh-smoothed Coulomb on the cart, viscous on the
relative joint velocities) and the external forces; a horizontal force ``F_p``
at the top link's tip enters through the Jacobian as ``Q_x += F_p``,
``Q_j -= L_j cos(theta_j) F_p``. The system ``M(q) qdd = f`` is solved in closed
form each evaluation (Schur complement on the cart row; plain floats, because
numpy on 3x3 arrays costs more than the whole evaluation).

Cart servo (the card's axis, as on Googol rigs)
-----------------------------------------------
Acceleration mode: the acceleration reference follows the (clamped) setpoint
through a first-order lag of ``bandwidth_hz``; the velocity reference integrates
it, clamped to ``+-vel_max`` (the acceleration reference is 0 while the velocity
is at its limit and pushing outwards). Velocity mode: the velocity reference
follows the setpoint rate-limited by ``accel_max``. In both modes the drive
force is ``F = M_tot a_ref + K_v (v_ref - xdot)`` saturated to ``+-force_max``.
Drive disabled: ``F = 0`` and the references track the cart (bumpless enable).
The references are advanced in closed form per sub-step (exact for the lag and
the rate limiter) and sampled at the RK4 stage times.

Rail: hard stops at ``+-stop_m``. Reaching a stop is a perfectly plastic impact
of the cart: ``x`` is clamped and ``M dq = J^T lambda`` with ``J = [1, 0, ...]``
gives ``xdot+ = 0`` and the physically consistent jump of the link rates. While
pressed against the stop the cart is held (``xdd = 0``).

Integration: classical RK4 at a fixed sub-step of ``1 / rk4_hz``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from firmware_protocol.messages import CommandMode
from sim_backend.params import (
    AXIS_COUNT,
    EncoderParams,
    PlantParams,
    RailParams,
    ServoParams,
    SimParams,
)

__all__ = [
    "COULOMB_SMOOTHING_MPS",
    "CartPendulum",
    "DoublePendulum",
    "SinglePendulum",
    "Truth",
    "wrap_int32",
]

_log = logging.getLogger(__name__)

COULOMB_SMOOTHING_MPS = 1e-3
"""Coulomb friction is ``Fc * tanh(xdot / COULOMB_SMOOTHING_MPS)``: a sign()
would make the ODE discontinuous at rest and RK4 would chatter."""

_TWO_PI = 2.0 * math.pi


def wrap_int32(value: int) -> int:
    """Wrap an integer to a signed 32-bit value (two's complement), like a hardware counter."""
    return ((value + 0x8000_0000) & 0xFFFF_FFFF) - 0x8000_0000


def _clamped_ref(a_ref: float, v_ref: float, vmax: float) -> tuple[float, float]:
    """Clamp the velocity reference to +-vmax; the acceleration reference is
    0 while the velocity is at its limit and pushing outwards."""
    if v_ref >= vmax:
        return (0.0 if a_ref > 0.0 else a_ref), vmax
    if v_ref <= -vmax:
        return (0.0 if a_ref < 0.0 else a_ref), -vmax
    return a_ref, v_ref


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth of the simulated rig at ``t_s`` (for logging and tests, never for control).

    Attributes:
        t_s: simulation time, s.
        x_m, xdot_mps: cart position and velocity.
        theta_rad, thetadot_radps: absolute link angles from upright (unwrapped)
            and their rates, lower link first.
        cart_force_N: drive force at ``t_s`` (after saturation; 0 when disabled).
        a_ref_mps2: the servo's effective acceleration reference.
        v_ref_mps: the servo's velocity reference.
        drive_enabled: the drive state during the last step.
        at_stop: -1 / +1 when the cart is at the -/+ end stop, else 0.
        limit_min, limit_max: the limit switches (|x| >= limit_switch_m).
    """

    t_s: float
    x_m: float
    xdot_mps: float
    theta_rad: tuple[float, ...]
    thetadot_radps: tuple[float, ...]
    cart_force_N: float
    a_ref_mps2: float
    drive_enabled: bool
    at_stop: int
    limit_min: bool
    limit_max: bool
    v_ref_mps: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists), keys in field order.

        Spelt out rather than ``dataclasses.asdict`` (which recurses through every field
        and costs ~10x more): it runs once per logged cycle. ``_check_truth_to_dict``
        proves at import that it has the same keys, in the same order, as ``asdict``.
        """
        return {
            "t_s": self.t_s,
            "x_m": self.x_m,
            "xdot_mps": self.xdot_mps,
            "theta_rad": list(self.theta_rad),
            "thetadot_radps": list(self.thetadot_radps),
            "cart_force_N": self.cart_force_N,
            "a_ref_mps2": self.a_ref_mps2,
            "drive_enabled": self.drive_enabled,
            "at_stop": self.at_stop,
            "limit_min": self.limit_min,
            "limit_max": self.limit_max,
            "v_ref_mps": self.v_ref_mps,
        }


def _check_truth_to_dict() -> None:
    """Fail at import if :meth:`Truth.to_dict` and ``dataclasses.asdict`` disagree."""
    t = Truth(0.5, 0.1, -0.2, (0.3, 0.4), (-0.5, 0.6), 1.5, -2.5, True, -1, True, False, 0.7)
    ref = asdict(t)
    ref["theta_rad"] = list(t.theta_rad)
    ref["thetadot_radps"] = list(t.thetadot_radps)
    got = t.to_dict()
    if list(got.items()) != list(ref.items()):
        raise RuntimeError("sim_backend.physics: Truth.to_dict disagrees with its fields")


_check_truth_to_dict()


class CartPendulum:
    """A cart with one or two pendulum links, driven by the card's servo.

    Args:
        plant: the true plant parameters (1 or 2 links).
        servo: the cart-axis servo.
        rail: the track (end stops, limit switches).
        encoders: encoder axes 0.. (cart, theta1, theta2); may be empty when
            :meth:`encoder_counts` is not used.
        rk4_hz: RK4 sub-step rate (>= 1000).

    Raises:
        ValueError: bad rk4_hz, or friction/servo gains so stiff that the fixed
            RK4 sub-step would be unstable.
    """

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        if not (math.isfinite(rk4_hz) and rk4_hz >= 1000.0):
            raise ValueError(f"rk4_hz must be >= 1000, got {rk4_hz!r}")
        if plant.n_links not in (1, 2):
            raise ValueError(f"1 or 2 links supported, got {plant.n_links}")
        if len(encoders) > AXIS_COUNT:
            raise ValueError(f"at most {AXIS_COUNT} encoder axes, got {len(encoders)}")
        self.plant = plant
        self.servo = servo
        self.rail = rail
        self.encoders = tuple(encoders)
        self.rk4_hz = float(rk4_hz)
        self._h = 1.0 / self.rk4_hz
        self.n_links = plant.n_links

        # Fixed-step RK4 is stable for real eigenvalues up to ~2.78/h; the
        # stiffest cart mode is (Coulomb slope + viscous + servo gain) / cart mass.
        stiff = (
            plant.cart_coulomb_N / COULOMB_SMOOTHING_MPS
            + plant.cart_viscous_Ns_per_m
            + servo.velocity_gain_Ns_per_m
        ) / plant.cart_mass_kg
        if stiff * self._h > 2.0:
            raise ValueError(
                f"cart dynamics too stiff for rk4_hz={self.rk4_hz:g} "
                f"(|lambda| h = {stiff * self._h:.2f} > 2): raise rk4_hz or lower "
                "cart_coulomb_N / velocity_gain_Ns_per_m"
            )

        self._setup_constants()
        self._acc = self._make_acc()
        tau = servo.tau_s
        self._tau = tau
        self._e_half = math.exp(-0.5 * self._h / tau)
        self._e_full = math.exp(-self._h / tau)

        self._n_sub = 0  # sub-steps taken; t = n_sub * h avoids drift
        self._x = 0.0
        self._xd = 0.0
        self._th = [0.0] * self.n_links
        self._thd = [0.0] * self.n_links
        self._a_lag = 0.0  # state of the acceleration lag filter
        self._a_eff = 0.0  # effective acceleration reference at the end of the last step
        self._v_ref = 0.0
        self._drive = False
        self._contact = 0

    @classmethod
    def from_params(cls, params: SimParams) -> CartPendulum:
        """Build from the full :class:`SimParams` of a rig."""
        return cls(params.plant, params.servo, params.rail, params.encoders, params.rk4_hz)

    # --- constants -----------------------------------------------------------

    def _setup_constants(self) -> None:
        p = self.plant
        links = p.links
        n = len(links)
        masses = [lk.mass_kg for lk in links]
        self._mtot = p.total_mass_kg
        self._ca = math.cos(p.track_tilt_rad)
        self._sa = math.sin(p.track_tilt_rad)
        # h_j and the constant parts of the mass matrix (see module docstring).
        self._hj = [
            links[j].mass_kg * links[j].com_m + links[j].length_m * sum(masses[j + 1 :])
            for j in range(n)
        ]
        self._djj = [
            links[j].inertia_kgm2
            + links[j].mass_kg * links[j].com_m ** 2
            + links[j].length_m ** 2 * sum(masses[j + 1 :])
            for j in range(n)
        ]
        self._c12 = links[0].length_m * self._hj[1] if n == 2 else 0.0
        self._lengths = [lk.length_m for lk in links]
        self._bj = [lk.joint_viscous_Nms_per_rad for lk in links]

    # --- dynamics ------------------------------------------------------------

    def _rhs(
        self, x: float, xd: float, th: Sequence[float], thd: Sequence[float], fx: float, fp: float
    ) -> tuple[float, list[float], list[float], list[float]]:
        """Mass-matrix blocks and right-hand side at a state (slow generic path).

        Returns ``(f0, b, f, Dflat)`` with ``M = [[M_tot, b^T], [b, D]]``,
        ``M qdd = [f0, f]``, where ``fx`` is every horizontal cart force except
        the tip force ``fp``; D is returned row-major.
        """
        p = self.plant
        g = p.gravity_mps2
        ca, sa = self._ca, self._sa
        n = self.n_links
        s = [math.sin(t) for t in th]
        c = [math.cos(t) for t in th]
        hj = self._hj
        f0 = fx + fp + self._mtot * g * sa - sum(hj[j] * s[j] * thd[j] ** 2 for j in range(n))
        b = [-hj[j] * c[j] for j in range(n)]
        f = [g * hj[j] * (s[j] * ca - c[j] * sa) - self._lengths[j] * c[j] * fp for j in range(n)]
        # Joint friction: joint 1 acts on thd1, joint 2 on thd2 - thd1.
        f[0] -= self._bj[0] * thd[0]
        if n == 1:
            return f0, b, f, [self._djj[0]]
        rel = thd[1] - thd[0]
        f[0] += self._bj[1] * rel
        f[1] -= self._bj[1] * rel
        s12 = math.sin(th[0] - th[1])
        f[0] -= self._c12 * s12 * thd[1] ** 2
        f[1] += self._c12 * s12 * thd[0] ** 2
        d12 = self._c12 * math.cos(th[0] - th[1])
        return f0, b, f, [self._djj[0], d12, d12, self._djj[1]]

    @staticmethod
    def _solve_d(dflat: list[float], v: list[float]) -> list[float]:
        if len(v) == 1:
            return [v[0] / dflat[0]]
        d11, d12, _, d22 = dflat
        det = d11 * d22 - d12 * d12
        return [(d22 * v[0] - d12 * v[1]) / det, (d11 * v[1] - d12 * v[0]) / det]

    def _state_split(self, state: Sequence[float]) -> tuple[float, float, list[float], list[float]]:
        n = self.n_links
        if len(state) != 2 + 2 * n:
            raise ValueError(f"state must have {2 + 2 * n} entries, got {len(state)}")
        st = [float(v) for v in state]
        return st[0], st[1], st[2::2], st[3::2]

    @staticmethod
    def _pack(xd: float, xdd: float, thd: list[float], thdd: list[float]) -> tuple[float, ...]:
        out = [xd, xdd]
        for w, a in zip(thd, thdd, strict=True):
            out += [w, a]
        return tuple(out)

    def force_derivative(
        self,
        state: Sequence[float],
        force_N: float,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
    ) -> tuple[float, ...]:
        """Time derivative of ``state`` (paper ordering) with a given drive force.

        The full nonlinear dynamics with friction, tilt and external forces, no
        servo and no rail (the end stops are not modelled here). This is the
        same code that :meth:`step` integrates.

        Args:
            state: ``[x, xdot, theta1, theta1dot(, theta2, theta2dot)]`` (m, m/s, rad, rad/s).
            force_N: horizontal drive force on the cart.
            ext_cart_force_N: extra horizontal force on the cart.
            ext_pole_force_N: horizontal force at the top link's tip.

        Returns:
            ``d state / dt`` in the same ordering.

        Raises:
            ValueError: wrong state length.
        """
        _x, xd, th, thd = self._state_split(state)
        two = self.n_links == 2
        xdd, thdd1, thdd2 = self._acc(
            xd,
            th[0],
            thd[0],
            th[1] if two else 0.0,
            thd[1] if two else 0.0,
            float(force_N) + float(ext_cart_force_N),
            float(ext_pole_force_N),
            0,
        )
        return self._pack(xd, xdd, thd, [thdd1, thdd2] if two else [thdd1])

    def accel_driven_derivative(
        self, state: Sequence[float], u_mps2: float, ext_pole_force_N: float = 0.0
    ) -> tuple[float, ...]:
        """Time derivative of ``state`` for an *ideal acceleration-driven* cart, ``xdd = u``.

        This is the design assumption of hil.control.model (the cart follows the commanded
        acceleration exactly); the links obey the full nonlinear equations with
        joint friction, tilt and the tip force.

        Args:
            state: ``[x, xdot, theta1, theta1dot(, theta2, theta2dot)]``.
            u_mps2: cart acceleration.
            ext_pole_force_N: horizontal force at the top link's tip.

        Raises:
            ValueError: wrong state length.
        """
        x, xd, th, thd = self._state_split(state)
        _f0, b, f, dflat = self._rhs(x, xd, th, thd, 0.0, ext_pole_force_N)
        rhs = [fi - bi * u_mps2 for fi, bi in zip(f, b, strict=True)]
        thdd = self._solve_d(dflat, rhs)
        return self._pack(xd, float(u_mps2), thd, thdd)

    # --- servo ------------------------------------------------------------------

    def _drive_force(self, a_ref: float, v_ref: float, xd: float) -> float:
        sv = self.servo
        f = self._mtot * a_ref + sv.velocity_gain_Ns_per_m * (v_ref - xd)
        fmax = sv.force_max_N
        return fmax if f > fmax else (-fmax if f < -fmax else f)

    # --- integration -----------------------------------------------------------

    def _make_acc(self) -> Any:
        """The hot-path dynamics, specialised for 1 or 2 links, constants bound
        as closure cells (an attribute lookup per constant would double the cost).

        ``acc(xd, th1, thd1, th2, thd2, f_cart, fp, contact) -> (xdd, thdd1, thdd2)``
        where ``f_cart`` is the drive plus external cart force (friction and the
        tilt are added here) and ``fp`` the tip force; for one link th2/thd2 are
        ignored and thdd2 is 0.
        """
        p = self.plant
        sin, cos, tanh = math.sin, math.cos, math.tanh
        g = p.gravity_mps2
        ca, sa = self._ca, self._sa
        mt = self._mtot
        f_tilt = mt * g * sa
        bc = p.cart_viscous_Ns_per_m
        fc = p.cart_coulomb_N
        ivs = 1.0 / COULOMB_SMOOTHING_MPS
        h1 = self._hj[0]
        gh1 = g * h1
        ln1 = self._lengths[0]
        bj1 = self._bj[0]

        if self.n_links == 1:
            i_d = 1.0 / self._djj[0]

            def acc1(
                xd: float,
                th1: float,
                thd1: float,
                th2: float,
                thd2: float,
                f_cart: float,
                fp: float,
                contact: int,
            ) -> tuple[float, float, float]:
                s1 = sin(th1)
                c1 = cos(th1)
                b1 = -h1 * c1
                f0 = f_cart + fp + f_tilt - bc * xd - fc * tanh(xd * ivs) - h1 * s1 * thd1 * thd1
                f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * thd1 - ln1 * c1 * fp
                xdd = (f0 - b1 * f1 * i_d) / (mt - b1 * b1 * i_d)
                if contact and xdd * contact > 0.0:
                    xdd = 0.0
                return xdd, (f1 - b1 * xdd) * i_d, 0.0

            return acc1

        h2 = self._hj[1]
        gh2 = g * h2
        ln2 = self._lengths[1]
        bj2 = self._bj[1]
        d11, d22 = self._djj
        c12 = self._c12

        def acc2(
            xd: float,
            th1: float,
            thd1: float,
            th2: float,
            thd2: float,
            f_cart: float,
            fp: float,
            contact: int,
        ) -> tuple[float, float, float]:
            s1 = sin(th1)
            c1 = cos(th1)
            s2 = sin(th2)
            c2 = cos(th2)
            d = th1 - th2
            s12 = sin(d)
            d12 = c12 * cos(d)
            b1 = -h1 * c1
            b2 = -h2 * c2
            rel = bj2 * (thd2 - thd1)
            f0 = (
                f_cart
                + fp
                + f_tilt
                - bc * xd
                - fc * tanh(xd * ivs)
                - h1 * s1 * thd1 * thd1
                - h2 * s2 * thd2 * thd2
            )
            f1 = (
                gh1 * (s1 * ca - c1 * sa)
                - bj1 * thd1
                + rel
                - ln1 * c1 * fp
                - c12 * s12 * thd2 * thd2
            )
            f2 = gh2 * (s2 * ca - c2 * sa) - rel - ln2 * c2 * fp + c12 * s12 * thd1 * thd1
            i_det = 1.0 / (d11 * d22 - d12 * d12)
            # y = D^-1 f, z = D^-1 b (explicit 2x2 inverse)
            y1 = (d22 * f1 - d12 * f2) * i_det
            y2 = (d11 * f2 - d12 * f1) * i_det
            z1 = (d22 * b1 - d12 * b2) * i_det
            z2 = (d11 * b2 - d12 * b1) * i_det
            xdd = (f0 - b1 * y1 - b2 * y2) / (mt - b1 * z1 - b2 * z2)
            if contact and xdd * contact > 0.0:
                xdd = 0.0
            return xdd, y1 - z1 * xdd, y2 - z2 * xdd

        return acc2

    def _integrate(
        self,
        n_sub: int,
        setpoint: float,
        velocity_mode: bool,
        fext: float,
        fp: float,
        limit_m: float = math.inf,
    ) -> int:
        """``n_sub`` RK4 sub-steps with the servo references advanced in closed form.

        Stops early after the first sub-step that ends with ``|x| >= limit_m`` (a limit
        switch pressed); returns the number of sub-steps taken.
        """
        acc = self._acc
        h = self._h
        hh = 0.5 * h
        w = h / 6.0
        sv = self.servo
        mt = self._mtot
        kv = sv.velocity_gain_Ns_per_m
        fmax = sv.force_max_N
        amax, vmax = sv.accel_max_mps2, sv.vel_max_mps
        tau, e_half, e_full = self._tau, self._e_half, self._e_full
        stop = self.rail.stop_m
        drive = self._drive
        if velocity_mode:
            sp = min(max(setpoint, -vmax), vmax)
        else:
            sp = min(max(setpoint, -amax), amax)

        x, xd = self._x, self._xd
        th1 = self._th[0]
        thd1 = self._thd[0]
        two = self.n_links == 2
        th2 = self._th[1] if two else 0.0
        thd2 = self._thd[1] if two else 0.0
        a_lag, v_ref, a_eff = self._a_lag, self._v_ref, self._a_eff
        contact = self._contact
        neg_limit = -limit_m
        neg_vmax = -vmax

        done = 0
        while done < n_sub:
            done += 1
            if drive:
                if velocity_mode:
                    dv = min(max(sp - v_ref, -amax * h), amax * h)
                    a0 = am = ae = dv / h
                    v0, vm, ve = v_ref, v_ref + 0.5 * dv, v_ref + dv
                    a_lag_next = ae
                else:
                    # _clamped_ref() at the three RK4 stage times, written out (three
                    # calls per sub-step were a tenth of the integration's cost).
                    if v_ref >= vmax:
                        a0, v0 = (0.0 if a_lag > 0.0 else a_lag), vmax
                    elif v_ref <= neg_vmax:
                        a0, v0 = (0.0 if a_lag < 0.0 else a_lag), neg_vmax
                    else:
                        a0, v0 = a_lag, v_ref
                    da = a_lag - sp
                    am = sp + da * e_half
                    vm = v_ref + sp * hh + da * tau * (1.0 - e_half)
                    if vm >= vmax:
                        am, vm = (0.0 if am > 0.0 else am), vmax
                    elif vm <= neg_vmax:
                        am, vm = (0.0 if am < 0.0 else am), neg_vmax
                    a_lag_next = sp + da * e_full
                    ae = a_lag_next
                    ve = v_ref + sp * h + da * tau * (1.0 - e_full)
                    if ve >= vmax:
                        ae, ve = (0.0 if ae > 0.0 else ae), vmax
                    elif ve <= neg_vmax:
                        ae, ve = (0.0 if ae < 0.0 else ae), neg_vmax
                ff0 = mt * a0 + fext
                ffm = mt * am + fext
                ffe = mt * ae + fext
            else:
                v0 = vm = ve = 0.0
                ff0 = ffm = ffe = fext

            # f_cart = drive force (saturated) + external cart force, per stage
            if drive:
                f = ff0 - fext + kv * (v0 - xd)
                f = fmax if f > fmax else (-fmax if f < -fmax else f)
                fc = f + fext
            else:
                fc = fext
            k1v, k1a, k1b = acc(xd, th1, thd1, th2, thd2, fc, fp, contact)
            k1x, k1t, k1u = xd, thd1, thd2

            k2x = xd + hh * k1v
            k2t = thd1 + hh * k1a
            k2u = thd2 + hh * k1b
            if drive:
                f = ffm - fext + kv * (vm - k2x)
                f = fmax if f > fmax else (-fmax if f < -fmax else f)
                fc = f + fext
            k2v, k2a, k2b = acc(k2x, th1 + hh * k1t, k2t, th2 + hh * k1u, k2u, fc, fp, contact)

            k3x = xd + hh * k2v
            k3t = thd1 + hh * k2a
            k3u = thd2 + hh * k2b
            if drive:
                f = ffm - fext + kv * (vm - k3x)
                f = fmax if f > fmax else (-fmax if f < -fmax else f)
                fc = f + fext
            k3v, k3a, k3b = acc(k3x, th1 + hh * k2t, k3t, th2 + hh * k2u, k3u, fc, fp, contact)

            k4x = xd + h * k3v
            k4t = thd1 + h * k3a
            k4u = thd2 + h * k3b
            if drive:
                f = ffe - fext + kv * (ve - k4x)
                f = fmax if f > fmax else (-fmax if f < -fmax else f)
                fc = f + fext
            k4v, k4a, k4b = acc(k4x, th1 + h * k3t, k4t, th2 + h * k3u, k4u, fc, fp, contact)

            x += w * (k1x + 2.0 * (k2x + k3x) + k4x)
            xd += w * (k1v + 2.0 * (k2v + k3v) + k4v)
            th1 += w * (k1t + 2.0 * (k2t + k3t) + k4t)
            thd1 += w * (k1a + 2.0 * (k2a + k3a) + k4a)
            th2 += w * (k1u + 2.0 * (k2u + k3u) + k4u)
            thd2 += w * (k1b + 2.0 * (k2b + k3b) + k4b)

            if drive:
                a_lag, v_ref, a_eff = a_lag_next, ve, ae
            if contact or x >= stop or x <= -stop:
                self._x, self._xd = x, xd
                self._th = [th1, th2] if two else [th1]
                self._thd = [thd1, thd2] if two else [thd1]
                self._rail()
                x, xd = self._x, self._xd
                thd1 = self._thd[0]
                thd2 = self._thd[1] if two else 0.0
                contact = self._contact
            if not drive:
                v_ref, a_lag, a_eff = xd, 0.0, 0.0
            if x >= limit_m or x <= neg_limit:
                break

        self._x, self._xd = x, xd
        self._th = [th1, th2] if two else [th1]
        self._thd = [thd1, thd2] if two else [thd1]
        self._a_lag, self._v_ref, self._a_eff = a_lag, v_ref, a_eff
        self._contact = contact
        self._n_sub += done
        return done

    def _rail(self) -> None:
        stop = self.rail.stop_m
        x = self._x
        if x >= stop or x <= -stop:
            side = 1 if x > 0.0 else -1
            self._x = side * stop
            if self._xd * side > 0.0:
                self._impact()
            self._xd = 0.0
            self._contact = side
        else:
            self._contact = 0

    def _impact(self) -> None:
        """Plastic impact at a stop: M dq = e_x lambda with xdot+ = 0,
        hence d(thetadot) = D^-1 b xdot (b = -h_j cos theta_j)."""
        xd = self._xd
        _f0, b, _f, dflat = self._rhs(self._x, xd, self._th, self._thd, 0.0, 0.0)
        dthd = self._solve_d(dflat, [bi * xd for bi in b])
        self._thd = [w + d for w, d in zip(self._thd, dthd, strict=True)]
        self._xd = 0.0

    def step(
        self,
        dt_s: float,
        setpoint: float,
        mode: CommandMode | int = CommandMode.ACCELERATION,
        drive_enabled: bool = True,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
    ) -> None:
        """Integrate ``dt_s`` holding the inputs constant.

        Args:
            dt_s: duration, a whole number of RK4 sub-steps (5 ms = 5 at 1 kHz).
            setpoint: servo setpoint, m/s^2 (acceleration mode) or m/s (velocity mode).
            mode: :class:`CommandMode` (or its int value).
            drive_enabled: False leaves the motor free (F = 0, the cart coasts).
            ext_cart_force_N: horizontal disturbance force on the cart.
            ext_pole_force_N: horizontal disturbance force at the top link's tip.

        Raises:
            ValueError: dt_s negative or not a whole number of sub-steps, bad mode,
                non-finite inputs.
        """
        # The card firmware calls this once per 1 ms sub-step, so the checks are kept cheap.
        if dt_s == self._h:
            n = 1
        else:
            n_f = dt_s * self.rk4_hz
            n = round(n_f)
            if n < 0 or abs(n_f - n) > 1e-6:
                raise ValueError(
                    f"dt_s={dt_s!r} is not a whole number of 1/{self.rk4_hz:g} s sub-steps"
                )
        if mode != CommandMode.ACCELERATION and mode != CommandMode.VELOCITY:
            raise ValueError(f"mode must be a CommandMode, got {mode!r}")
        setpoint = float(setpoint)
        fext = float(ext_cart_force_N)
        fp = float(ext_pole_force_N)
        if not (math.isfinite(setpoint) and math.isfinite(fext) and math.isfinite(fp)):
            raise ValueError("setpoint and external forces must be finite")
        self._drive = bool(drive_enabled)
        self._integrate(n, setpoint, mode == CommandMode.VELOCITY, fext, fp)

    def step_substeps(
        self,
        n_sub: int,
        setpoint: float,
        mode: CommandMode | int = CommandMode.ACCELERATION,
        drive_enabled: bool = True,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
        *,
        stop_at_limit: bool = False,
    ) -> int:
        """Integrate ``n_sub`` RK4 sub-steps (``n_sub / rk4_hz`` s) holding the inputs constant.

        The same integration as :meth:`step` (and the same result, to the bit, as
        ``n_sub`` calls of ``step(1 / rk4_hz, ...)``), in one call: the card firmware
        advances a whole control period at once, and per-call overhead was most of the
        cost of a 1 ms sub-step.

        Args:
            n_sub: number of sub-steps, >= 0.
            setpoint, mode, drive_enabled, ext_cart_force_N, ext_pole_force_N: as for
                :meth:`step`.
            stop_at_limit: stop after the first sub-step that ends with a limit switch
                pressed (``limit_switches()`` true), as a card that checks its switches
                every sub-step would see it.

        Returns:
            The number of sub-steps taken: ``n_sub``, or fewer if ``stop_at_limit`` stopped
            it early.

        Raises:
            ValueError: ``n_sub`` negative or not an int, bad mode, non-finite inputs.
        """
        if isinstance(n_sub, bool) or not isinstance(n_sub, int) or n_sub < 0:
            raise ValueError(f"n_sub must be an int >= 0, got {n_sub!r}")
        if mode != CommandMode.ACCELERATION and mode != CommandMode.VELOCITY:
            raise ValueError(f"mode must be a CommandMode, got {mode!r}")
        setpoint = float(setpoint)
        fext = float(ext_cart_force_N)
        fp = float(ext_pole_force_N)
        if not (math.isfinite(setpoint) and math.isfinite(fext) and math.isfinite(fp)):
            raise ValueError("setpoint and external forces must be finite")
        self._drive = bool(drive_enabled)
        if n_sub == 0:
            return 0
        limit_m = self.rail.limit_switch_m if stop_at_limit else math.inf
        return self._integrate(n_sub, setpoint, mode == CommandMode.VELOCITY, fext, fp, limit_m)

    # --- state access ----------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulation time, s."""
        return self._n_sub * self._h

    def state(self) -> tuple[float, ...]:
        """The mechanical state in the paper ordering ``[x, xdot, theta1, theta1dot, ...]``."""
        return self._pack(self._x, self._xd, list(self._th), list(self._thd))

    def set_state(
        self,
        x: float,
        xdot: float,
        thetas: Sequence[float],
        thetadots: Sequence[float],
    ) -> None:
        """Place the rig (m, m/s, rad, rad/s; absolute angles, lower link first).

        The servo references are reset to the new state (v_ref = xdot, no
        acceleration). Time is not changed.

        Raises:
            ValueError: wrong number of angles, non-finite values, or x beyond a stop.
        """
        n = self.n_links
        if len(thetas) != n or len(thetadots) != n:
            raise ValueError(f"need {n} angle(s) and {n} rate(s)")
        values = [float(x), float(xdot), *map(float, thetas), *map(float, thetadots)]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("state must be finite")
        if abs(values[0]) > self.rail.stop_m:
            raise ValueError(f"x={values[0]} m is beyond the end stops (+-{self.rail.stop_m} m)")
        self._x, self._xd = values[0], values[1]
        self._th = values[2 : 2 + n]
        self._thd = values[2 + n :]
        self._v_ref = self._xd
        self._a_lag = 0.0
        self._a_eff = 0.0
        stop = self.rail.stop_m
        self._contact = 1 if self._x >= stop else (-1 if self._x <= -stop else 0)

    def at_stop(self) -> int:
        """-1 / +1 when the cart rests at the -/+ end stop, else 0."""
        return self._contact

    def limit_switches(self) -> tuple[bool, bool]:
        """``(limit_min, limit_max)``: ``x <= -limit_switch_m`` / ``x >= limit_switch_m``."""
        lim = self.rail.limit_switch_m
        return self._x <= -lim, self._x >= lim

    def truth(self) -> Truth:
        """The ground truth now."""
        lmin, lmax = self.limit_switches()
        return Truth(
            t_s=self.t_s,
            x_m=self._x,
            xdot_mps=self._xd,
            theta_rad=tuple(self._th),
            thetadot_radps=tuple(self._thd),
            cart_force_N=(
                self._drive_force(self._a_eff, self._v_ref, self._xd) if self._drive else 0.0
            ),
            a_ref_mps2=self._a_eff,
            drive_enabled=self._drive,
            at_stop=self._contact,
            limit_min=lmin,
            limit_max=lmax,
            v_ref_mps=self._v_ref,
        )

    def energy_j(self) -> float:
        """Total mechanical energy, J: kinetic + potential, potential zero with
        the cart at x = 0 and every centre of mass at pivot height."""
        p = self.plant
        g = p.gravity_mps2
        ca, sa = self._ca, self._sa
        xd = self._xd
        ke = 0.5 * p.cart_mass_kg * xd * xd
        pe = -p.cart_mass_kg * g * sa * self._x
        # Walk up the chain: position/velocity of each joint, then of each COM.
        jx, jy, jvx, jvy = self._x, 0.0, xd, 0.0
        for link, th, w in zip(p.links, self._th, self._thd, strict=True):
            s, c = math.sin(th), math.cos(th)
            gx = jx - link.com_m * s
            gy = jy + link.com_m * c
            gvx = jvx - link.com_m * c * w
            gvy = jvy - link.com_m * s * w
            ke += 0.5 * link.mass_kg * (gvx * gvx + gvy * gvy) + 0.5 * link.inertia_kgm2 * w * w
            pe += link.mass_kg * g * (ca * gy - sa * gx)
            jx -= link.length_m * s
            jy += link.length_m * c
            jvx -= link.length_m * c * w
            jvy -= link.length_m * s * w
        return ke + pe

    # --- encoders ----------------------------------------------------------------

    def encoder_counts(self, rng: np.random.Generator | None = None) -> tuple[int, int, int, int]:
        """Raw counts of the 4 card axes, as latched now.

        Axis 0 = x * counts_per_m, axis 1 = theta1 * counts_per_rad, axis 2 =
        theta2 (double rig) else 0, axis 3 = 0. Quantised with floor from the
        unwrapped positions, plus each axis' ``offset_counts`` and Gaussian noise
        of ``noise_counts`` (drawn from ``rng``, before quantisation), wrapped to
        signed 32 bits.

        Raises:
            ValueError: noise configured but no ``rng`` given.
        """
        positions = [self._x, *self._th]
        counts = [0, 0, 0, 0]
        for axis, enc in enumerate(self.encoders):
            if axis >= len(positions):
                break
            value = positions[axis] * enc.counts_per_unit
            if enc.noise_counts > 0.0:
                if rng is None:
                    raise ValueError("encoder noise is configured: pass a numpy Generator")
                value += enc.noise_counts * float(rng.standard_normal())
            counts[axis] = wrap_int32(math.floor(value) + enc.offset_counts)
        return counts[0], counts[1], counts[2], counts[3]


class SinglePendulum(CartPendulum):
    """A :class:`CartPendulum` that insists on exactly one link."""

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        if plant.n_links != 1:
            raise ValueError(f"SinglePendulum needs 1 link, got {plant.n_links}")
        super().__init__(plant, servo, rail, encoders, rk4_hz)


class DoublePendulum(CartPendulum):
    """A :class:`CartPendulum` that insists on exactly two links."""

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        if plant.n_links != 2:
            raise ValueError(f"DoublePendulum needs 2 links, got {plant.n_links}")
        super().__init__(plant, servo, rail, encoders, rk4_hz)
