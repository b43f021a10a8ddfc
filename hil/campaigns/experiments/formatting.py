"""Number formatting shared by the reports, the figures and the scenario labels
(η as ``1e-3``, metres, millimetres, percentages, eigenvalues).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from hil.campaigns.experiments.metrics import RunMetrics


def fmt_eta(eta: float | None) -> str:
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
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v:.{digits}f}"


def fmt_mm(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v * 1e3:.1f} mm"


def fmt_cplx(v: complex, digits: int = 3) -> str:
    if abs(v.imag) < 10 ** (-digits):
        return f"{v.real:.{digits}f}"
    return f"{v.real:.{digits}f} ± {abs(v.imag):.{digits}f}j"


def eig_list(values: Iterable[complex], digits: int = 3) -> str:
    seen: list[str] = []
    for v in sorted(values, key=lambda z: (-z.real, -abs(z.imag))):
        if v.imag < -(10 ** (-digits)):
            continue  # the conjugate is listed with ±
        seen.append(fmt_cplx(v, digits))
    return ", ".join(seen)


def fmt_pct(fraction: float) -> str:
    p = 100.0 * fraction
    return f"{p:.0f} %" if p >= 100 else f"{p:.3g} %"


def safety_cell(m: RunMetrics) -> str:
    if not m.safety_events:
        return "none"
    first = m.safety_events[0].split(":")[0]
    return f"**{first}** at t = {m.duration_s:.2f} s"


def recovery_cell(m: RunMetrics) -> str:
    if m.recovered is None:
        return "—"
    if not m.completed:
        return "— (run stopped)"
    if m.recovery_time_s is None:
        return "not recovered"
    return f"{m.recovery_time_s:.2f} s"


def weights_cell(m: RunMetrics) -> str:
    if m.final_weights is None or m.initial_weights is None:
        return "—"
    w2 = ", ".join(f"{v:.2f}" for v in m.final_weights[1])
    return f"w2 = [{w2}] (max rel. change {fmt_pct(m.max_rel_weight_change or 0.0)})"


def theta_cell(values: tuple[float, ...]) -> str:
    return ", ".join(fmt_m(v, 4) for v in values)
