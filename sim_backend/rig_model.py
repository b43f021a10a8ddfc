"""Equations of motion of the cart with one or two pendulum links: :class:`RigModel`.

The mechanics only (no servo, no rail, no state): :class:`sim_backend.physics.CartPendulum`
integrates them with the card's cart servo and the end stops.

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

The hot path (:meth:`RigModel.make_acc`) is specialised for one and for two links, its
constants (:attr:`RigModel.constants`) bound as closure cells; the integrators of
:class:`sim_backend.physics.CartPendulum` write its expressions out per RK4 stage (tests
hold them to it bit for bit). :meth:`RigModel.rhs` is the slow generic form of the same
equations (impacts, the accel-driven derivative) and the tests check that they agree.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple, TypeAlias

from sim_backend.params import PlantParams

__all__ = [
    "COULOMB_SMOOTHING_MPS",
    "AccConstants",
    "AccFn",
    "RigModel",
    "pack_state",
]

COULOMB_SMOOTHING_MPS = 1e-3
"""Coulomb friction is ``Fc * tanh(xdot / COULOMB_SMOOTHING_MPS)``: a sign()
would make the ODE discontinuous at rest and RK4 would chatter."""

AccFn: TypeAlias = Callable[
    [float, float, float, float, float, float, float, int], tuple[float, float, float]
]
"""``acc(xd, th1, thd1, th2, thd2, f_cart, fp, contact) -> (xdd, thdd1, thdd2)``, see
:meth:`RigModel.make_acc`."""


class AccConstants(NamedTuple):
    """The constants of the hot-path dynamics (:meth:`RigModel.make_acc`), computed once.

    One source for every copy of the hot-path expressions (``make_acc`` and the
    integrators of :class:`sim_backend.physics.CartPendulum` that write them out), so
    that each copy multiplies by the very same float. The ``*2`` fields and ``d1122`` are
    0.0 for one link.
    """

    mt: float
    """Total mass, kg."""
    f_tilt: float
    """The tilt's pull on the whole rig, ``M_tot g sin(alpha)``, N."""
    ca: float
    """``cos(alpha)``."""
    sa: float
    """``sin(alpha)``."""
    bc: float
    """Cart viscous friction, N s/m."""
    fc: float
    """Cart Coulomb friction, N."""
    ivs: float
    """``1 / COULOMB_SMOOTHING_MPS``, s/m."""
    h1: float
    """``h_1``, kg m."""
    gh1: float
    """``g h_1``."""
    ln1: float
    """Length of link 1, m."""
    bj1: float
    """Joint 1 viscous friction, N m s/rad."""
    i_d: float
    """``1 / D`` of one link (0.0 for two)."""
    h2: float
    gh2: float
    ln2: float
    bj2: float
    d11: float
    """``M_11`` (two links; 0.0 for one)."""
    d22: float
    """``M_22``."""
    d1122: float
    """``d11 * d22``, the constant product in the 2x2 determinant."""
    c12: float
    """``L_1 h_2``: ``M_12 = c12 cos(theta1 - theta2)``."""


def pack_state(
    xd: float, xdd: float, thd: Sequence[float], thdd: Sequence[float]
) -> tuple[float, ...]:
    """Interleave cart and link values in the paper ordering: ``(xd, xdd, thd1, thdd1, ...)``
    (also a state: ``pack_state(x, xdot, thetas, thetadots)``)."""
    out = [xd, xdd]
    for w, a in zip(thd, thdd, strict=True):
        out += [w, a]
    return tuple(out)


