"""The paper's controller set-ups (section V-B) as ready-made configurations.

Both use the paper's gains with ``u = -K X``, the PD structure taught by LQR
(no integral node), the paper's period T = 0.005 s and a fixed learning rate.
The paper states ``eta = 0.001`` for the single pendulum only; the double's
rate is not given, so the same value is assumed (override it).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    PAPER_PERIOD_S,
    pidnnc_initial_weights,
)
from hil.control.controllers.pidnnc import PidnncConfig

__all__ = ["PAPER_ETA_SINGLE", "paper_double_config", "paper_single_config"]

#: The single-pendulum experiment's fixed learning rate (section V-B.1).
PAPER_ETA_SINGLE = 0.001


def paper_single_config(**overrides: Any) -> PidnncConfig:
    """PD PIDNNC from ``PAPER_K_SINGLE``, T = 0.005 s, fixed eta = 0.001.

    ``overrides`` replace any :class:`PidnncConfig` field (not the weights'
    derivation: pass ``w2``/``w3`` to override those).

    Raises:
        hil.errors.ConfigError: on an invalid override.
    """
    base = PidnncConfig(
        period_s=PAPER_PERIOD_S,
        nodes=("P", "D"),
        eta_mode="fixed",
        eta=PAPER_ETA_SINGLE,
        name="pidnnc-paper-single",
        **pidnnc_initial_weights(PAPER_K_SINGLE, PAPER_PERIOD_S),
    )
    return replace(base, **overrides) if overrides else base


def paper_double_config(**overrides: Any) -> PidnncConfig:
    """PD PIDNNC from ``PAPER_K_DOUBLE`` (the paper's initial weights), T = 0.005 s,
    fixed eta = 0.001 (assumed; the paper does not state it for the double).

    Raises:
        hil.errors.ConfigError: on an invalid override.
    """
    base = PidnncConfig(
        period_s=PAPER_PERIOD_S,
        nodes=("P", "D"),
        eta_mode="fixed",
        eta=PAPER_ETA_SINGLE,
        name="pidnnc-paper-double",
        **pidnnc_initial_weights(PAPER_K_DOUBLE, PAPER_PERIOD_S),
    )
    return replace(base, **overrides) if overrides else base
