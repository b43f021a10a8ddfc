"""Number formatting shared by the reports (as template filters), the figures and the scenario
labels: η as ``1e-3``, metres, millimetres, percentages, eigenvalue lists.

Leaf module of :mod:`hil.campaigns.experiments`: it imports nothing from its siblings.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any


def fmt_eta(eta: float | None) -> str:
    """η as ``1e-3`` / ``-1e2`` for powers of ten, ``%g`` otherwise, ``—`` for None."""
    if eta is None:
        return "—"
    if eta == 0:
        return "0"
    exp = math.floor(math.log10(abs(eta)) + 1e-12)
    mant = eta / 10**exp
    if abs(mant - round(mant)) < 1e-9 and round(abs(mant)) == 1:
        return f"{'-' if eta < 0 else ''}1e{exp}"
    return f"{eta:g}"


def fmt_m(v: float | None, digits: int = 4) -> str:
    """A length in m with ``digits`` decimals; ``—`` for None, NaN or infinity."""
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v:.{digits}f}"


def fmt_mm(v: float | None) -> str:
    """A length given in m, written in mm with one decimal; ``—`` for None, NaN or infinity."""
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v * 1e3:.1f} mm"


def fmt_cplx(v: complex, digits: int = 3) -> str:
    """``re`` or ``re ± |im|j`` with ``digits`` decimals."""
    if abs(v.imag) < 10 ** (-digits):
        return f"{v.real:.{digits}f}"
    return f"{v.real:.{digits}f} ± {abs(v.imag):.{digits}f}j"


def eig_list(values: Iterable[complex], digits: int = 3) -> str:
    """Eigenvalues by decreasing real part, each conjugate pair once (``re ± im j``)."""
    seen: list[str] = []
    for v in sorted(values, key=lambda z: (-z.real, -abs(z.imag))):
        if v.imag < -(10 ** (-digits)):
            continue  # the conjugate is listed with ±
        seen.append(fmt_cplx(v, digits))
    return ", ".join(seen)


def fmt_pct(fraction: float) -> str:
    """A fraction as a percentage: ``%.0f`` from 100 % up, three significant digits below."""
    p = 100.0 * fraction
    return f"{p:.0f} %" if p >= 100 else f"{p:.3g} %"


def fmt_spec(value: Any, spec: str) -> str:
    """``format(value, spec)``: an f-string format spec (``".3f"``, ``"g"``) as a function."""
    return format(value, spec)