class RigModel:
    """The nonlinear dynamics of a cart with 1 or 2 rigid links (see the module docstring).

    Immutable after construction; every method is a pure function of its arguments.

    Args:
        plant: the true plant parameters.

    Raises:
        ValueError: not 1 or 2 links.
    """

    def __init__(self, plant: PlantParams) -> None:
        if plant.n_links not in (1, 2):
            raise ValueError(f"1 or 2 links supported, got {plant.n_links}")
        self.plant = plant
        self.n_links = plant.n_links
        p = plant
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
        g = p.gravity_mps2
        two = n == 2
        self.constants = AccConstants(
            mt=self._mtot,
            f_tilt=self._mtot * g * self._sa,
            ca=self._ca,
            sa=self._sa,
            bc=p.cart_viscous_Ns_per_m,
            fc=p.cart_coulomb_N,
            ivs=1.0 / COULOMB_SMOOTHING_MPS,
            h1=self._hj[0],
            gh1=g * self._hj[0],
            ln1=self._lengths[0],
            bj1=self._bj[0],
            i_d=0.0 if two else 1.0 / self._djj[0],
            h2=self._hj[1] if two else 0.0,
            gh2=g * self._hj[1] if two else 0.0,
            ln2=self._lengths[1] if two else 0.0,
            bj2=self._bj[1] if two else 0.0,
            d11=self._djj[0] if two else 0.0,
            d22=self._djj[1] if two else 0.0,
            d1122=self._djj[0] * self._djj[1] if two else 0.0,
            c12=self._c12,
        )
        """The hot path's constants (:class:`AccConstants`)."""
        self.acc: AccFn = self.make_acc()
        """The hot-path dynamics (:meth:`make_acc`)."""

    # --- generic form (slow path) ---------------------------------------------

    def rhs(
        self,
        x: float,
        xd: float,
        th: Sequence[float],
        thd: Sequence[float],
        fx: float,
        fp: float,
        torques: Sequence[float] = (),
    ) -> tuple[float, list[float], list[float], list[float]]:
        """Mass-matrix blocks and right-hand side at a state (slow generic path).

        Returns ``(f0, b, f, Dflat)`` with ``M = [[M_tot, b^T], [b, D]]``,
        ``M qdd = [f0, f]``, where ``fx`` is every horizontal cart force except
        the tip force ``fp``; D is returned row-major. ``torques`` (N m, one per link or
        none) are external torques on the links that react on the ground (a hand), so
        with absolute angles they add to the links' generalised forces only.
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
        for j, tau in enumerate(torques):
            f[j] += tau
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
    def solve_d(dflat: list[float], v: list[float]) -> list[float]:
        """``D^-1 v`` for the link block ``D`` of the mass matrix (row-major, 1x1 or 2x2)."""
        if len(v) == 1:
            return [v[0] / dflat[0]]
        d11, d12, _, d22 = dflat
        det = d11 * d22 - d12 * d12
        return [(d22 * v[0] - d12 * v[1]) / det, (d11 * v[1] - d12 * v[0]) / det]

    def split_state(self, state: Sequence[float]) -> tuple[float, float, list[float], list[float]]:
        """``(x, xdot, thetas, thetadots)`` of a paper-ordered state.

        Raises:
            ValueError: wrong state length.
        """
        n = self.n_links
        if len(state) != 2 + 2 * n:
            raise ValueError(f"state must have {2 + 2 * n} entries, got {len(state)}")
        st = [float(v) for v in state]
        return st[0], st[1], st[2::2], st[3::2]

    def force_derivative(
        self,
        state: Sequence[float],
        force_N: float,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
        link_torques_Nm: Sequence[float] = (),
    ) -> tuple[float, ...]:
        """Time derivative of ``state`` (paper ordering) with a given drive force.

        The full nonlinear dynamics with friction, tilt and external forces, no
        servo and no rail (the end stops are not modelled here). This is the
        same code that :meth:`sim_backend.physics.CartPendulum.step` integrates.

        Args:
            state: ``[x, xdot, theta1, theta1dot(, theta2, theta2dot)]`` (m, m/s, rad, rad/s).
            force_N: horizontal drive force on the cart.
            ext_cart_force_N: extra horizontal force on the cart.
            ext_pole_force_N: horizontal force at the top link's tip.
            link_torques_Nm: external torques on the links, reacting on the ground
                (:meth:`make_acc`), one per link, or none.

        Returns:
            ``d state / dt`` in the same ordering.

        Raises:
            ValueError: wrong state length, or not one torque per link.
        """
        _x, xd, th, thd = self.split_state(state)
        two = self.n_links == 2
        acc = self.acc
        if link_torques_Nm:
            if len(link_torques_Nm) != self.n_links:
                raise ValueError(f"need {self.n_links} link torque(s), got {len(link_torques_Nm)}")
            acc = self.make_acc([float(t) for t in link_torques_Nm] + [0.0])
        xdd, thdd1, thdd2 = acc(
            xd,
            th[0],
            thd[0],
            th[1] if two else 0.0,
            thd[1] if two else 0.0,
            float(force_N) + float(ext_cart_force_N),
            float(ext_pole_force_N),
            0,
        )
        return pack_state(xd, xdd, thd, [thdd1, thdd2] if two else [thdd1])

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
        x, xd, th, thd = self.split_state(state)
        _f0, b, f, dflat = self.rhs(x, xd, th, thd, 0.0, ext_pole_force_N)
        rhs = [fi - bi * u_mps2 for fi, bi in zip(f, b, strict=True)]
        thdd = self.solve_d(dflat, rhs)
        return pack_state(xd, float(u_mps2), thd, thdd)

    def impact_rate_jump(
        self, x: float, xd: float, th: Sequence[float], thd: Sequence[float]
    ) -> list[float]:
        """The jump of the link rates in a perfectly plastic impact of the cart that stops it
        (``M dq = e_x lambda`` with ``xdot+ = 0``, hence ``d(thetadot) = D^-1 b xdot``,
        ``b = -h_j cos theta_j``); rad/s per link."""
        _f0, b, _f, dflat = self.rhs(x, xd, th, thd, 0.0, 0.0)
        return self.solve_d(dflat, [bi * xd for bi in b])

    # --- hot path ---------------------------------------------------------------

    def make_acc(self, torques: list[float] | None = None) -> AccFn:
        """The hot-path dynamics, specialised for 1 or 2 links, constants bound
        as closure cells (an attribute lookup per constant would double the cost).

        ``acc(xd, th1, thd1, th2, thd2, f_cart, fp, contact) -> (xdd, thdd1, thdd2)``
        where ``f_cart`` is the drive plus external cart force (friction and the
        tilt are added here) and ``fp`` the tip force; for one link th2/thd2 are
        ignored and thdd2 is 0.

        ``torques``: a list ``[tau1, tau2]`` (N m) the returned function reads at every
        call, external torques on the links that react on the ground (an operator's
        hand), so the caller changes them between calls without building a new
        function. None (the default, and :attr:`acc`): no such torques, and none of
        their cost.
        """
        if torques is not None:
            return self._make_acc_torques(torques)
        sin, cos, tanh = math.sin, math.cos, math.tanh
        k = self.constants
        mt, f_tilt, ca, sa, bc, fc, ivs = k.mt, k.f_tilt, k.ca, k.sa, k.bc, k.fc, k.ivs
        h1, gh1, ln1, bj1 = k.h1, k.gh1, k.ln1, k.bj1

        if self.n_links == 1:
            i_d = k.i_d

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

        h2, gh2, ln2, bj2 = k.h2, k.gh2, k.ln2, k.bj2
        d11, d22, d1122, c12 = k.d11, k.d22, k.d1122, k.c12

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
            i_det = 1.0 / (d1122 - d12 * d12)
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

    def _make_acc_torques(self, tq: list[float]) -> AccFn:
        """:meth:`make_acc` with the link torques ``tq[0]``, ``tq[1]`` added to the links'
        generalised forces: the equations are linear in the generalised forces at a
        given state, so the torques' share is superposed on the default function's
        solution (without contact; the end-stop clamp is applied to the sum)."""
        if len(tq) < 2:
            raise ValueError(f"torques must be a list [tau1, tau2], got {tq!r}")
        base = self.make_acc()
        cos = math.cos
        mt = self._mtot
        if self.n_links == 1:
            h1 = self._hj[0]
            i_d = 1.0 / self._djj[0]

            def acc1t(
                xd: float,
                th1: float,
                thd1: float,
                th2: float,
                thd2: float,
                f_cart: float,
                fp: float,
                contact: int,
            ) -> tuple[float, float, float]:
                # M [xdd, thdd] = f + [0, tau]: by the Schur complement on the cart row,
                # the torque adds -b1 tau / D to the cart's effective force.
                xdd0, thdd0, _ = base(xd, th1, thd1, th2, thd2, f_cart, fp, 0)
                tau = tq[0]
                b1 = -h1 * cos(th1)
                dx = -b1 * tau * i_d / (mt - b1 * b1 * i_d)
                xdd = xdd0 + dx
                if contact and xdd * contact > 0.0:
                    xdd = 0.0
                # thdd = (f1 + tau - b1 xdd) / D, and thdd0 = (f1 - b1 xdd0) / D
                return xdd, thdd0 + (tau - b1 * (xdd - xdd0)) * i_d, 0.0

            return acc1t

        h1, h2 = self._hj
        d11, d22 = self._djj
        c12 = self._c12

        def acc2t(
            xd: float,
            th1: float,
            thd1: float,
            th2: float,
            thd2: float,
            f_cart: float,
            fp: float,
            contact: int,
        ) -> tuple[float, float, float]:
            xdd0, a1, a2 = base(xd, th1, thd1, th2, thd2, f_cart, fp, 0)
            t1, t2 = tq[0], tq[1]
            b1 = -h1 * cos(th1)
            b2 = -h2 * cos(th2)
            d12 = c12 * cos(th1 - th2)
            i_det = 1.0 / (d11 * d22 - d12 * d12)
            # y = D^-1 tau, z = D^-1 b: the torque's share, superposed on the base solution
            y1 = (d22 * t1 - d12 * t2) * i_det
            y2 = (d11 * t2 - d12 * t1) * i_det
            z1 = (d22 * b1 - d12 * b2) * i_det
            z2 = (d11 * b2 - d12 * b1) * i_det
            dx = -(b1 * y1 + b2 * y2) / (mt - b1 * z1 - b2 * z2)
            xdd = xdd0 + dx
            if contact and xdd * contact > 0.0:
                xdd = 0.0
            ddx = xdd - xdd0
            return xdd, a1 + y1 - z1 * ddx, a2 + y2 - z2 * ddx

        return acc2t

    # --- energy -----------------------------------------------------------------

    def energy_j(
        self, x: float, xd: float, thetas: Sequence[float], thetadots: Sequence[float]
    ) -> float:
        """Total mechanical energy, J, at a state (m, m/s, rad, rad/s): kinetic + potential,
        potential zero with the cart at x = 0 and every centre of mass at pivot height."""
        p = self.plant
        g = p.gravity_mps2
        ca, sa = self._ca, self._sa
        ke = 0.5 * p.cart_mass_kg * xd * xd
        pe = -p.cart_mass_kg * g * sa * x
        # Walk up the chain: position/velocity of each joint, then of each COM.
        jx, jy, jvx, jvy = x, 0.0, xd, 0.0
        for link, th, w in zip(p.links, thetas, thetadots, strict=True):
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
