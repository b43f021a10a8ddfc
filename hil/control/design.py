"""From a rig file to a controller: the LQR design and the PIDNNC set-up.

``hil design`` prints :func:`design_report`; ``hil run`` uses
:func:`build_controller`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from hil.control import design_data
from hil.control.controllers.base import Controller
from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    LqrController,
    LqrDesign,
    design_lqr,
    pidnnc_initial_weights,
)
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig
from hil.control.model import DesignParams, Rows, linear_model_rows
from hil.errors import ConfigError
from hil.rig.config import RigConfig

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger(__name__)

CONTROLLERS = ("lqr", "pidnnc")
_SOURCES = {
    "committed": "committed data (hil/control/designs.json), the same on every machine",
    "cache": "python-control's, from the design cache",
    "python-control": "python-control's, computed now (and cached)",
}
GAIN_SOURCES = ("designed", "paper")


def state_names(rig: RigConfig) -> tuple[str, ...]:
    """State names in the paper ordering, e.g. ``x, xdot, theta, thetadot``."""
    names: list[str] = []
    for name in rig.output_names:
        names += [name, f"{name}dot"]
    return tuple(names)


def design_matrices(rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of the rig's nominal model (``[model]``, else ``[plant]``).

    Raises:
        ConfigError: the design table is invalid.
    """
    import numpy as np

    a, b = design_rows(rig)
    return np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)


def design_rows(rig: RigConfig) -> tuple[Rows, Rows]:
    """:func:`design_matrices` as lists of rows of floats (the same doubles, no numpy).

    Raises:
        ConfigError: the design table is invalid.
    """
    where = "model" if rig.table("model") else "plant"
    try:
        params = DesignParams.from_table(rig.design_table(), where)
    except ValueError as err:
        raise ConfigError(f"{rig.source}: {err}") from err
    if len(params.links) != rig.n_links:
        raise ConfigError(f"{rig.source}: a {rig.kind} rig needs {rig.n_links} design link(s)")
    return linear_model_rows(params)


def lqr_design(rig: RigConfig) -> LqrDesign:
    """The discrete LQR of the rig (Q, R from ``[lqr]``, discretised at ``period_s``)."""
    A, B = design_matrices(rig)
    return design_lqr(A, B, rig.lqr.q_diag, rig.lqr.r, rig.period_s)


def paper_gains(rig: RigConfig) -> tuple[float, ...]:
    """The paper's K for this rig kind, as printed (``u = -K X``)."""
    return PAPER_K_SINGLE if rig.kind == "single" else PAPER_K_DOUBLE


def designed_gains(rig: RigConfig) -> tuple[float, ...]:
    """``lqr_design(rig).gains``: for a rig whose design is committed
    (:mod:`hil.control.design_data`: the presets) its K, looked up by the design inputs
    as lists of floats (the same key, the same doubles) without numpy; any other is
    :func:`lqr_design`'s (numpy, the cache or python-control). Made once per rig
    (:meth:`RigConfig.derived`): a campaign's runs of one rig look it up once.

    Raises:
        ConfigError: the design table is invalid.
    """
    return rig.derived("designed_gains", _designed_gains)


def _designed_gains(rig: RigConfig) -> tuple[float, ...]:
    a, b = design_rows(rig)
    entry = design_data.lqr(a, b, rig.lqr.q_diag, rig.lqr.r, rig.period_s)
    if entry is not None and len(entry["K"]) == 1 and len(entry["K"][0]) == len(a):
        return tuple(float(v) for v in entry["K"][0])
    return lqr_design(rig).gains


def closed_loop_eigenvalues(rig: RigConfig, K: tuple[float, ...]) -> np.ndarray:
    """Discrete closed-loop eigenvalues of ``Ad - Bd K`` on the rig's nominal model."""
    import numpy as np

    d = lqr_design(rig)
    k = np.asarray(K, dtype=np.float64).reshape(1, -1)
    return np.linalg.eigvals(np.asarray(d.Ad) - np.asarray(d.Bd) @ k)


def gains_for(rig: RigConfig, gains: str) -> tuple[float, ...]:
    """K from the chosen source (``designed`` LQR, or the ``paper``'s).

    Raises:
        ConfigError: unknown source.
    """
    if gains == "designed":
        return designed_gains(rig)
    if gains == "paper":
        return paper_gains(rig)
    raise ConfigError(f"--gains must be one of {', '.join(GAIN_SOURCES)}, got {gains!r}")


