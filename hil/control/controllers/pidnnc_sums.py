"""The per-cycle sums of :class:`hil.control.controllers.pidnnc.Pidnnc`, over its s outputs.

:meth:`Pidnnc.step` is equations (8), (1)-(4) with (7), the sums (16), (22) and Theorem
1's, then the update (13). What runs over the outputs j is here, in two shapes:

* :func:`sums` and :func:`update`: loops over j, for any s, any node set and both
  ``d_input`` choices (the reference);
* :func:`sums2`, :func:`sums3` and :func:`update2`, :func:`update3`: the same
  expressions written out for s = 2 and s = 3 with the D node on the errors (the rigs'
  PIDNNC: P and D, or I, P and D). With s <= 3 the interpreter's work per term of a loop
  (the index, the range, the list look-ups) costs several times the arithmetic; written
  out, a step takes about half the time (tools/bench_controllers.py).

Both shapes compute every float with the same operations in the same order: every sum
starts at ``0.0`` (or at ``a1(k-1)``) and adds its terms j = 0, 1, ... (and i = 1, 2, 3
for Theorem 1's ``c_j``), ``0.0 + t0 + t1`` being ``(0.0 + t0) + t1`` as ``+=`` in a
loop gives it; so the two give the same bits (tests/hil/control/test_pidnnc_sums.py
holds them to it, and the reference runs' digests hold the whole step).

The functions read the controller's state (its ``_``-attributes: the weights ``w(k)``,
the history) and change nothing; :meth:`Pidnnc.step` commits.
"""

from __future__ import annotations

from typing import Any

from hil.control.controllers.base import is_ndarray

# The controller whose state the functions read: a Pidnnc (not imported: pidnnc imports
# this module).
Pidnnc = Any

#: What a sums function returns: e (list), a1, a2, a3, u, sgn (list), p, |e|^2, S, D.
Sums = tuple[list[float], float, float, float, float, list[float], float, float, float, float]


def _sign(v: float) -> float:
    """sgn(v); NaN compares false both ways and so reads as 0 (no gradient information)."""
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


def _history(
    ctl: Pidnnc, e: list[float], y: list[float]
) -> tuple[Any, Any, Any, float, float | None]:
    """``e(k-1)``, ``y(k-1)``, ``w3(k-1)``, ``a1(k-1)`` and ``u(k-1)`` (None: ``u(k)``,
    the first sample of ``history_init = "first-sample"``)."""
    if ctl._primed:
        return ctl._e_prev, ctl._y_prev, ctl._w3_prev, ctl._a1_prev, ctl._u_prev
    if ctl._first_sample:
        return e, y, ctl._w[2], 0.0, None
    zeros = ctl._zeros
    return zeros, zeros, zeros, 0.0, 0.0


