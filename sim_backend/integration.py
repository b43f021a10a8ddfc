"""The RK4 integration of the simulated rig under the card's servo: :class:`RigIntegrator`.

:class:`sim_backend.physics.CartPendulum` (which owns the state, the parameters and the
public API; the model is described there) takes its integration loops from here.

A run of sub-steps is computed in two passes. The servo references follow the setpoint
alone, whatever the plant does, so :meth:`RigIntegrator._servo_refs` takes them first
for every sub-step; then one of three loops integrates the mechanics under them, checking
the rail after each sub-step. The three compute the same floats in the same order:
:meth:`RigIntegrator._integrate_with` calls a dynamics function per RK4 stage (any
``acc``: the link torques' variant) and is the reference the tests hold the other two to,
bit for bit; :meth:`RigIntegrator._integrate_1` and :meth:`RigIntegrator._integrate_2`
have :meth:`sim_backend.rig_model.RigModel.make_acc`'s expressions for one and for two
links written out in each stage (the calls, four per sub-step, were ~15 % of a one-link
run; one link also skips the second link's arithmetic).
"""

from __future__ import annotations

import math
from typing import TypeAlias

from sim_backend.params import RailParams, ServoParams
from sim_backend.rig_model import AccFn, RigModel

__all__ = ["COAST", "RigIntegrator", "ServoRefs"]

ServoRefs: TypeAlias = tuple[float, float, float, float, float, float, float, float]
"""One sub-step's servo references, ``(g0, gm, ge, v0, vm, ve, a_lag, a_eff)``: see
:meth:`RigIntegrator._servo_refs` (a plain tuple: one is built per sub-step)."""

COAST: ServoRefs = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
"""The references of a sub-step with the drive disabled (the loops do not read them)."""