def pidnnc_config(
    rig: RigConfig,
    K: tuple[float, ...],
    *,
    eta: float | None = None,
    eta_mode: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> PidnncConfig:
    """The PIDNNC of the rig: initial weights from K, the rest from ``[pidnnc]``,
    then CLI overrides (``eta``, ``eta_mode``, any other field in ``overrides``).
    ``d_input = "auto"`` (the default) is eq (3) on the errors with the ``[estimator]``
    backward difference, and the estimator's velocities with any other estimator.

    Raises:
        ConfigError: an invalid ``[pidnnc]`` key or value.
    """
    table = dict(rig.table("pidnnc"))
    allowed = {
        "nodes",
        "eta_mode",
        "eta",
        "adaptive_fraction",
        "eta_max",
        "weight_clamp",
        "w_eps",
        "history_init",
        "d_input",
    }
    unknown = set(table) - allowed
    if unknown:
        raise ConfigError(f"{rig.source} [pidnnc]: unknown key(s) {', '.join(sorted(unknown))}")
    if eta is not None:
        table["eta"] = eta
    if eta_mode is not None:
        table["eta_mode"] = eta_mode
    table.update(overrides or {})
    if table.get("d_input", "auto") == "auto":
        # The D node differentiates e itself (eq (3)) when the estimate is the same
        # backward difference; with a filtered or model-based estimate it takes that.
        kind = rig.table("estimator").get("kind", "backward_difference")
        table["d_input"] = (
            "error_difference" if kind == "backward_difference" else "velocity_estimate"
        )
    # A run starts bumpless unless the rig asks for the paper's zero history (issue #9
    # item 7: the paper's history clamps the first command at u_max for one cycle).
    table.setdefault("history_init", "first-sample")
    if isinstance(table.get("nodes"), list):
        table["nodes"] = tuple(table["nodes"])
    weights = pidnnc_initial_weights(K, rig.period_s)
    return PidnncConfig(
        period_s=rig.period_s,
        output_names=rig.output_names,
        output_units=tuple(e.unit for e in rig.encoders[: rig.n_outputs]),
        w1=weights["w1"],
        w2=weights["w2"],
        w3=weights["w3"],
        **table,
    )


def build_controller(
    name: str,
    rig: RigConfig,
    *,
    eta: float | None = None,
    eta_mode: str | None = None,
    gains: str = "designed",
    overrides: Mapping[str, Any] | None = None,
) -> Controller:
    """Build the named controller (``lqr`` or ``pidnnc``) for ``rig``.

    Raises:
        ConfigError: unknown controller or invalid settings.
    """
    K = gains_for(rig, gains)
    if name == "lqr":
        if eta is not None or eta_mode is not None:
            raise ConfigError("--eta and --eta-mode apply to --controller pidnnc only")
        return LqrController(K, design=lqr_design(rig) if gains == "designed" else None)
    if name == "pidnnc":
        return Pidnnc(pidnnc_config(rig, K, eta=eta, eta_mode=eta_mode, overrides=overrides))
    raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


def design_report(rig: RigConfig) -> dict[str, Any]:
    """K, closed-loop eigenvalues and PIDNNC initial weights, JSON-serialisable."""
    d = lqr_design(rig)
    w = pidnnc_initial_weights(d.gains, rig.period_s)
    paper = paper_gains(rig)
    paper_eigs = closed_loop_eigenvalues(rig, paper)
    import numpy as np

    paper_radius = float(np.max(np.abs(paper_eigs)))
    return {
        "rig": rig.name,
        "kind": rig.kind,
        "period_s": rig.period_s,
        "states": list(state_names(rig)),
        "outputs": list(rig.output_names),
        "q_diag": list(rig.lqr.q_diag),
        "r": rig.lqr.r,
        "K": list(d.gains),
        "eigenvalues": [[float(e.real), float(e.imag)] for e in d.eigenvalues],
        "spectral_radius": d.spectral_radius,
        "w1": list(w["w1"]),
        "w2": list(w["w2"]),
        "w3": list(w["w3"]),
        "paper_K": list(paper),
        "paper_K_spectral_radius": paper_radius,
        "source": d.source,
        "notes": [
            f"design: {_SOURCES.get(d.source, d.source)}",
            f"paper's K as printed on this rig's nominal model: max |λ| = {paper_radius:.4f} "
            f"({'stable' if paper_radius < 1 else 'UNSTABLE'})",
        ],
    }