def sums(ctl: Pidnnc, y: list[float], periods: float, x_hat: Any) -> Sums:
    """The sums of one step, as loops over the outputs (any s, any nodes, any ``d_input``).

    Raises:
        ValueError: ``d_input = "velocity_estimate"`` and ``x_hat`` has not 2 s entries.
    """
    rng = ctl._range
    r = ctl._r
    e = [r[j] - y[j] for j in rng]  # (8)
    w = ctl._w
    w1, w2, w3 = w
    use_i, use_p, use_d = ctl._use
    e_prev, y_prev, w3_prev, a1_prev, u_prev = _history(ctl, e, y)

    a1 = a2 = a3 = 0.0
    if use_i:  # (1): output feedback a1(k-1), net1 over `periods` samples
        a1 = a1_prev
        for j in rng:
            a1 += w1[j] * e[j] * periods
    if use_p and use_d and not ctl._d_estimate:
        # (2) and (3) in one pass (each summed in output order, as below)
        for j in rng:
            ej = e[j]
            a2 += w2[j] * ej
            a3 += w3[j] * ej - w3_prev[j] * e_prev[j]
        a3 /= periods
    else:
        if use_p:  # (2)
            for j in rng:
                a2 += w2[j] * e[j]
        if use_d and ctl._d_estimate:
            # (3) as Σ w3j(k) (e_j(k) - e_j(k-1)) + Σ (w3j(k) - w3j(k-1)) e_j(k-1), over
            # `periods`: the error's change a period taken from the state estimate,
            # whose velocity divides by the card's interval: Δe_j / periods = -T v̂_j.
            v = x_hat.tolist() if is_ndarray(x_hat) else [float(x) for x in x_hat]
            if len(v) != 2 * ctl._s:
                raise ValueError(f"pidnnc: x_hat has {len(v)} entries, expected {2 * ctl._s}")
            period = ctl._period_s
            for j in rng:
                a3 += w3[j] * (-period * v[2 * j + 1]) + (w3[j] - w3_prev[j]) * e_prev[j] / periods
        elif use_d:  # (3): activation feedback with the previous weights and errors
            for j in rng:
                a3 += w3[j] * e[j] - w3_prev[j] * e_prev[j]
            a3 /= periods
    u = a1 + a2 + a3  # (4) with w_i = 1 (7)

    s_du = _sign(u - (u if u_prev is None else u_prev))
    # One pass over the outputs for p and |e|^2 (22) and Theorem 1's S and D, each
    # summed in output order as if in a loop of its own.
    # sgn(Δy_j/Δu) as sgn(Δy_j)·sgn(Δu): no division, and 0 when either is 0.
    # Theorem 1: c_j = Σ_i 1/w_ij over active nodes with |w_ij| >= w_eps.
    w_eps = ctl._w_eps
    active_w = [w[i] for i in ctl._active_rows]
    sgn = []
    p = e2 = big_s = big_d = 0.0
    for j in rng:
        sj = _sign(y[j] - y_prev[j]) * s_du
        sgn.append(sj)
        ej = e[j]
        p += ej * sj  # (22)
        e2 += ej * ej
        c = 0.0
        for row in active_w:
            wij = row[j]
            if abs(wij) >= w_eps:
                c += 1.0 / wij
        big_s += ej * c
        big_d += c * c
    return e, a1, a2, a3, u, sgn, p, e2, big_s, big_d


def sums2(ctl: Pidnnc, y: list[float], periods: float, x_hat: Any) -> Sums:
    """:func:`sums` written out for s = 2, the D node on the errors (P and D active).

    Theorem 1's ``c_j`` adds 0.0 for a weight left out (``|w| < w_eps``) where the loop
    adds nothing: the same float, since ``c + 0.0`` is ``c`` for every ``c`` but -0.0,
    which a sum that starts at 0.0 and adds reciprocals (never -0.0) cannot hold."""
    y0, y1 = y
    r0, r1 = ctl._r
    e0 = r0 - y0
    e1 = r1 - y1
    e = [e0, e1]
    w1, w2, w3 = ctl._w
    if ctl._primed:  # _history()'s every-cycle case, without the call
        e_prev = ctl._e_prev
        y_prev = ctl._y_prev
        w3_prev = ctl._w3_prev
        a1_prev = ctl._a1_prev
        u_prev = ctl._u_prev
    else:
        e_prev, y_prev, w3_prev, a1_prev, u_prev = _history(ctl, e, y)
    ep0, ep1 = e_prev
    a1 = 0.0
    if ctl._use[0]:
        a1 = a1_prev + w1[0] * e0 * periods + w1[1] * e1 * periods
    a2 = 0.0 + w2[0] * e0 + w2[1] * e1
    a3 = (0.0 + (w3[0] * e0 - w3_prev[0] * ep0) + (w3[1] * e1 - w3_prev[1] * ep1)) / periods
    u = a1 + a2 + a3

    du = u - (u if u_prev is None else u_prev)
    s_du = 1.0 if du > 0.0 else (-1.0 if du < 0.0 else 0.0)  # _sign(du)
    dy0 = y0 - y_prev[0]
    s0 = (1.0 if dy0 > 0.0 else (-1.0 if dy0 < 0.0 else 0.0)) * s_du
    dy1 = y1 - y_prev[1]
    s1 = (1.0 if dy1 > 0.0 else (-1.0 if dy1 < 0.0 else 0.0)) * s_du
    eps = ctl._w_eps
    if ctl._use[0]:
        c0 = (
            0.0
            + (1.0 / w1[0] if abs(w1[0]) >= eps else 0.0)
            + (1.0 / w2[0] if abs(w2[0]) >= eps else 0.0)
            + (1.0 / w3[0] if abs(w3[0]) >= eps else 0.0)
        )
        c1 = (
            0.0
            + (1.0 / w1[1] if abs(w1[1]) >= eps else 0.0)
            + (1.0 / w2[1] if abs(w2[1]) >= eps else 0.0)
            + (1.0 / w3[1] if abs(w3[1]) >= eps else 0.0)
        )
    else:
        c0 = (
            0.0
            + (1.0 / w2[0] if abs(w2[0]) >= eps else 0.0)
            + (1.0 / w3[0] if abs(w3[0]) >= eps else 0.0)
        )
        c1 = (
            0.0
            + (1.0 / w2[1] if abs(w2[1]) >= eps else 0.0)
            + (1.0 / w3[1] if abs(w3[1]) >= eps else 0.0)
        )
    p = 0.0 + e0 * s0 + e1 * s1
    e2 = 0.0 + e0 * e0 + e1 * e1
    big_s = 0.0 + e0 * c0 + e1 * c1
    big_d = 0.0 + c0 * c0 + c1 * c1
    return e, a1, a2, a3, u, [s0, s1], p, e2, big_s, big_d


