"""Designs committed as data, so that no result of the presets depends on the LAPACK build.

python-control's ``dlqr`` and ``dlqe`` (SciPy's Riccati solvers on LAPACK) give the same
design to about 1e-11 relative on different builds, but not bit for bit, and the double
rig's learning amplifies a last-digit difference of K into another run. So every design
the presets and the paper reproduction use is computed once and committed in
``designs.json`` (package data): the LQR (``K``, ``Ad``, ``Bd``, the Riccati solution
``S``, the closed-loop eigenvalues, the PIDNNC's initial weights and the weights'
stability margin that derives the adaptive η cap) and the Kalman observer (``Ad``,
``Bd``, the gain ``M``, the error dynamics' eigenvalues).

A committed design is used only when its recorded inputs equal the asked ones bit for bit
(the design model's A and B are closed-form arithmetic, the same on every machine); any
other input, such as a rig file of the user's own, is designed at run time and cached
(:mod:`hil.control.design_cache`). ``tests/hil/control/test_design_data.py`` checks every
committed value against a fresh python-control design (relative 1e-9) and that every
design of the presets and of the reproduction's scenario rigs is found here.

Regenerate (only when a preset's design inputs change; say so in the commit)::

    python tools/design_data.py --write
"""

from __future__ import annotations

import json
import logging
import pkgutil
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

__all__ = [
    "DATA_FILE",
    "FORMAT",
    "load_all",
    "lqr",
    "lqr_inputs",
    "observer",
    "observer_inputs",
    "weight_margin",
]

log = logging.getLogger(__name__)

#: The package-data file with the committed designs.
DATA_FILE: Final = "designs.json"
#: Bump when the file's layout changes.
FORMAT: Final = 1


def lqr_inputs(
    a: npt.NDArray[np.float64] | list[list[float]],
    b: npt.NDArray[np.float64] | list[list[float]],
    q: tuple[float, ...],
    r: float,
    t: float,
) -> dict[str, Any]:
    """The exact inputs of an LQR design, as recorded (JSON keeps every double exactly).
    ``a`` and ``b`` may be lists of rows of floats (:func:`hil.control.design.design_rows`)."""
    return {
        "A": _rows(a),
        "B": _rows(b),
        "q_diag": [float(v) for v in q],
        "r": float(r),
        "period_s": float(t),
    }


def observer_inputs(
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    t: float,
    accel_noise: tuple[float, ...],
    measurement_noise: tuple[float, ...],
    input_noise: float,
) -> dict[str, Any]:
    """The exact inputs of a Kalman observer design, as recorded."""
    return {
        "A": _rows(a),
        "B": _rows(b),
        "period_s": float(t),
        "accel_noise": [float(v) for v in accel_noise],
        "measurement_noise": [float(v) for v in measurement_noise],
        "input_noise": float(input_noise),
    }


def _rows(m: Any) -> list[list[float]]:
    """A matrix as ``np.asarray(m, dtype=np.float64).tolist()`` gives it; a list of rows
    of Python floats (the same doubles) without numpy."""
    if isinstance(m, list) and all(
        isinstance(row, list) and all(v.__class__ is float for v in row) for row in m
    ):
        return [list(row) for row in m]
    import numpy as np

    rows: list[list[float]] = np.asarray(m, dtype=np.float64).tolist()
    return rows


def _key(inputs: dict[str, Any]) -> str:
    # json.dumps writes each float as its shortest repr, which reads back to the same
    # double: equal keys are bit-equal inputs.
    return json.dumps(inputs, sort_keys=True)


@lru_cache(maxsize=1)
def load_all() -> dict[str, Any]:
    """The whole committed file (``{"format", "made_with", "lqr": [...], "observer": [...]}``);
    an unreadable or foreign file counts as empty (and is logged): designs are then made at
    run time, as for any rig."""
    try:
        # read through the package's loader, as importlib.resources would, but without
        # importing tempfile and zipfile with it: every run's start-up pays for an import
        raw = pkgutil.get_data("hil.control", DATA_FILE)
        if raw is None:
            raise OSError("the package's loader reads no data files")
        data = json.loads(raw.decode("utf-8"))
    except (OSError, ValueError) as err:
        log.warning("committed designs %s unreadable (%s); designing at run time", DATA_FILE, err)
        return {"format": FORMAT, "lqr": [], "observer": []}
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        log.warning("committed designs %s have another format; designing at run time", DATA_FILE)
        return {"format": FORMAT, "lqr": [], "observer": []}
    return data


@lru_cache(maxsize=1)
def _index() -> dict[tuple[str, str], dict[str, Any]]:
    data = load_all()
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for section in ("lqr", "observer"):
        for entry in data.get(section, []):
            out[(section, _key(entry["inputs"]))] = entry
    return out


def lqr(
    a: npt.NDArray[np.float64] | list[list[float]],
    b: npt.NDArray[np.float64] | list[list[float]],
    q: tuple[float, ...],
    r: float,
    t: float,
) -> dict[str, Any] | None:
    """The committed LQR design of exactly these inputs (``K``, ``Ad``, ``Bd``, ``S``,
    ``eigenvalues``, ``name``, ...), or None."""
    return _index().get(("lqr", _key(lqr_inputs(a, b, q, r, t))))


def observer(
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    t: float,
    accel_noise: tuple[float, ...],
    measurement_noise: tuple[float, ...],
    input_noise: float,
) -> dict[str, Any] | None:
    """The committed observer design of exactly these inputs (``Ad``, ``Bd``, ``M``,
    ``eigenvalues``), or None."""
    inputs = observer_inputs(a, b, t, accel_noise, measurement_noise, input_noise)
    return _index().get(("observer", _key(inputs)))


def weight_margin(
    ad: npt.NDArray[np.float64], bd: npt.NDArray[np.float64], k: npt.NDArray[np.float64], t: float
) -> dict[str, Any] | None:
    """The committed weight margin (:func:`hil.control.adaptive_eta.weight_margin` with its
    default search) of the LQR design whose ``Ad``, ``Bd``, ``K`` and period are exactly
    these, or None."""
    import numpy as np

    ad_l = np.asarray(ad, dtype=np.float64).tolist()
    bd_l = np.asarray(bd, dtype=np.float64).reshape(-1, 1).tolist()
    k_l = np.asarray(k, dtype=np.float64).ravel().tolist()
    for entry in load_all().get("lqr", []):
        if (
            entry["inputs"]["period_s"] == float(t)
            and entry["K"][0] == k_l
            and entry["Ad"] == ad_l
            and entry["Bd"] == bd_l
            and "weight_margin" in entry
        ):
            margin: dict[str, Any] = entry["weight_margin"]
            return margin
    return None
