"""From the two experiments' records to the identified model: the staged fit.

1. **Free swing** (drive off): the link parameters that the encoders fix
   (:func:`hil.identify.model.link_param_names`), each joint's damping, the swing's initial
   angles and rates and the angle encoders' offsets. The starting point comes from the
   linearised model: the swing's frequencies (the spectrum's peaks) set the starting
   inertias, and a first pass on the first 30 % of the swing keeps the fit in the valley
   of the right period.
2. **Cart excitation** (drive on, pendulum hanging): the servo's bandwidth, the cart's
   mass and viscous and Coulomb friction and the links' scale
   (:data:`hil.identify.model.LINK_SCALE`: the servo's velocity loop feels the links'
   absolute first moments, the swing only their ratios), with the link parameters of
   step 1 (and the excitation's initial state, the cart's position included).
3. **Both records at once**, every parameter of steps 1 and 2 free, from their values:
   its Jacobian gives the joint covariance (a step alone would take the other step's
   values as exact), and the estimates with their intervals (:func:`_estimates`): the
   identifiable quantities (:func:`physical_combinations`, the servo, the friction, the
   linearised coefficients) get an interval, the parameters that carry them none.

Each step is fitted with the channels weighted by their spread, and the joint fit by the
steps' residual RMS (the noise level); without an excitation the swing is fitted a second
time so weighted, and its Jacobian gives the intervals (:mod:`hil.identify.fit`, the HAC
sandwich of :mod:`hil.identify.covariance`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.control.model import DesignParams, linear_model
from hil.identify.fit import Estimate, FitFailed, FitResult, Segment, fit, quality, residual_noise
from hil.identify.model import LINK_SCALE, ModelSpace, Param, link_param_names
from hil.identify.records import Record

__all__ = ["Identification", "identify_model", "linear_coefficients", "physical_combinations"]

log = logging.getLogger(__name__)

#: How far a fitted physical parameter may go from its start (a factor either way).
SPAN = 4.0
#: The swing moves the cart when its position spans more than this, m.
CART_MOVES_M = 0.001


@dataclass
class Identification:
    """What :func:`identify_model` found.

    Attributes:
        swing: the free swing's fit.
        excitation: the excitation's fit (None without an excitation record).
        final: the fit the estimates come from: both records at once (the swing's fit
            without an excitation).
        values: every parameter's value (plant, servo and nuisance), by name.
        estimates: the physical parameters' and derived quantities' estimates.
        quality: ``{record: {channel: (NRMSE fit %, VAF %)}}`` on held-out data.
        segments: the fitted segments.
        start: the starting values of the plant and servo parameters.
    """

    swing: FitResult
    excitation: FitResult | None
    final: FitResult
    values: dict[str, float]
    estimates: dict[str, Estimate]
    quality: dict[str, dict[int, tuple[float, float]]]
    segments: dict[str, Segment]
    start: dict[str, float]


def linear_coefficients(model_table: Mapping[str, object]) -> dict[str, float]:
    """The linearised link rows of a ``[model]``/``[plant]`` table: ``thetadd_i = sum_j
    a_ij theta_j + c_ii thetadot_i + b_i u`` (upright, the design's A and B), by name
    ``a11``, ``b1``, ``c11`` ... (1/s^2, 1/m, 1/s)."""
    A, B = linear_model(DesignParams.from_table(model_table))
    n = (A.shape[0] - 2) // 2
    out = {}
    for i in range(n):
        row = 3 + 2 * i
        for j in range(n):
            out[f"a{i + 1}{j + 1}"] = float(A[row, 2 + 2 * j])
        out[f"c{i + 1}{i + 1}"] = float(A[row, row])
        out[f"b{i + 1}"] = float(B[row, 0])
    return out


def physical_combinations(model_table: Mapping[str, Any]) -> dict[str, float]:
    """What the experiments fix of a ``[model]``/``[plant]`` table's plant (SI):
    ``total_mass_kg`` (cart and links), and per link ``J`` its first moment about its
    joint ``links.J.first_moment_kgm`` (``h_J = m_J c_J + L_J sum_{k>J} m_k``), its
    inertia about the joint ``links.J.pivot_inertia_kgm2`` (``D_JJ = I_J + m_J c_J^2 +
    L_J^2 sum_{k>J} m_k``) and its ``links.J.joint_viscous_Nms_per_rad``."""
    links = list(model_table["links"])
    masses = [float(lk["mass_kg"]) for lk in links]
    out = {"total_mass_kg": float(model_table["cart_mass_kg"]) + sum(masses)}
    for j, lk in enumerate(links):
        above = sum(masses[j + 1 :])
        m, c, ln = masses[j], float(lk["com_m"]), float(lk["length_m"])
        out[f"links.{j}.first_moment_kgm"] = m * c + ln * above
        out[f"links.{j}.pivot_inertia_kgm2"] = float(lk["inertia_kgm2"]) + m * c * c + ln**2 * above
        out[f"links.{j}.joint_viscous_Nms_per_rad"] = float(lk["joint_viscous_Nms_per_rad"])
    return out


#: The units of the physical combinations (:func:`physical_combinations`), by suffix.
_UNITS = {
    "total_mass_kg": "kg",
    "first_moment_kgm": "kg m",
    "pivot_inertia_kgm2": "kg m^2",
    "joint_viscous_Nms_per_rad": "N m s/rad",
}


#: The intervals the coverage campaign (docs/lab.md, ``tools/identify_coverage.py``, 20
#: seeded runs with encoder noise) found too narrow, by the number of links: they are not
#: claimed (the value is printed without one).
UNCALIBRATED: dict[int, dict[str, str]] = {
    1: {},
    2: {
        "total_mass_kg": "no interval: 16 of 20 covered in the campaign",
        "c11": "no interval: 17 of 20 covered in the campaign",
    },
}


def _estimates(space: ModelSpace, final: FitResult, excited: bool) -> dict[str, Estimate]:
    """The reported estimates: an interval (from ``final``'s covariance, the delta method
    for a function of the parameters) for what the data fix, the bare value of the
    parameters that carry it with the values kept at the preset (module docstring of
    :mod:`hil.identify.model`). Without an excitation the links' scale and the cart's
    friction are not fixed: only the linearised a and b coefficients get intervals."""
    out: dict[str, Estimate] = {}
    table = _model_table(space, final.values)

    def of(fn_key: str, source: Any) -> Any:
        return lambda vals: source(_model_table(space, vals))[fn_key]

    if excited:
        for key in physical_combinations(table):
            unit = _UNITS[key.rsplit(".", 1)[-1]]
            out[key] = final.derived(of(key, physical_combinations), key, unit)
        for key in ("servo.bandwidth_hz", "cart_viscous_Ns_per_m", "cart_coulomb_N"):
            out[key] = final.params[key]
    # the values that carry those, as the [model] table has them (realised, scaled)
    fitted = {p.name for p in final.free}
    carried = set(link_param_names(space.n_links))
    if excited:
        carried |= {f"links.{j}.mass_kg" for j in range(space.n_links)} | {"cart_mass_kg"}
    else:
        carried |= {f"links.{j}.joint_viscous_Nms_per_rad" for j in range(space.n_links)}
        carried |= fitted & {"cart_mass_kg", "cart_viscous_Ns_per_m", "cart_coulomb_N"}
    units = {"mass_kg": "kg", "com_m": "m", "inertia_kgm2": "kg m^2"}
    for name in sorted(carried, key=lambda k: (not k.startswith("links."), k)):
        if name.startswith("links."):
            _, j, key = name.split(".")
            value = float(table["links"][int(j)][key])
            unit = units.get(key, "N m s/rad")
        else:
            value = float(table[name] if name in table else final.values[name])
            unit = {"cart_mass_kg": "kg", "cart_viscous_Ns_per_m": "N s/m"}.get(name, "N")
        out[name] = Estimate.point(name, value, unit)
    for key in linear_coefficients(table):
        unit = {"a": "1/s^2", "b": "rad/m", "c": "1/s"}[key[0]]
        if key[0] == "c" and not excited:
            # the swing's decay is the joints' and the free cart's friction together, and
            # the cart's friction is the excitation's: the damping keeps the kept
            # friction's error (a bias no interval of the swing's would cover)
            out[key] = Estimate.point(key, linear_coefficients(table)[key], unit)
            continue
        out[key] = final.derived(of(key, linear_coefficients), key, unit)
    for key, why in UNCALIBRATED[space.n_links].items():
        if key in out and out[key].has_interval:
            out[key] = Estimate.point(key, out[key].value, out[key].unit, why)
    return out


def _model_table(space: ModelSpace, values: Mapping[str, float]) -> dict[str, Any]:
    plant, _servo = space.build(realise(values, space))
    return {
        "cart_mass_kg": plant.cart_mass_kg,
        "gravity_mps2": plant.gravity_mps2,
        "links": [
            {
                "mass_kg": lk.mass_kg,
                "length_m": lk.length_m,
                "com_m": lk.com_m,
                "inertia_kgm2": lk.inertia_kgm2,
                "joint_viscous_Nms_per_rad": lk.joint_viscous_Nms_per_rad,
            }
            for lk in plant.links
        ],
    }


def _peaks_hz(y: np.ndarray, period_s: float, n_peaks: int) -> list[float]:
    """The strongest spectral peaks of ``y`` (detrended, Hann window), Hz, ascending."""
    mean = float(np.nanmean(y))
    y = np.where(np.isfinite(y), y, mean) - mean  # a missed sample: the mean
    n = len(y)
    nfft = 1 << max(12, math.ceil(math.log2(8 * n)))
    spec = np.abs(np.fft.rfft(y * np.hanning(n), nfft))
    f = np.fft.rfftfreq(nfft, period_s)
    spec[f < 0.1] = 0.0
    peaks = []
    for _ in range(n_peaks):
        i = int(np.argmax(spec))
        if spec[i] <= 0:
            break
        peaks.append(float(f[i]))
        width = max(3, int(0.15 * f[i] / (f[1] - f[0])))
        spec[max(0, i - width) : i + width + 1] = 0.0
    return sorted(peaks)


def _hanging_hz(space: ModelSpace, values: Mapping[str, float]) -> np.ndarray:
    """The linearised model's hanging-mode frequencies, Hz (ascending)."""
    A, _ = linear_model(DesignParams.from_table(_model_table(space, values)))
    n = space.n_links
    rows = [2 + 2 * i for i in range(n)]
    ath = A[np.ix_([r + 1 for r in rows], rows)]
    # hanging: theta = pi + dtheta flips the sign of gravity's (and the coupling) terms
    ev = np.linalg.eigvals(ath)
    return np.sort(np.sqrt(np.abs(ev.real))) / (2 * math.pi)


def _start_links(space: ModelSpace, rec: Record, values: dict[str, float]) -> None:
    """Starting link parameters whose hanging frequencies match the swing's peaks."""
    from scipy.optimize import least_squares

    names = link_param_names(space.n_links)
    seen = _peaks_hz(rec.y[:, 1], rec.period_s, space.n_links)
    if space.n_links == 2:
        both = _peaks_hz(rec.y[:, 1] + rec.y[:, 2], rec.period_s, 2)
        seen = sorted(set(seen) | set(both))[:2] if len(seen) < 2 else seen
    if len(seen) < space.n_links:
        return
    base = np.array([values[n] for n in names])

    def mismatch(z: np.ndarray) -> np.ndarray:
        vals = dict(values)
        vals.update({n: float(b * math.exp(v)) for n, b, v in zip(names, base, z, strict=True)})
        try:
            hz = _hanging_hz(space, vals)
        except ValueError:
            return np.full(len(seen) + len(z), 1e3)
        return np.concatenate([np.log(hz / np.array(seen)) * 10.0, 0.1 * z])

    sol = least_squares(mismatch, np.zeros(len(names)), bounds=(-1.0, 1.0))
    for n, b, v in zip(names, base, sol.x, strict=True):
        values[n] = float(b * math.exp(v))
    log.info("start from the swing's peaks %s Hz: %s", seen, {n: values[n] for n in names})


def _rate0(y: np.ndarray, period_s: float) -> float:
    """The rate at the first sample: a line through the first few finite samples."""
    t = np.arange(min(len(y), 6)) * period_s
    head = y[: len(t)]
    ok = np.isfinite(head)
    if ok.sum() < 2:
        return 0.0
    return float(np.polyfit(t[ok], head[ok], 1)[0])


def _trim(rec: Record) -> Record:
    """The record from its first complete sample (a real-time host may miss one)."""
    ok = np.flatnonzero(np.all(np.isfinite(rec.y), axis=1))
    if len(ok) == 0:
        raise FitFailed(f"the {rec.name} record has no complete sample")
    return rec.window(int(ok[0])) if ok[0] > 0 else rec


def _nuisance(rec: Record, offsets: Mapping[str, float], cart: bool) -> list[Param]:
    out = []
    if cart:
        # the first sample's position is one noisy sample: the start is fitted, as the
        # rest of the state (a fixed one would bend the physics to absorb its error)
        x = rec.y[:, 0]
        out.append(Param(f"{rec.name}.x_0", float(np.nanmedian(x[:3])), unit="m"))
        out.append(Param(f"{rec.name}.xdot_0", _rate0(x, rec.period_s), unit="m/s"))
    for j in range(rec.n_links):
        th = rec.y[:, 1 + j] - offsets.get(f"theta{j + 1}_offset", 0.0)
        out.append(Param(f"{rec.name}.theta{j + 1}_0", float(th[0]), unit="rad"))
        out.append(Param(f"{rec.name}.thetadot{j + 1}_0", _rate0(th, rec.period_s), unit="rad/s"))
    return out


def _link_param(space: ModelSpace, name: str, value: float) -> Param:
    """A link parameter of the fit. An inertia is fitted as it is, and may go negative:
    with the kept masses and centres of mass the identified ratios may need that, and
    :func:`realise` moves the difference into the lower link's mass and centre of mass."""
    if "inertia" not in name:
        return _physical(name, value, "m")
    j = int(name.split(".")[1])
    plant = space.plant
    lk = plant.links[j]
    above = sum(x.mass_kg for x in plant.links[j + 1 :])
    rest = lk.mass_kg * lk.com_m**2 + lk.length_m**2 * above
    d = value + rest
    return Param(name, value, lower=-0.9 * rest, upper=SPAN * d, unit="kg m^2")


def _friction(values: Mapping[str, float], coulomb_max_N: float) -> list[Param]:
    """The cart's viscous and Coulomb friction as parameters of a fit."""
    return [
        Param(
            "cart_viscous_Ns_per_m",
            values["cart_viscous_Ns_per_m"],
            log=True,
            lower=1e-4,
            upper=100.0,
            unit="N s/m",
        ),
        Param(
            "cart_coulomb_N",
            min(values["cart_coulomb_N"], 0.9 * coulomb_max_N),
            log=True,
            lower=1e-4,
            upper=coulomb_max_N,
            unit="N",
        ),
    ]


def _physical(name: str, value: float, unit: str) -> Param:
    return Param(name, value, log=True, lower=value / SPAN, upper=value * SPAN, unit=unit)


def _two_pass(
    space: ModelSpace,
    seg: Segment,
    free: list[Param],
    fixed: dict[str, float],
    first_horizon: float = 1.0,
    fine: bool = True,
) -> FitResult:
    """A first fit weighted by the channels' spread (on the first ``first_horizon`` of the
    fitted part), then (``fine``) the fit weighted by its residuals' RMS, whose Jacobian
    gives the intervals. Without ``fine`` the first fit, with those RMS as its ``noise``
    (the start of the joint fit, which does the rest)."""
    angles = tuple(range(1, space.n_links + 1))
    rough = fit(space, [seg], free, fixed, horizon=first_horizon, tol=1e-4, project=angles)
    noise = {seg.name: residual_noise(seg, rough.sims[seg.name], first_horizon)}
    if not fine:
        rough.noise = noise
        return rough
    free = [_moved(p, rough.values[p.name]) for p in free]
    fixed = {**fixed, **{k: v for k, v in rough.values.items() if k.endswith("_offset")}}
    return fit(space, [seg], free, fixed, noise=noise, max_nfev=40, project=angles)


def _moved(p: Param, value: float) -> Param:
    return Param(p.name, value, p.log, p.lower, p.upper, p.unit)


def identify_model(
    space: ModelSpace, swing: Record, excitation: Record | None, *, holdout: float = 0.25
) -> Identification:
    """The staged fit (module docstring) on a free swing and (optionally) an excitation.

    Raises:
        FitFailed: a record too short, or a fit that does not determine the model.
    """
    n = space.n_links
    swing = _trim(swing)
    excitation = None if excitation is None else _trim(excitation)
    if swing.n < 200:
        raise FitFailed(f"the free swing has {swing.n} samples: at least 200 (1 s) are needed")
    start = {name: space.value(name) for name in link_param_names(n)}
    for j in range(n):
        start[f"links.{j}.joint_viscous_Nms_per_rad"] = max(
            space.value(f"links.{j}.joint_viscous_Nms_per_rad"), 1e-5
        )
    start["servo.bandwidth_hz"] = space.value("servo.bandwidth_hz")
    start["cart_viscous_Ns_per_m"] = max(space.value("cart_viscous_Ns_per_m"), 0.05)
    start["cart_coulomb_N"] = min(max(space.value("cart_coulomb_N"), 0.1), space.coulomb_max_N())
    values = dict(start)
    _start_links(space, swing.window(0, round(swing.n * (1 - holdout))), values)

    offsets = {
        f"theta{j + 1}_offset": float(np.nanmean(swing.y[:, 1 + j]) - math.pi) for j in range(n)
    }
    # The cart is free in the swing. When the swing moves it (a double pendulum's does,
    # against the Coulomb friction), its position and friction are part of the fit.
    x = swing.y[:, 0]
    cart_moves = bool(np.nanmax(x) - np.nanmin(x) > CART_MOVES_M)
    channels = tuple(range(n + 1)) if cart_moves else tuple(range(1, n + 1))
    seg_s = Segment(swing, channels, holdout=holdout, decimate=2)
    free = [_link_param(space, nm, values[nm]) for nm in link_param_names(n)]
    free += [
        Param(
            f"links.{j}.joint_viscous_Nms_per_rad",
            values[f"links.{j}.joint_viscous_Nms_per_rad"],
            log=True,
            lower=1e-7,
            upper=1.0,
            unit="N m s/rad",
        )
        for j in range(n)
    ]
    if cart_moves:
        # the cart's mass against the links' first moments: what the links' reaction
        # does to the free cart (the kept masses fix the scale of the links' part)
        free.append(_physical("cart_mass_kg", space.value("cart_mass_kg"), "kg"))
        free += _friction(values, space.coulomb_max_N())
    free += _nuisance(swing, offsets, cart=cart_moves)
    values.update(offsets)
    fixed = {k: v for k, v in values.items() if k not in {p.name for p in free}}
    # with an excitation the joint fit of both records follows: a first pass is its start
    res_s = _two_pass(space, seg_s, free, fixed, first_horizon=0.3, fine=excitation is None)
    values.update(res_s.values)
    segments = {"swing": seg_s}
    qual = {"swing": quality(seg_s, res_s.sims["swing"])}
    res_e = None
    final = res_s
    if excitation is not None:
        if excitation.n < 200:
            raise FitFailed(f"the excitation has {excitation.n} samples: at least 200 are needed")
        seg_e = Segment(excitation, tuple(range(n + 1)), holdout=holdout, decimate=2)
        # the cart's mass sets the servo's velocity loop (K_v / M_tot) and, with the
        # links' scale, their reaction on the cart: the excitation fixes both
        free_e = [
            _physical("servo.bandwidth_hz", values["servo.bandwidth_hz"], "Hz"),
            _physical(
                "cart_mass_kg", values.get("cart_mass_kg", space.value("cart_mass_kg")), "kg"
            ),
            _physical(LINK_SCALE, 1.0, ""),
        ]
        free_e += _friction(values, space.coulomb_max_N())
        offs = {k: values[k] for k in offsets}
        free_e += _nuisance(excitation, offs, cart=True)
        names_e = {p.name for p in free_e}
        fixed_e = {k: v for k, v in values.items() if k not in names_e}
        res_e = _two_pass(space, seg_e, free_e, fixed_e, first_horizon=0.5, fine=False)
        values.update(res_e.values)
        segments["excitation"] = seg_e
        # Both records at once, every parameter free: the stages' values are its start;
        # its Jacobian gives the joint covariance (a stage alone would take the other
        # stage's values as exact).
        seen: set[str] = set()
        free_j = []
        for p in [*free, *free_e]:
            if p.name not in seen:
                seen.add(p.name)
                free_j.append(_moved(p, values[p.name]))
        fixed_j = {k: v for k, v in values.items() if k not in seen}
        final = fit(
            space,
            [seg_s, seg_e],
            free_j,
            fixed_j,
            noise={"swing": res_s.noise["swing"], "excitation": res_e.noise["excitation"]},
            max_nfev=30,
            project=tuple(range(1, n + 1)),
        )
        values.update(final.values)
        qual["excitation"] = quality(seg_e, final.sims["excitation"])
        qual["swing"] = quality(seg_s, final.sims["swing"])
    final.values = dict(values)
    estimates = _estimates(space, final, excitation is not None)
    return Identification(res_s, res_e, final, values, estimates, qual, segments, start)


def realise(values: Mapping[str, float], space: ModelSpace) -> dict[str, float]:
    """``values`` with a physical lower link: if its fitted inertia is negative, the same
    ``h_1`` and ``D_11`` (what the encoders fix) with a positive inertia, moving the centre of
    mass (and the mass, keeping ``m_1 c_1``) towards the pivot, and the mass's change into
    the cart's (the moving mass ``M_tot`` stays)."""
    out = dict(values)
    name = "links.0.inertia_kgm2"
    inertia = out.get(name, space.value(name))
    if inertia >= 0:
        return out
    m = out.get("links.0.mass_kg", space.value("links.0.mass_kg"))
    c = out.get("links.0.com_m", space.value("links.0.com_m"))
    first = m * c  # h_1's own part
    second = inertia + m * c * c  # D_11's own part
    c_new = 0.95 * second / first
    out["links.0.com_m"] = c_new
    out["links.0.mass_kg"] = first / c_new
    out[name] = second - first * c_new
    # the moving mass (what the excitation fixes) stays: the cart takes the difference
    scale = out.get(LINK_SCALE, 1.0)
    cart = out.get("cart_mass_kg", space.value("cart_mass_kg"))
    out["cart_mass_kg"] = cart + scale * (m - out["links.0.mass_kg"])
    return out


def model_table(ident: Identification, space: ModelSpace) -> dict[str, Any]:
    """The identified ``[model]`` table (plain values, a physical realisation)."""
    table = _model_table(space, ident.values)
    table["cart_viscous_Ns_per_m"] = ident.values["cart_viscous_Ns_per_m"]
    table["cart_coulomb_N"] = ident.values["cart_coulomb_N"]
    return table