def sums3(ctl: Pidnnc, y: list[float], periods: float, x_hat: Any) -> Sums:
    """:func:`sums` written out for s = 3, the D node on the errors (P and D active)."""
    y0, y1, y2 = y
    r0, r1, r2 = ctl._r
    e0 = r0 - y0
    e1 = r1 - y1
    e2_ = r2 - y2
    e = [e0, e1, e2_]
    w1, w2, w3 = ctl._w
    if ctl._primed:  # _history()'s every-cycle case, without the call
        e_prev = ctl._e_prev
        y_prev = ctl._y_prev
        w3_prev = ctl._w3_prev
        a1_prev = ctl._a1_prev
        u_prev = ctl._u_prev
    else:
        e_prev, y_prev, w3_prev, a1_prev, u_prev = _history(ctl, e, y)
    ep0, ep1, ep2 = e_prev
    a1 = 0.0
    if ctl._use[0]:
        a1 = a1_prev + w1[0] * e0 * periods + w1[1] * e1 * periods + w1[2] * e2_ * periods
    a2 = 0.0 + w2[0] * e0 + w2[1] * e1 + w2[2] * e2_
    a3 = (
        0.0
        + (w3[0] * e0 - w3_prev[0] * ep0)
        + (w3[1] * e1 - w3_prev[1] * ep1)
        + (w3[2] * e2_ - w3_prev[2] * ep2)
    ) / periods
    u = a1 + a2 + a3

    du = u - (u if u_prev is None else u_prev)
    s_du = 1.0 if du > 0.0 else (-1.0 if du < 0.0 else 0.0)  # _sign(du)
    dy0 = y0 - y_prev[0]
    s0 = (1.0 if dy0 > 0.0 else (-1.0 if dy0 < 0.0 else 0.0)) * s_du
    dy1 = y1 - y_prev[1]
    s1 = (1.0 if dy1 > 0.0 else (-1.0 if dy1 < 0.0 else 0.0)) * s_du
    dy2 = y2 - y_prev[2]
    s2 = (1.0 if dy2 > 0.0 else (-1.0 if dy2 < 0.0 else 0.0)) * s_du
    eps = ctl._w_eps
    if ctl._use[0]:
        c0 = (
            0.0
            + (1.0 / w1[0] if abs(w1[0]) >= eps else 0.0)
            + (1.0 / w2[0] if abs(w2[0]) >= eps else 0.0)
            + (1.0 / w3[0] if abs(w3[0]) >= eps else 0.0)
        )
        c1 = (
            0.0
            + (1.0 / w1[1] if abs(w1[1]) >= eps else 0.0)
            + (1.0 / w2[1] if abs(w2[1]) >= eps else 0.0)
            + (1.0 / w3[1] if abs(w3[1]) >= eps else 0.0)
        )
        c2 = (
            0.0
            + (1.0 / w1[2] if abs(w1[2]) >= eps else 0.0)
            + (1.0 / w2[2] if abs(w2[2]) >= eps else 0.0)
            + (1.0 / w3[2] if abs(w3[2]) >= eps else 0.0)
        )
    else:
        c0 = (
            0.0
            + (1.0 / w2[0] if abs(w2[0]) >= eps else 0.0)
            + (1.0 / w3[0] if abs(w3[0]) >= eps else 0.0)
        )
        c1 = (
            0.0
            + (1.0 / w2[1] if abs(w2[1]) >= eps else 0.0)
            + (1.0 / w3[1] if abs(w3[1]) >= eps else 0.0)
        )
        c2 = (
            0.0
            + (1.0 / w2[2] if abs(w2[2]) >= eps else 0.0)
            + (1.0 / w3[2] if abs(w3[2]) >= eps else 0.0)
        )
    p = 0.0 + e0 * s0 + e1 * s1 + e2_ * s2
    e2 = 0.0 + e0 * e0 + e1 * e1 + e2_ * e2_
    big_s = 0.0 + e0 * c0 + e1 * c1 + e2_ * c2
    big_d = 0.0 + c0 * c0 + c1 * c1 + c2 * c2
    return e, a1, a2, a3, u, [s0, s1, s2], p, e2, big_s, big_d


