"""What ``hil identify`` reports: the identified ``[model]`` table, its TOML lines, the
parameters with their intervals, what the data cannot tell apart, the plots.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, HilError
from hil.identify.estimate import (
    UNCALIBRATED,
    Identification,
    linear_coefficients,
    model_table,
)
from hil.identify.fit import Estimate
from hil.identify.model import ModelSpace, link_param_names

__all__ = ["IdentifyReport", "build_report", "plot_fit"]

#: The parameters each kind of rig keeps at the preset, and why.
KEPT = {
    1: (
        "links.0.length_m, links.0.com_m, and how the moving mass splits between the cart "
        "and the link: the swing fixes m c / J_pivot (= omega^2 / g) and b_j / J_pivot, the "
        "excitation the scale (m c, J_pivot, b_j) and the moving mass M_tot, not m, c and "
        "the cart's mass apart; the link's mass carries m c (COM kept), inertia_kgm2 the "
        "rest of J_pivot, cart_mass_kg the rest of M_tot"
    ),
    2: (
        "links.*.length_m, links.0.com_m, and how the moving mass splits between the cart "
        "and the links: the swing fixes h1/h2, D11/h2, D22/h2 and b_j/h2, the excitation "
        "the scale (h_j, D_jj, b_j) and the moving mass M_tot; the masses carry the scale, "
        "links.1.com_m and both inertias the ratios, cart_mass_kg the rest of M_tot"
    ),
}

#: How the intervals are made (docs/lab.md, "hil identify").
INTERVAL_METHOD = (
    "95 % intervals from the joint output-error fit of both records: the Jacobian with a "
    "HAC (Newey-West, Bartlett, Andrews lag) sandwich for the residuals' correlation, the "
    "delta method for the combinations; a value without an interval is not fixed by the "
    "data on its own (it carries a combination with the kept values)"
)
#: Without an excitation the links' scale and the cart's friction are not fixed.
INTERVAL_METHOD_SWING = (
    "95 % intervals from the output-error fit of the swing alone (the Jacobian with a HAC "
    "sandwich): only the linearised a and b coefficients; without the excitation the links' "
    "scale and the cart's friction stay at the rig file's, and the damping (c) carries the "
    "kept friction's error, so it gets no interval"
)


@dataclass
class IdentifyReport:
    """The result in plain values (JSON-serialisable with :meth:`to_dict`).

    Attributes:
        rig: the rig's name.
        model: the identified ``[model]`` table.
        estimates: every estimate, with its 95 % interval where the data fix it.
        before: the linearised coefficients of the rig file's model.
        after: those of the identified model.
        quality: ``{record: {channel name: (NRMSE fit %, VAF %)}}`` on held-out data.
        kept: what stays at the preset, and why.
        servo_bandwidth_hz: the identified servo bandwidth (not written: the design
            assumes ``xdd = u``; ``[servo]`` describes the simulated card).
        interval_method: how the intervals are made.
        scaled: the links' masses were scaled by the identified first moments (an
            excitation was fitted).
    """

    rig: str
    model: dict[str, Any]
    estimates: dict[str, Estimate]
    before: dict[str, float]
    after: dict[str, float]
    quality: dict[str, dict[str, tuple[float, float]]]
    kept: str
    servo_bandwidth_hz: Estimate | None
    interval_method: str = INTERVAL_METHOD
    scaled: bool = True

    def to_dict(self) -> dict[str, Any]:
        """Plain values."""
        return {
            "rig": self.rig,
            "model": self.model,
            "estimates": {
                k: {
                    "value": e.value,
                    "low": e.low if e.has_interval else None,
                    "high": e.high if e.has_interval else None,
                    "unit": e.unit,
                    **({"note": e.note} if e.note else {}),
                }
                for k, e in self.estimates.items()
            },
            "interval_method": self.interval_method,
            "linearised_before": self.before,
            "linearised_after": self.after,
            "held_out_quality": {
                r: {c: {"nrmse_fit_pct": q[0], "vaf_pct": q[1]} for c, q in ch.items()}
                for r, ch in self.quality.items()
            },
            "kept_at_preset": self.kept,
        }

    def toml_lines(self) -> str:
        """The identified ``[model]`` table as rig-file lines."""
        m = self.model
        out = ["[model]                        # hil identify: the identified design model"]
        notes = {
            "cart_mass_kg": (
                "identified with the links' masses as M_tot (the design ignores it)"
                if self.scaled
                else "against the kept link masses, if the swing moved the cart"
            ),
            "gravity_mps2": "kept",
        }
        for key in ("cart_mass_kg", "cart_viscous_Ns_per_m", "cart_coulomb_N", "gravity_mps2"):
            out.append(f"{key} = {_num(m[key])}   # {notes.get(key, 'identified')}")
        n = len(m["links"])
        for j, link in enumerate(m["links"]):
            out.append("")
            out.append("[[model.links]]")
            fitted = set(link_param_names(n)) | {f"links.{j}.joint_viscous_Nms_per_rad"}
            for key, value in link.items():
                if key == "mass_kg" and self.scaled:
                    note = "scaled with the identified first moments (the COM kept)"
                elif f"links.{j}.{key}" in fitted:
                    note = "identified"
                else:
                    note = "kept"
                out.append(f"{key} = {_num(value)}   # {note}")
        if self.servo_bandwidth_hz is not None:
            e = self.servo_bandwidth_hz
            out.append("")
            out.append(
                f"# [servo] bandwidth_hz = {e.value:.4g}   # identified "
                f"[{e.low:.4g}, {e.high:.4g}]; not written: the design assumes xdd = u"
            )
        return "\n".join(out)


def _method(n_links: int, excited: bool) -> str:
    if not excited:
        return INTERVAL_METHOD_SWING
    missing = UNCALIBRATED[n_links]
    if not missing:
        return INTERVAL_METHOD
    return (
        f"{INTERVAL_METHOD}; on this kind of rig {', '.join(missing)} get none: in the coverage "
        "campaign with encoder noise (docs/lab.md) their intervals held the true value in "
        "fewer than 18 of 20 runs"
    )


def _num(value: float) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def build_report(rig: Any, space: ModelSpace, ident: Identification) -> IdentifyReport:
    """The report of an identification on ``rig`` (a :class:`hil.rig.config.RigConfig`).

    Raises:
        HilError: the identified ratios need a negative inertia with the kept
            parameters (the preset's masses or lengths are far off: measure them).
    """
    table = model_table(ident, space)
    excited = ident.excitation is not None
    for j, link in enumerate(table["links"]):
        if link["inertia_kgm2"] < 0 or not 0 <= link["com_m"] <= link["length_m"]:
            raise HilError(
                f"the identified model needs links.{j} inertia {link['inertia_kgm2']:.3g} kg m^2 "
                f"and com {link['com_m']:.3g} m with the kept masses and lengths: measure "
                "the links' masses and lengths and put them into [model] first"
            )
    names = {0: "x", **{1 + j: e.name for j, e in enumerate(rig.encoders[1 : 1 + rig.n_links])}}
    quality = {rec: {names[c]: q for c, q in ch.items()} for rec, ch in ident.quality.items()}
    return IdentifyReport(
        rig=rig.name,
        model=table,
        estimates=ident.estimates,
        before=linear_coefficients(rig.design_table()),
        after=linear_coefficients(table),
        quality=quality,
        kept=KEPT[space.n_links],
        servo_bandwidth_hz=ident.estimates.get("servo.bandwidth_hz"),
        interval_method=_method(space.n_links, excited),
        scaled=excited,
    )


def plot_fit(ident: Identification, rig: Any, path: Path) -> None:
    """Measured against model, per record and channel, the held-out part shaded; to
    ``path`` (any format matplotlib writes).

    Raises:
        ConfigError: matplotlib is missing (the ``plot`` extra) or the file cannot be
            written.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ConfigError("--plot needs matplotlib: pip install 'hil[plot]'") from err
    segs = list(ident.segments.values())
    n_rows = max(len(s.channels) for s in segs)
    fig, axes = plt.subplots(
        n_rows, len(segs), figsize=(6 * len(segs), 2.4 * n_rows), squeeze=False
    )
    labels = ["x (m)"] + [f"{e.name} (rad)" for e in rig.encoders[1 : 1 + rig.n_links]]
    for col, seg in enumerate(segs):
        rec = seg.record
        sim = ident.final.sims.get(rec.name)
        t = rec.t_s
        for row, c in enumerate(seg.channels):
            ax = axes[row][col]
            ax.plot(t, rec.y[:, c], lw=0.8, label="measured")
            if sim is not None:
                ax.plot(t, sim[:, c], lw=0.8, ls="--", label="model")
            ax.axvspan(t[seg.fit_stop], t[-1], color="0.9", label="held out")
            ax.set_ylabel(labels[c])
            if row == 0:
                q = ident.quality.get(rec.name, {}).get(c)
                fit_txt = f", held-out fit {q[0]:.1f} %" if q and math.isfinite(q[0]) else ""
                ax.set_title(f"{rec.name}{fit_txt}")
                ax.legend(loc="upper right", fontsize=7)
        axes[len(seg.channels) - 1][col].set_xlabel("t (s)")
        for row in range(len(seg.channels), n_rows):
            axes[row][col].set_visible(False)
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as err:
        raise ConfigError(f"cannot write the plot {path}: {err.strerror}") from err
    finally:
        plt.close(fig)


def relative_errors(a: Mapping[str, float], b: Mapping[str, float]) -> dict[str, float]:
    """``b / a - 1`` of the nonzero entries of ``a``."""
    return {k: b[k] / a[k] - 1.0 for k in a if a[k] != 0.0 and k in b}