class RigIntegrator:
    """The integration loops of :class:`sim_backend.physics.CartPendulum` (its base class).

    They read and write the state and parameters below, which CartPendulum sets, and
    call its :meth:`_rail` after a sub-step that reaches or leaves an end stop.
    """

    servo: ServoParams
    rail: RailParams
    model: RigModel
    n_links: int
    _h: float
    _mtot: float
    _tau: float
    _e_half: float
    _e_full: float
    _x: float
    _xd: float
    _th: list[float]
    _thd: list[float]
    _a_lag: float
    _v_ref: float
    _contact: int

    def _rail(self) -> None:
        """Clamp the cart at an end stop it reached (an impact), or note it left one."""
        raise NotImplementedError

    def _servo_refs(
        self, n_sub: int, setpoint: float, velocity_mode: bool, fext: float
    ) -> list[ServoRefs]:
        """The servo references of ``n_sub`` sub-steps with the drive enabled, each
        ``(g0, gm, ge, v0, vm, ve, a_lag, a_eff)``: the feed-forward force ``M_tot a_ref`` at
        the three RK4 stage times (start, middle, end; N), the velocity reference there
        (m/s), the lag filter's state and the effective acceleration reference at the end
        (m/s^2). The references advance in closed form (exact for the lag and the rate
        limiter); the feed-forward is rounded as ``(M_tot a + F_ext) - F_ext``, the way the
        drive force has always been summed."""
        h = self._h
        hh = 0.5 * h
        sv = self.servo
        mt = self._mtot
        amax, vmax = sv.accel_max_mps2, sv.vel_max_mps
        tau, e_half, e_full = self._tau, self._e_half, self._e_full
        neg_vmax = -vmax
        a_lag, v_ref = self._a_lag, self._v_ref
        # Products of constants, hoisted (each is the very float the expressions below
        # used to compute per sub-step).
        dv_min, dv_max = -amax * h, amax * h
        rise_half, rise_full = 1.0 - e_half, 1.0 - e_full  # the lag's step response
        refs: list[ServoRefs] = []
        append = refs.append
        if velocity_mode:
            sp = min(max(setpoint, -vmax), vmax)
            for _ in range(n_sub):
                dv = min(max(sp - v_ref, dv_min), dv_max)
                a = dv / h
                ff = mt * a + fext - fext
                v_end = v_ref + dv
                append((ff, ff, ff, v_ref, v_ref + 0.5 * dv, v_end, a, a))
                a_lag, v_ref = a, v_end
            return refs
        sp = min(max(setpoint, -amax), amax)
        sp_hh, sp_h = sp * hh, sp * h
        for _ in range(n_sub):
            # The velocity reference clamped to +-vmax (the acceleration reference is 0
            # while at the limit and pushing outwards) at the three stage times.
            if v_ref >= vmax:
                a0, v0 = (0.0 if a_lag > 0.0 else a_lag), vmax
            elif v_ref <= neg_vmax:
                a0, v0 = (0.0 if a_lag < 0.0 else a_lag), neg_vmax
            else:
                a0, v0 = a_lag, v_ref
            da = a_lag - sp
            am = sp + da * e_half
            vm = v_ref + sp_hh + da * tau * rise_half
            if vm >= vmax:
                am, vm = (0.0 if am > 0.0 else am), vmax
            elif vm <= neg_vmax:
                am, vm = (0.0 if am < 0.0 else am), neg_vmax
            a_lag = sp + da * e_full
            ae = a_lag
            ve = v_ref + sp_h + da * tau * rise_full
            if ve >= vmax:
                ae, ve = (0.0 if ae > 0.0 else ae), vmax
            elif ve <= neg_vmax:
                ae, ve = (0.0 if ae < 0.0 else ae), neg_vmax
            append(
                (
                    mt * a0 + fext - fext,
                    mt * am + fext - fext,
                    mt * ae + fext - fext,
                    v0,
                    vm,
                    ve,
                    a_lag,
                    ae,
                )
            )
            v_ref = ve
        return refs

    def _integrate_with(
        self,
        acc: AccFn,
        refs: list[ServoRefs],
        drive: bool,
        fext: float,
        fp: float,
        limit_m: float,
    ) -> int:
        """The mechanics of one sub-step per entry of ``refs`` (the servo references,
        :meth:`_servo_refs`; ignored with the drive disabled) under the dynamics ``acc``,
        the rail checked after each; returns the sub-steps taken."""
        h = self._h
        hh = 0.5 * h
        w = h / 6.0
        sv = self.servo
        kv = sv.velocity_gain_Ns_per_m
        fmax = sv.force_max_N
        stop = self.rail.stop_m
        # Negated constants, hoisted: -c * y is (-c) * y, the same float.
        neg_fmax, neg_stop = -fmax, -stop
        x, xd = self._x, self._xd
        th1 = self._th[0]
        thd1 = self._thd[0]
        two = self.n_links == 2
        th2 = self._th[1] if two else 0.0
        thd2 = self._thd[1] if two else 0.0
        contact = self._contact
        neg_limit = -limit_m
        fc = fext  # drive disabled: the cart force is the external force alone

        done = 0
        for g0, gm, ge, v0, vm, ve, _a_lag, _a_eff in refs:
            done += 1
            # Per stage: the drive force (saturated) plus the external cart force.
            if drive:
                f = g0 + kv * (v0 - xd)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            k1v, k1a, k1b = acc(xd, th1, thd1, th2, thd2, fc, fp, contact)

            k2x = xd + hh * k1v
            k2t = thd1 + hh * k1a
            k2u = thd2 + hh * k1b
            if drive:
                f = gm + kv * (vm - k2x)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            k2v, k2a, k2b = acc(k2x, th1 + hh * thd1, k2t, th2 + hh * thd2, k2u, fc, fp, contact)

            k3x = xd + hh * k2v
            k3t = thd1 + hh * k2a
            k3u = thd2 + hh * k2b
            if drive:
                f = gm + kv * (vm - k3x)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            k3v, k3a, k3b = acc(k3x, th1 + hh * k2t, k3t, th2 + hh * k2u, k3u, fc, fp, contact)

            k4x = xd + h * k3v
            k4t = thd1 + h * k3a
            k4u = thd2 + h * k3b
            if drive:
                f = ge + kv * (ve - k4x)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            k4v, k4a, k4b = acc(k4x, th1 + h * k3t, k4t, th2 + h * k3u, k4u, fc, fp, contact)

            x += w * (xd + 2.0 * (k2x + k3x) + k4x)
            xd += w * (k1v + 2.0 * (k2v + k3v) + k4v)
            th1 += w * (thd1 + 2.0 * (k2t + k3t) + k4t)
            thd1 += w * (k1a + 2.0 * (k2a + k3a) + k4a)
            th2 += w * (thd2 + 2.0 * (k2u + k3u) + k4u)
            thd2 += w * (k1b + 2.0 * (k2b + k3b) + k4b)

            if contact or x >= stop or x <= neg_stop:
                self._x, self._xd = x, xd
                self._th = [th1, th2] if two else [th1]
                self._thd = [thd1, thd2] if two else [thd1]
                self._rail()
                x, xd = self._x, self._xd
                thd1 = self._thd[0]
                thd2 = self._thd[1] if two else 0.0
                contact = self._contact
            if x >= limit_m or x <= neg_limit:
                break

        self._x, self._xd = x, xd
        self._th = [th1, th2] if two else [th1]
        self._thd = [thd1, thd2] if two else [thd1]
        self._contact = contact
        return done

    def _integrate_1(
        self, refs: list[ServoRefs], drive: bool, fext: float, fp: float, limit_m: float
    ) -> int:
        """:meth:`_integrate_with` for one link, ``RigModel.make_acc``'s ``acc1`` written
        out in each stage: the same expressions in the same order, on the stage's cart rate
        ``v``, angle ``p1`` and rate ``w1``."""
        h = self._h
        hh = 0.5 * h
        w = h / 6.0
        sv = self.servo
        kv = sv.velocity_gain_Ns_per_m
        fmax = sv.force_max_N
        stop = self.rail.stop_m
        # Negated constants, hoisted: -c * y is (-c) * y, the same float.
        neg_fmax, neg_stop = -fmax, -stop
        sin, cos, tanh = math.sin, math.cos, math.tanh
        k = self.model.constants
        mt, f_tilt, ca, sa, bc, fcoul, ivs = k.mt, k.f_tilt, k.ca, k.sa, k.bc, k.fc, k.ivs
        h1, gh1, ln1, bj1, i_d = k.h1, k.gh1, k.ln1, k.bj1, k.i_d
        neg_h1 = -h1
        x, xd = self._x, self._xd
        th1 = self._th[0]
        thd1 = self._thd[0]
        contact = self._contact
        neg_limit = -limit_m
        fc = fext  # drive disabled: the cart force is the external force alone

        done = 0
        for g0, gm, ge, v0, vm, ve, _a_lag, _a_eff in refs:
            done += 1
            v, p1, w1 = xd, th1, thd1
            if drive:
                f = g0 + kv * (v0 - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            b1 = neg_h1 * c1
            f0 = fc + fp + f_tilt - bc * v - fcoul * tanh(v * ivs) - h1 * s1 * w1 * w1
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 - ln1 * c1 * fp
            k1v = (f0 - b1 * f1 * i_d) / (mt - b1 * b1 * i_d)
            if contact and k1v * contact > 0.0:
                k1v = 0.0
            k1a = (f1 - b1 * k1v) * i_d

            k2x = v = xd + hh * k1v
            p1 = th1 + hh * thd1
            k2t = w1 = thd1 + hh * k1a
            if drive:
                f = gm + kv * (vm - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            b1 = neg_h1 * c1
            f0 = fc + fp + f_tilt - bc * v - fcoul * tanh(v * ivs) - h1 * s1 * w1 * w1
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 - ln1 * c1 * fp
            k2v = (f0 - b1 * f1 * i_d) / (mt - b1 * b1 * i_d)
            if contact and k2v * contact > 0.0:
                k2v = 0.0
            k2a = (f1 - b1 * k2v) * i_d

            k3x = v = xd + hh * k2v
            p1 = th1 + hh * k2t
            k3t = w1 = thd1 + hh * k2a
            if drive:
                f = gm + kv * (vm - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            b1 = neg_h1 * c1
            f0 = fc + fp + f_tilt - bc * v - fcoul * tanh(v * ivs) - h1 * s1 * w1 * w1
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 - ln1 * c1 * fp
            k3v = (f0 - b1 * f1 * i_d) / (mt - b1 * b1 * i_d)
            if contact and k3v * contact > 0.0:
                k3v = 0.0
            k3a = (f1 - b1 * k3v) * i_d

            k4x = v = xd + h * k3v
            p1 = th1 + h * k3t
            k4t = w1 = thd1 + h * k3a
            if drive:
                f = ge + kv * (ve - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            b1 = neg_h1 * c1
            f0 = fc + fp + f_tilt - bc * v - fcoul * tanh(v * ivs) - h1 * s1 * w1 * w1
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 - ln1 * c1 * fp
            k4v = (f0 - b1 * f1 * i_d) / (mt - b1 * b1 * i_d)
            if contact and k4v * contact > 0.0:
                k4v = 0.0
            k4a = (f1 - b1 * k4v) * i_d

            x += w * (xd + 2.0 * (k2x + k3x) + k4x)
            xd += w * (k1v + 2.0 * (k2v + k3v) + k4v)
            th1 += w * (thd1 + 2.0 * (k2t + k3t) + k4t)
            thd1 += w * (k1a + 2.0 * (k2a + k3a) + k4a)

            if contact or x >= stop or x <= neg_stop:
                self._x, self._xd = x, xd
                self._th = [th1]
                self._thd = [thd1]
                self._rail()
                x, xd = self._x, self._xd
                thd1 = self._thd[0]
                contact = self._contact
            if x >= limit_m or x <= neg_limit:
                break

        self._x, self._xd = x, xd
        self._th = [th1]
        self._thd = [thd1]
        self._contact = contact
        return done

    def _integrate_2(
        self, refs: list[ServoRefs], drive: bool, fext: float, fp: float, limit_m: float
    ) -> int:
        """:meth:`_integrate_with` for two links, ``RigModel.make_acc``'s ``acc2`` written
        out in each stage: the same expressions in the same order, on the stage's cart rate
        ``v``, angles ``p1``, ``p2`` and rates ``w1``, ``w2``."""
        h = self._h
        hh = 0.5 * h
        w = h / 6.0
        sv = self.servo
        kv = sv.velocity_gain_Ns_per_m
        fmax = sv.force_max_N
        stop = self.rail.stop_m
        # Negated constants, hoisted: -c * y is (-c) * y, the same float.
        neg_fmax, neg_stop = -fmax, -stop
        sin, cos, tanh = math.sin, math.cos, math.tanh
        k = self.model.constants
        mt, f_tilt, ca, sa, bc, fcoul, ivs = k.mt, k.f_tilt, k.ca, k.sa, k.bc, k.fc, k.ivs
        h1, gh1, ln1, bj1 = k.h1, k.gh1, k.ln1, k.bj1
        h2, gh2, ln2, bj2 = k.h2, k.gh2, k.ln2, k.bj2
        d11, d22, d1122, c12 = k.d11, k.d22, k.d1122, k.c12
        neg_h1, neg_h2 = -h1, -h2
        x, xd = self._x, self._xd
        th1, th2 = self._th
        thd1, thd2 = self._thd
        contact = self._contact
        neg_limit = -limit_m
        fc = fext  # drive disabled: the cart force is the external force alone

        done = 0
        for g0, gm, ge, v0, vm, ve, _a_lag, _a_eff in refs:
            done += 1
            v, p1, w1, p2, w2 = xd, th1, thd1, th2, thd2
            if drive:
                f = g0 + kv * (v0 - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            s2 = sin(p2)
            c2 = cos(p2)
            d = p1 - p2
            s12 = sin(d)
            d12 = c12 * cos(d)
            b1 = neg_h1 * c1
            b2 = neg_h2 * c2
            rel = bj2 * (w2 - w1)
            f0 = (
                fc
                + fp
                + f_tilt
                - bc * v
                - fcoul * tanh(v * ivs)
                - h1 * s1 * w1 * w1
                - h2 * s2 * w2 * w2
            )
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 + rel - ln1 * c1 * fp - c12 * s12 * w2 * w2
            f2 = gh2 * (s2 * ca - c2 * sa) - rel - ln2 * c2 * fp + c12 * s12 * w1 * w1
            i_det = 1.0 / (d1122 - d12 * d12)
            y1 = (d22 * f1 - d12 * f2) * i_det
            y2 = (d11 * f2 - d12 * f1) * i_det
            z1 = (d22 * b1 - d12 * b2) * i_det
            z2 = (d11 * b2 - d12 * b1) * i_det
            k1v = (f0 - b1 * y1 - b2 * y2) / (mt - b1 * z1 - b2 * z2)
            if contact and k1v * contact > 0.0:
                k1v = 0.0
            k1a = y1 - z1 * k1v
            k1b = y2 - z2 * k1v

            k2x = v = xd + hh * k1v
            p1 = th1 + hh * thd1
            k2t = w1 = thd1 + hh * k1a
            p2 = th2 + hh * thd2
            k2u = w2 = thd2 + hh * k1b
            if drive:
                f = gm + kv * (vm - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            s2 = sin(p2)
            c2 = cos(p2)
            d = p1 - p2
            s12 = sin(d)
            d12 = c12 * cos(d)
            b1 = neg_h1 * c1
            b2 = neg_h2 * c2
            rel = bj2 * (w2 - w1)
            f0 = (
                fc
                + fp
                + f_tilt
                - bc * v
                - fcoul * tanh(v * ivs)
                - h1 * s1 * w1 * w1
                - h2 * s2 * w2 * w2
            )
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 + rel - ln1 * c1 * fp - c12 * s12 * w2 * w2
            f2 = gh2 * (s2 * ca - c2 * sa) - rel - ln2 * c2 * fp + c12 * s12 * w1 * w1
            i_det = 1.0 / (d1122 - d12 * d12)
            y1 = (d22 * f1 - d12 * f2) * i_det
            y2 = (d11 * f2 - d12 * f1) * i_det
            z1 = (d22 * b1 - d12 * b2) * i_det
            z2 = (d11 * b2 - d12 * b1) * i_det
            k2v = (f0 - b1 * y1 - b2 * y2) / (mt - b1 * z1 - b2 * z2)
            if contact and k2v * contact > 0.0:
                k2v = 0.0
            k2a = y1 - z1 * k2v
            k2b = y2 - z2 * k2v

            k3x = v = xd + hh * k2v
            p1 = th1 + hh * k2t
            k3t = w1 = thd1 + hh * k2a
            p2 = th2 + hh * k2u
            k3u = w2 = thd2 + hh * k2b
            if drive:
                f = gm + kv * (vm - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            s2 = sin(p2)
            c2 = cos(p2)
            d = p1 - p2
            s12 = sin(d)
            d12 = c12 * cos(d)
            b1 = neg_h1 * c1
            b2 = neg_h2 * c2
            rel = bj2 * (w2 - w1)
            f0 = (
                fc
                + fp
                + f_tilt
                - bc * v
                - fcoul * tanh(v * ivs)
                - h1 * s1 * w1 * w1
                - h2 * s2 * w2 * w2
            )
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 + rel - ln1 * c1 * fp - c12 * s12 * w2 * w2
            f2 = gh2 * (s2 * ca - c2 * sa) - rel - ln2 * c2 * fp + c12 * s12 * w1 * w1
            i_det = 1.0 / (d1122 - d12 * d12)
            y1 = (d22 * f1 - d12 * f2) * i_det
            y2 = (d11 * f2 - d12 * f1) * i_det
            z1 = (d22 * b1 - d12 * b2) * i_det
            z2 = (d11 * b2 - d12 * b1) * i_det
            k3v = (f0 - b1 * y1 - b2 * y2) / (mt - b1 * z1 - b2 * z2)
            if contact and k3v * contact > 0.0:
                k3v = 0.0
            k3a = y1 - z1 * k3v
            k3b = y2 - z2 * k3v

            k4x = v = xd + h * k3v
            p1 = th1 + h * k3t
            k4t = w1 = thd1 + h * k3a
            p2 = th2 + h * k3u
            k4u = w2 = thd2 + h * k3b
            if drive:
                f = ge + kv * (ve - v)
                f = fmax if f > fmax else (neg_fmax if f < neg_fmax else f)
                fc = f + fext
            s1 = sin(p1)
            c1 = cos(p1)
            s2 = sin(p2)
            c2 = cos(p2)
            d = p1 - p2
            s12 = sin(d)
            d12 = c12 * cos(d)
            b1 = neg_h1 * c1
            b2 = neg_h2 * c2
            rel = bj2 * (w2 - w1)
            f0 = (
                fc
                + fp
                + f_tilt
                - bc * v
                - fcoul * tanh(v * ivs)
                - h1 * s1 * w1 * w1
                - h2 * s2 * w2 * w2
            )
            f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 + rel - ln1 * c1 * fp - c12 * s12 * w2 * w2
            f2 = gh2 * (s2 * ca - c2 * sa) - rel - ln2 * c2 * fp + c12 * s12 * w1 * w1
            i_det = 1.0 / (d1122 - d12 * d12)
            y1 = (d22 * f1 - d12 * f2) * i_det
            y2 = (d11 * f2 - d12 * f1) * i_det
            z1 = (d22 * b1 - d12 * b2) * i_det
            z2 = (d11 * b2 - d12 * b1) * i_det
            k4v = (f0 - b1 * y1 - b2 * y2) / (mt - b1 * z1 - b2 * z2)
            if contact and k4v * contact > 0.0:
                k4v = 0.0
            k4a = y1 - z1 * k4v
            k4b = y2 - z2 * k4v

            x += w * (xd + 2.0 * (k2x + k3x) + k4x)
            xd += w * (k1v + 2.0 * (k2v + k3v) + k4v)
            th1 += w * (thd1 + 2.0 * (k2t + k3t) + k4t)
            thd1 += w * (k1a + 2.0 * (k2a + k3a) + k4a)
            th2 += w * (thd2 + 2.0 * (k2u + k3u) + k4u)
            thd2 += w * (k1b + 2.0 * (k2b + k3b) + k4b)

            if contact or x >= stop or x <= neg_stop:
                self._x, self._xd = x, xd
                self._th = [th1, th2]
                self._thd = [thd1, thd2]
                self._rail()
                x, xd = self._x, self._xd
                thd1, thd2 = self._thd
                contact = self._contact
            if x >= limit_m or x <= neg_limit:
                break

        self._x, self._xd = x, xd
        self._th = [th1, th2]
        self._thd = [thd1, thd2]
        self._contact = contact
        return done