def update(ctl: Pidnnc, e: list[float], g: float) -> list[list[float]] | tuple[int, int]:
    """(13): ``w(k+1) = w(k) + g e`` for the active rows (``g = η p``); an inactive row
    stays the very list it was. Returns the rows, or ``(i, j)`` of the first weight that
    would leave ``|w| <= weight_clamp`` (or is NaN)."""
    rng = ctl._range
    dw = [g * e[j] for j in rng]
    clamp = ctl._clamp
    use = ctl._use
    w_next: list[list[float]] = []
    for i, row in enumerate(ctl._w):
        if not use[i]:
            w_next.append(row)
            continue
        nrow = [row[j] + dw[j] for j in rng]
        for j in rng:
            if not abs(nrow[j]) <= clamp:  # also catches NaN
                return i, j
        w_next.append(nrow)
    return w_next


def update2(ctl: Pidnnc, e: list[float], g: float) -> list[list[float]] | tuple[int, int]:
    """:func:`update` written out for s = 2 (the rows in order, each checked j = 0, 1)."""
    dw0 = g * e[0]
    dw1 = g * e[1]
    clamp = ctl._clamp
    use_i, use_p, use_d = ctl._use
    w1, w2, w3 = ctl._w
    if use_i:
        n0 = w1[0] + dw0
        n1 = w1[1] + dw1
        if not abs(n0) <= clamp:  # also catches NaN
            return 0, 0
        if not abs(n1) <= clamp:
            return 0, 1
        w1 = [n0, n1]
    if use_p:
        n0 = w2[0] + dw0
        n1 = w2[1] + dw1
        if not abs(n0) <= clamp:
            return 1, 0
        if not abs(n1) <= clamp:
            return 1, 1
        w2 = [n0, n1]
    if use_d:
        n0 = w3[0] + dw0
        n1 = w3[1] + dw1
        if not abs(n0) <= clamp:
            return 2, 0
        if not abs(n1) <= clamp:
            return 2, 1
        w3 = [n0, n1]
    return [w1, w2, w3]


def update3(ctl: Pidnnc, e: list[float], g: float) -> list[list[float]] | tuple[int, int]:
    """:func:`update` written out for s = 3."""
    dw0 = g * e[0]
    dw1 = g * e[1]
    dw2 = g * e[2]
    clamp = ctl._clamp
    use_i, use_p, use_d = ctl._use
    w1, w2, w3 = ctl._w
    if use_i:
        n0 = w1[0] + dw0
        n1 = w1[1] + dw1
        n2 = w1[2] + dw2
        if not abs(n0) <= clamp:  # also catches NaN
            return 0, 0
        if not abs(n1) <= clamp:
            return 0, 1
        if not abs(n2) <= clamp:
            return 0, 2
        w1 = [n0, n1, n2]
    if use_p:
        n0 = w2[0] + dw0
        n1 = w2[1] + dw1
        n2 = w2[2] + dw2
        if not abs(n0) <= clamp:
            return 1, 0
        if not abs(n1) <= clamp:
            return 1, 1
        if not abs(n2) <= clamp:
            return 1, 2
        w2 = [n0, n1, n2]
    if use_d:
        n0 = w3[0] + dw0
        n1 = w3[1] + dw1
        n2 = w3[2] + dw2
        if not abs(n0) <= clamp:
            return 2, 0
        if not abs(n1) <= clamp:
            return 2, 1
        if not abs(n2) <= clamp:
            return 2, 2
        w3 = [n0, n1, n2]
    return [w1, w2, w3]
