"""Analytic linearised models of the rig for controller design.

Continuous time, paper state ordering (docs/architecture.md):

* single: ``X = [x, xdot, theta, thetadot]``
* double: ``X = [x, xdot, theta1, theta1dot, theta2, theta2dot]``

The input ``u`` is the commanded cart acceleration (m/s^2) and the cart is
assumed to follow it exactly, ``xdd = u`` (the design assumption: the card's
servo closes the force loop). Linearised about upright at rest with the
architecture's sign convention (CCW positive, tip at ``x - L sin theta``).

Link equations (absolute angles, ``D0`` the link block of the mass matrix at
upright, ``h_j`` the first moment of everything above joint ``j``)::

    D0 thetadd = G theta - Bj thetadot + h u

with, for one link (mass m, pivot-to-COM l, inertia I about the COM)::

    D0 = I + m l^2,  G = m g l,  h = m l,  Bj = b1

and for two links (lower link 1 of length L1, upper link 2)::

    h1  = m1 l1 + m2 L1                 h2  = m2 l2
    D11 = I1 + m1 l1^2 + m2 L1^2        D22 = I2 + m2 l2^2       D12 = L1 m2 l2
    G   = diag(g h1, g h2)
    Bj  = [[b1 + b2, -b2], [-b2, b2]]   (b2 acts on the relative rate)

so ``thetadd = D0^-1 (G theta - Bj thetadot + h u)`` with the explicit 2x2
inverse ``D0^-1 = [[D22, -D12], [-D12, D11]] / (D11 D22 - D12^2)``.

The track tilt and the cart friction do not enter: with ``xdd = u`` the cart
friction is the servo's problem, and the tilt only shifts the equilibrium.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from hil.control.controllers.base import FloatArray

__all__ = ["DesignLink", "DesignParams", "linear_model", "linear_model_rows"]

Rows = list[list[float]]

RigKind = Literal["single", "double"]


def _num(table: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    if key in table:
        raw = table[key]
    elif default is not None:
        raw = default
    else:
        raise ValueError(f"[{where}] is missing the key {key!r}")
    if isinstance(raw, bool) or not isinstance(raw, int | float) or not math.isfinite(raw):
        raise ValueError(f"[{where}] {key} must be a finite number, got {raw!r}")
    return float(raw)


@dataclass(frozen=True, slots=True)
class DesignLink:
    """Nominal parameters of one link (SI).

    Attributes:
        mass_kg: link mass.
        length_m: pivot to the next pivot (or tip).
        com_m: pivot to the centre of mass.
        inertia_kgm2: moment of inertia about the centre of mass.
        joint_viscous_Nms_per_rad: viscous friction of the link's lower joint.
    """

    mass_kg: float
    length_m: float
    com_m: float
    inertia_kgm2: float
    joint_viscous_Nms_per_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class DesignParams:
    """Nominal (design) plant parameters: the rig file's ``[model]`` or ``[plant]``.

    Attributes:
        cart_mass_kg: cart mass (unused by the acceleration-input model, kept
            for completeness and force-input designs).
        links: the links, lower first.
        gravity_mps2: gravitational acceleration.
    """

    cart_mass_kg: float
    links: tuple[DesignLink, ...]
    gravity_mps2: float = 9.81

    @classmethod
    def from_table(cls, table: Mapping[str, Any], where: str = "model") -> DesignParams:
        """Build from a ``[model]`` / ``[plant]`` table (with its ``links`` array).

        Raises:
            ValueError: missing key, non-numeric or non-positive value, not 1 or 2 links.
        """
        if not isinstance(table, Mapping):
            raise ValueError(f"[{where}] must be a table")
        raw_links = table.get("links")
        if not isinstance(raw_links, list) or len(raw_links) not in (1, 2):
            raise ValueError(f"[{where}] needs 1 or 2 [[{where}.links]] tables")
        links = []
        for i, lt in enumerate(raw_links):
            w = f"{where}.links[{i}]"
            if not isinstance(lt, Mapping):
                raise ValueError(f"[{w}] must be a table")
            link = DesignLink(
                mass_kg=_num(lt, "mass_kg", w),
                length_m=_num(lt, "length_m", w),
                com_m=_num(lt, "com_m", w),
                inertia_kgm2=_num(lt, "inertia_kgm2", w),
                joint_viscous_Nms_per_rad=_num(lt, "joint_viscous_Nms_per_rad", w, 0.0),
            )
            if link.mass_kg <= 0 or link.length_m <= 0 or link.com_m < 0 or link.inertia_kgm2 < 0:
                raise ValueError(f"[{w}] masses/lengths must be > 0, com/inertia >= 0")
            if link.joint_viscous_Nms_per_rad < 0:
                raise ValueError(f"[{w}] joint_viscous_Nms_per_rad must be >= 0")
            links.append(link)
        params = cls(
            cart_mass_kg=_num(table, "cart_mass_kg", where),
            links=tuple(links),
            gravity_mps2=_num(table, "gravity_mps2", where, 9.81),
        )
        if params.cart_mass_kg <= 0 or params.gravity_mps2 <= 0:
            raise ValueError(f"[{where}] cart_mass_kg and gravity_mps2 must be > 0")
        return params


def linear_model(
    plant: DesignParams | Mapping[str, Any], kind: RigKind | None = None
) -> tuple[FloatArray, FloatArray]:
    """Continuous-time ``(A, B)`` about upright at rest, acceleration input.

    Args:
        plant: design parameters, or a ``[model]``/``[plant]`` table.
        kind: "single" or "double"; when given it must match the number of links.

    Returns:
        ``A`` (n x n) and ``B`` (n x 1), float64, n = 4 (single) or 6 (double),
        paper state ordering: :func:`linear_model_rows` as numpy arrays.

    Raises:
        ValueError: bad parameters, or ``kind`` inconsistent with the links.
    """
    import numpy as np

    a, b = linear_model_rows(plant, kind)
    return np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)


def linear_model_rows(
    plant: DesignParams | Mapping[str, Any], kind: RigKind | None = None
) -> tuple[Rows, Rows]:
    """:func:`linear_model`'s ``(A, B)`` as lists of rows of Python floats: the same
    doubles (each entry is one Python float expression), without numpy, so that a run
    whose design is committed (:mod:`hil.control.design_data`) imports none.

    Raises:
        ValueError: bad parameters, or ``kind`` inconsistent with the links.
    """
    p = plant if isinstance(plant, DesignParams) else DesignParams.from_table(plant)
    n_links = len(p.links)
    if kind is not None:
        if kind not in ("single", "double"):
            raise ValueError(f"kind must be 'single' or 'double', got {kind!r}")
        if (kind == "single") != (n_links == 1):
            raise ValueError(f"kind {kind!r} does not match {n_links} link(s)")
    g = p.gravity_mps2

    if n_links == 1:
        (lk,) = p.links
        d0 = lk.inertia_kgm2 + lk.mass_kg * lk.com_m**2
        a = _zeros(4, 4)
        b = _zeros(4, 1)
        a[0][1] = 1.0
        a[2][3] = 1.0
        a[3][2] = lk.mass_kg * g * lk.com_m / d0
        a[3][3] = -lk.joint_viscous_Nms_per_rad / d0
        b[1][0] = 1.0
        b[3][0] = lk.mass_kg * lk.com_m / d0
        return a, b

    l1, l2 = p.links
    h1 = l1.mass_kg * l1.com_m + l2.mass_kg * l1.length_m
    h2 = l2.mass_kg * l2.com_m
    d11 = l1.inertia_kgm2 + l1.mass_kg * l1.com_m**2 + l2.mass_kg * l1.length_m**2
    d22 = l2.inertia_kgm2 + l2.mass_kg * l2.com_m**2
    d12 = l1.length_m * h2
    det = d11 * d22 - d12 * d12
    # D0^-1 entries
    i11, i12, i22 = d22 / det, -d12 / det, d11 / det
    b1, b2 = l1.joint_viscous_Nms_per_rad, l2.joint_viscous_Nms_per_rad
    # Joint damping matrix Bj on [thd1, thd2]
    bj11, bj12, bj22 = b1 + b2, -b2, b2

    a = _zeros(6, 6)
    b = _zeros(6, 1)
    a[0][1] = 1.0
    a[2][3] = 1.0
    a[4][5] = 1.0
    # theta rows: D0^-1 G
    a[3][2] = i11 * g * h1
    a[3][4] = i12 * g * h2
    a[5][2] = i12 * g * h1
    a[5][4] = i22 * g * h2
    # thetadot columns: -D0^-1 Bj
    a[3][3] = -(i11 * bj11 + i12 * bj12)
    a[3][5] = -(i11 * bj12 + i12 * bj22)
    a[5][3] = -(i12 * bj11 + i22 * bj12)
    a[5][5] = -(i12 * bj12 + i22 * bj22)
    # input: xdd = u, D0^-1 h
    b[1][0] = 1.0
    b[3][0] = i11 * h1 + i12 * h2
    b[5][0] = i12 * h1 + i22 * h2
    return a, b


def _zeros(n: int, m: int) -> Rows:
    return [[0.0] * m for _ in range(n)]
