"""hil/control/controllers: pure discrete-time controllers (no I/O).

``LqrController`` (``u = -K x_hat``) and ``Pidnnc`` (the paper's PID-like
neural network controller), both implementing
:class:`hil.control.controllers.base.Controller`.
"""

from hil.control.controllers.base import Controller, ControlOutput, Measurement
from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    PAPER_PERIOD_S,
    LqrController,
    LqrDesign,
    design_lqr,
    pidnnc_initial_weights,
)
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig

__all__ = [
    "PAPER_K_DOUBLE",
    "PAPER_K_SINGLE",
    "PAPER_PERIOD_S",
    "ControlOutput",
    "Controller",
    "LqrController",
    "LqrDesign",
    "Measurement",
    "Pidnnc",
    "PidnncConfig",
    "design_lqr",
    "pidnnc_initial_weights",
]
