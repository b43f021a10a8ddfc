"""hil/control/controllers: pure discrete-time controllers (no I/O), and the public
controller plug-in API (docs/controllers.md).

``LqrController`` (``u = -K x_hat``) and ``Pidnnc`` (the paper's PID-like
neural network controller), both implementing
:class:`hil.control.controllers.base.Controller`. A controller of one's own imports what
it needs from here: :class:`Measurement`, :class:`ControlOutput`, :class:`DesignModel`
(what it designs itself from) and the setting specifications :class:`Num`,
:class:`Choice`, :class:`Text` and :class:`Array` of its ``[controller.<name>]`` table.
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
from hil.control.controllers.plugin import DesignModel
from hil.rig.specs import Array, Choice, Num, Text

__all__ = [
    "PAPER_K_DOUBLE",
    "PAPER_K_SINGLE",
    "PAPER_PERIOD_S",
    "Array",
    "Choice",
    "ControlOutput",
    "Controller",
    "DesignModel",
    "LqrController",
    "LqrDesign",
    "Measurement",
    "Num",
    "Pidnnc",
    "PidnncConfig",
    "Text",
    "design_lqr",
    "pidnnc_initial_weights",
]
