"""The two generated documents: ``paper-reproduction.md`` (:func:`render_reproduction`) and
``paper-gains.md`` (:func:`render_gains_report`).

The words are Jinja templates in ``templates/`` (package data); this module gathers the
numbers they show and renders them. Template conventions: ``{% filter para %}`` joins a
paragraph written over several lines into one line; numbers are formatted with the filters
of :mod:`hil.campaigns.experiments.formatting` (``m``, ``mm``, ``pct``, ``eta``, ``eigs``,
and ``fmt(spec)`` for an f-string format spec). Undefined template names raise
(``StrictUndefined``), so a renamed attribute cannot silently print as nothing.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jinja2

from hil.campaigns.experiments.discussion import relation, rig_discussions, rig_study
from hil.campaigns.experiments.formatting import (
    eig_list,
    fmt_eta,
    fmt_m,
    fmt_mm,
    fmt_pct,
    fmt_spec,
)
from hil.campaigns.experiments.gains import (
    GainCheck,
    GainVariant,
    gain_eigenvalues,
    paper_gain_analysis,
)
from hil.campaigns.experiments.scenarios import Results, ScenarioRun, all_runs
from hil.campaigns.experiments.settings import (
    EFFECT_THRESHOLD_M,
    ESTIMATOR_LABELS,
    FILTER_CUTOFF_HZ,
    FINE_ENCODER_SCALE,
    PAPER_ETA,
    PAPER_FIGURES,
    RECOVERY_BAND_M,
)
from hil.control.design import design_matrices, lqr_design
from hil.rig.config import RigConfig, load_rig

#: The command named in the documents' header line. The same whichever front end ran
#: (``hil experiment paper`` or ``tools/reproduce_paper.py``): the pages are compared byte
#: for byte with the committed ones.
DEFAULT_GENERATOR = "hil experiment paper --out docs"


def _paragraph(text: str) -> str:
    """The non-blank lines of ``text``, stripped and joined by one space, then a newline."""
    return " ".join(line.strip() for line in text.splitlines() if line.strip()) + "\n"


@functools.cache
def _environment() -> jinja2.Environment:
    # Markdown, not HTML: nothing to escape. trim_blocks/lstrip_blocks let block tags sit on
    # lines of their own without leaving blank lines or indentation in the output.
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("hil.campaigns.experiments", "templates"),
        autoescape=False,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )
    env.filters.update(
        para=_paragraph,
        fmt=fmt_spec,
        m=fmt_m,
        mm=fmt_mm,
        pct=fmt_pct,
        eta=fmt_eta,
        eigs=eig_list,
    )
    env.globals.update(
        relation=relation,
        paper_eta=PAPER_ETA,
        effect_threshold_mm=EFFECT_THRESHOLD_M * 1e3,
        recovery_band_mm=RECOVERY_BAND_M * 1e3,
        fine_encoder_scale=FINE_ENCODER_SCALE,
        estimator_labels=ESTIMATOR_LABELS,
        filter_cutoff_hz=FILTER_CUTOFF_HZ,
    )
    return env


def _render(template: str, **context: Any) -> str:
    return _environment().get_template(template).render(**context)


def _paper_cells(kind: str, with_values: bool) -> dict[str, str]:
    """The paper's figures for the run tables, keyed ``<controller>_offset``/``_max``."""
    if not with_values:
        return {}
    f = PAPER_FIGURES[kind]
    cells = {"lqr_offset": f"{f['lqr_offset_m']:g}", "pidnnc_offset": f"{f['pidnnc_offset_m']:g}"}
    if "lqr_max_m" in f:
        cells["lqr_max"] = f"{f['lqr_max_m']:g}"
        cells["pidnnc_max"] = f"{f['pidnnc_max_m']:g}"
    return cells


def _link_masses_kg(links: Sequence[Mapping[str, Any]]) -> list[float]:
    return [float(link["mass_kg"]) for link in links]


def _preset_cap(kind: str) -> float | None:
    value = load_rig(kind).table("pidnnc").get("eta_max")
    return float(value) if isinstance(value, int | float) else None


