"""The studies beside the paper's figures (issue #15): Theorem 1's adaptive learning rate
with its cap derived from the weights' margin, and the velocity estimates.

* :func:`run_adaptive` derives each scenario rig's cap
  (:func:`hil.control.adaptive_eta.derive_cap`: the design model's weight margin and the
  errors of the LQR's run without disturbance, the run whose gains the weights start from),
  then runs the adaptive PIDNNC with the pulse at that cap (rounded down to 1-2-5) and at
  :data:`ADAPTIVE_CAP_FACTORS` times it, with :data:`ADAPTIVE_FRACTIONS` of the bound at the
  smallest and the largest cap, and once without the pulse at the cap itself.
* :func:`run_estimators` runs the LQR and the PIDNNC at η* with each velocity estimate of
  :data:`~hil.campaigns.experiments.settings.ESTIMATOR_SETUPS`, without and with the pulse.

Both add to the :class:`~hil.campaigns.experiments.scenarios.Results` of
:func:`~hil.campaigns.experiments.scenarios.run_all` (whose runs they reuse).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from hil.campaigns.experiments.scenarios import Results, Runner, Scenario
from hil.campaigns.experiments.settings import ESTIMATOR_SETUPS, Kind
from hil.control.adaptive_eta import derive_cap
from hil.control.design import lqr_design

__all__ = ["ADAPTIVE_CAP_FACTORS", "ADAPTIVE_FRACTIONS", "run_adaptive", "run_estimators"]

#: The adaptive runs' caps, in multiples of the derived (rounded) cap.
ADAPTIVE_CAP_FACTORS: tuple[float, ...] = (1.0, 10.0, 100.0, 1000.0)

#: The fractions of the Theorem-1 bound tried at the smallest and the largest cap (0.5, the
#: ΔV-minimising midpoint, at every cap).
ADAPTIVE_FRACTIONS: tuple[float, ...] = (0.1, 0.5, 1.0)

_KINDS: tuple[Kind, ...] = ("single", "double")


def run_adaptive(runner: Runner, res: Results) -> None:
    """Derive each rig's cap into ``res.caps`` and run the adaptive PIDNNC into
    ``res.adaptive`` (see the module docstring).

    Raises:
        ConfigError: a design or the cap derivation fails.
        BackendUnavailable, HilError: a run could not start.
        RunLogError: a log cannot be read.
    """
    s = res.settings
    for kind in _KINDS:
        lqr = res.figures["3a" if kind == "single" else "6a"][0]  # the LQR, no pulse
        rig = res.rigs[kind]
        design = lqr_design(rig)
        cap = derive_cap(design.Ad, design.Bd, design.gains, rig.period_s, -np.asarray(lqr.y))
        res.caps[kind] = cap

        def scn(eta_max: float, fraction: float, pulse: bool, kind: Kind = kind) -> Scenario:
            return Scenario(
                kind,
                "pidnnc",
                None,
                s.duration_s,
                s.pulse if pulse else None,
                s.initial_angle_rad,
                eta_mode="adaptive",
                eta_max=eta_max,
                adaptive_fraction=fraction,
            )

        runs = []
        for i, factor in enumerate(ADAPTIVE_CAP_FACTORS):
            edge = i in (0, len(ADAPTIVE_CAP_FACTORS) - 1)
            for fraction in ADAPTIVE_FRACTIONS if edge else (0.5,):
                runs.append(runner.run(scn(cap.rounded * factor, fraction, True)))
        runs.append(runner.run(scn(cap.rounded, 0.5, False)))
        res.adaptive[kind] = runs


def run_estimators(runner: Runner, res: Results) -> None:
    """Run the LQR and the PIDNNC at η* with each velocity estimate, without and with the
    pulse, into ``res.estimators`` (the backward-difference runs are the figures' own).

    Raises:
        BackendUnavailable, HilError: a run could not start.
        RunLogError: a log cannot be read.
    """
    s = res.settings
    for kind in _KINDS:
        runs = []
        controllers: tuple[tuple[Literal["lqr", "pidnnc"], float | None], ...] = (
            ("lqr", None),
            ("pidnnc", res.eta_best[kind]),
        )
        for estimator in ESTIMATOR_SETUPS:
            for controller, eta in controllers:
                for pulse in (None, s.pulse):
                    runs.append(
                        runner.run(
                            Scenario(
                                kind,
                                controller,
                                eta,
                                s.duration_s,
                                pulse,
                                s.initial_angle_rad,
                                estimator=estimator,
                            )
                        )
                    )
        res.estimators[kind] = runs
