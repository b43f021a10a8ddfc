"""How the paper experiments are run: the paper's figures and constants, the force pulse and
the run settings (:class:`ExperimentSettings`, one set for the documents, one for quick tests).

Leaf module of :mod:`hil.campaigns.experiments`: it imports nothing from its siblings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

PAPER_ETA = 1.0e-3

#: Recovery after a disturbance: back within this distance of the steady state, m.
RECOVERY_BAND_M = 0.005

#: The encoder-resolution check runs the scenario rig with this many times the counts.
FINE_ENCODER_SCALE = 100.0

#: A change of a cart figure smaller than this (m) counts as "no effect" in the discussion.
EFFECT_THRESHOLD_M = 0.001

#: The paper's reported cart figures (section V-B), metres.
PAPER_FIGURES: Mapping[str, Mapping[str, float]] = {
    "single": {"lqr_offset_m": 0.014, "pidnnc_offset_m": 0.006},
    "double": {
        "lqr_offset_m": 0.07,
        "lqr_max_m": 0.08,
        "pidnnc_offset_m": 0.05,
        "pidnnc_max_m": 0.06,
    },
}


Kind = Literal["single", "double"]

#: The filtered derivative's cutoff in the estimator comparison, Hz.
FILTER_CUTOFF_HZ = 20.0

#: The velocity estimates compared (``[estimator]`` settings, as ``--set`` paths), by name;
#: the observer with its defaults (docs/pidnnc.md, "Velocity estimates").
ESTIMATOR_SETUPS: Mapping[str, tuple[tuple[str, object], ...]] = {
    "backward_difference": (),
    "filtered_derivative": (
        ("estimator.kind", "filtered_derivative"),
        ("estimator.cutoff_hz", FILTER_CUTOFF_HZ),
    ),
    "observer": (("estimator.kind", "observer"),),
}

#: How the estimators are named in the tables and legends.
ESTIMATOR_LABELS: Mapping[str, str] = {
    "backward_difference": "backward difference",
    "filtered_derivative": f"filtered derivative {FILTER_CUTOFF_HZ:g} Hz",
    "observer": "Kalman observer",
}


@dataclass(frozen=True)
class Pulse:
    """A rectangular force pulse on the simulated plant (the host never sees it).

    Attributes:
        t_start_s: start, s of simulation time.
        width_s: duration, s.
        force_N: horizontal force, N (positive towards +x).
        target: ``"pole"`` (at the top link's tip) or ``"cart"`` (on the cart body).
    """

    t_start_s: float
    width_s: float
    force_N: float
    target: Literal["cart", "pole"] = "pole"

    @property
    def impulse_Ns(self) -> float:
        """Force times width, N s."""
        return self.force_N * self.width_s


@dataclass(frozen=True)
class ExperimentSettings:
    """How the experiments are run (one set for the full tool, one for quick tests).

    Attributes:
        quick: short runs for the tests (figures then mean little).
        duration_s: length of each figure/sweep run, s.
        pulse: the disturbance of Fig. 3(b)/6(b) and of the sweep.
        cart_pulse: a pulse on the cart body (one LQR run, to show why the pole is used).
        steady_window_s: the steady-state offset is the mean x over the last this many s.
        settle_s: RMS and max of the angles are taken from this time on, s.
        initial_angle_rad: start angle of every link, rad.
        link_mass_scale: true link mass and inertia over the design model's.
        sweep_etas: the learning rates of the sweep (both signs).
        long_duration_s: length of the long runs at the chosen eta (0: none), s.
        paper_gain_run_s: length of the sim runs of the paper's K as printed, s.
        seed: sim seed (encoder noise is off, so it only matters if a rig adds noise).
        expected_runs: how many runs the reproduction makes with these settings (for the
            progress display; tests/hil/campaigns/experiments/test_paper.py checks it).
    """

    quick: bool
    duration_s: float
    pulse: Pulse
    cart_pulse: Pulse
    steady_window_s: float
    settle_s: float
    initial_angle_rad: float = 0.02
    link_mass_scale: float = 1.1
    sweep_etas: tuple[float, ...] = ()
    long_duration_s: float = 0.0
    paper_gain_run_s: float = 10.0
    seed: int = 0
    expected_runs: int = 0

    @classmethod
    def full(cls) -> ExperimentSettings:
        """The settings of the committed documents (30 s runs, pulse at 10 s)."""
        decades = tuple(10.0**k for k in range(-3, 5))
        return cls(
            quick=False,
            duration_s=30.0,
            pulse=Pulse(10.0, 0.05, 0.1, "pole"),
            cart_pulse=Pulse(10.0, 0.1, 10.0, "cart"),
            steady_window_s=5.0,
            settle_s=3.0,
            sweep_etas=decades + tuple(-e for e in decades),
            long_duration_s=120.0,
            paper_gain_run_s=10.0,
            expected_runs=85,
        )

    @classmethod
    def quick_settings(cls) -> ExperimentSettings:
        """Short runs for tests: the same pipeline, numbers without meaning."""
        return cls(
            quick=True,
            duration_s=1.5,
            pulse=Pulse(0.75, 0.05, 0.1, "pole"),
            cart_pulse=Pulse(0.75, 0.1, 10.0, "cart"),
            steady_window_s=0.3,
            settle_s=0.5,
            sweep_etas=(1.0e-3, 1.0e2, -1.0e-3, -1.0e2),
            long_duration_s=0.0,
            paper_gain_run_s=1.0,
            expected_runs=59,
        )