def render_reproduction(res: Results, generator: str = DEFAULT_GENERATOR) -> str:
    """``paper-reproduction.md`` for the runs ``res``.

    Args:
        res: every run, with its figure files (:func:`hil.campaigns.experiments.figures.
            write_figures` fills ``res.figure_files``).
        generator: the command named in the header line.

    The page holds nothing that depends on when or where it was made (no date, no run
    time): the same runs give the same bytes.

    Raises:
        KeyError: ``res`` lacks a run or a figure file the report shows.
        jinja2.TemplateError: a template is broken (a bug, not bad input).
    """
    rigs = [
        {
            "kind": kind,
            "bias": res.biases[kind],
            "offset_deg": math.degrees(res.biases[kind].offset_rad),
            "model_masses_kg": _link_masses_kg(rig.table("model")["links"]),
            "plant_masses_kg": _link_masses_kg(rig.table("plant")["links"]),
        }
        for kind, rig in res.rigs.items()
    ]
    sweep_tables = [
        (kind, lqr, sorted(res.sweeps[kind], key=lambda r: r.scenario.eta or 0.0))
        for kind, lqr in (("single", res.figures["3b"][0]), ("double", res.figures["6b"][0]))
    ]
    single = res.rigs["single"]
    text = _render(
        "paper-reproduction.md.j2",
        res=res,
        generator=generator,
        n_runs=sum(1 for _ in all_runs(res)),
        servo_bandwidth_hz=float(single.table("servo").get("bandwidth_hz", 0.0)),
        period_s=single.period_s,
        rigs=rigs,
        paper_cells=_paper_cells,
        sweep_tables=sweep_tables,
        rig_discussions=rig_discussions(res),
        studies=[rig_study(res, kind, _preset_cap(kind)) for kind in ("single", "double")]
        if res.adaptive and res.estimators
        else [],
    )
    return text.rstrip() + "\n"


@dataclass(frozen=True)
class _SingleRigPolynomial:
    """The single rig's design model and the characteristic-polynomial argument.

    Attributes:
        a: θ'' coefficient of θ, 1/s².
        d: θ'' coefficient of θ' (joint damping), 1/s.
        b: θ'' coefficient of u, rad/m.
        K: the paper's K as printed.
        minus_a_kxdot: −a k_ẋ, the s¹ coefficient with the printed K.
        flipped_coefficients: s³ … s⁰ coefficients with k_ẋ's sign flipped.
    """

    a: float
    d: float
    b: float
    K: tuple[float, ...]
    minus_a_kxdot: float
    flipped_coefficients: tuple[float, ...]


@dataclass(frozen=True)
class _GainsRig:
    """One rig's part of the gains page: each gain variant with its check, the stable
    ones, the single rig's polynomial and the run with the paper's K (if any)."""

    kind: str
    preset: str
    rows: list[tuple[GainVariant, GainCheck]]
    stable: list[GainCheck]
    single: _SingleRigPolynomial | None
    paper_k_run: ScenarioRun | None


def _gains_rig(kind: str, rig: RigConfig, paper_k_run: ScenarioRun | None) -> _GainsRig:
    checks = paper_gain_analysis(rig)
    designed = lqr_design(rig)
    rows = [
        (
            GainVariant("designed LQR", "the default", designed.gains),
            gain_eigenvalues(rig, designed.gains),
        ),
        *((c.variant, c) for c in checks),
    ]
    single = None
    if kind == "single":
        a, b = design_matrices(rig)
        k = checks[0].variant.K
        aa = float(a[3, 2])
        bb = float(b[3, 0])
        single = _SingleRigPolynomial(
            a=aa,
            d=float(a[3, 3]),
            b=bb,
            K=k,
            minus_a_kxdot=-aa * k[1],
            flipped_coefficients=(
                k[1] * -1 + bb * k[3],
                k[0] + bb * k[2] - aa,
                aa * k[1],
                -aa * k[0],
            ),
        )
    return _GainsRig(
        kind=kind,
        preset=rig.name,
        rows=rows,
        stable=[c for c in checks if c.stable],
        single=single,
        paper_k_run=paper_k_run,
    )


def render_gains_report(
    rigs: Mapping[str, RigConfig],
    paper_k_runs: Mapping[str, ScenarioRun] | None = None,
    settle_s: float = 3.0,
    generator: str = DEFAULT_GENERATOR,
) -> str:
    """``docs/paper-gains.md``: the eigenvalue analysis of the paper's K on each rig.

    Args:
        rigs: the rigs by kind (normally the presets).
        paper_k_runs: optional sim runs of the paper's K as printed, by kind.
        settle_s: the time from which their angle statistics were taken, s.
        generator: the command named in the header line.

    Raises:
        ConfigError: a rig's design model is invalid.
    """
    runs = paper_k_runs or {}
    return _render(
        "paper-gains.md.j2",
        generator=generator,
        rigs=[_gains_rig(kind, rig, runs.get(kind)) for kind, rig in rigs.items()],
        settle_s=settle_s,
    )
