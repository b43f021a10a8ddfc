"""hil's own controllers as plug-ins: the factories that pyproject.toml registers in the
``hil.controllers`` entry-point group, called like any other
(``factory(model, settings)``, :mod:`hil.control.controllers.plugin`).

Their settings (``[controller.lqr]``, ``[controller.pidnnc]``) are what ``hil run``'s
``--gains``, ``--eta`` and ``--eta-mode`` set; the PIDNNC's own table stays ``[pidnnc]``
(docs/rig-file.md), and ``eta`` / ``eta_mode`` here override it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from hil.control.controllers.base import Controller
from hil.rig.specs import Choice, Num

if TYPE_CHECKING:
    from hil.control.controllers.plugin import DesignModel

__all__ = ["lqr", "pidnnc"]

_GAINS = Choice(
    ("designed", "paper"),
    default="designed",
    doc="initial gains: the LQR designed from `[lqr]`, or the paper's K",
)


def lqr(model: DesignModel, settings: Mapping[str, Any]) -> Controller:
    """``u = -K x_hat`` with the designed (``[lqr]``) or the paper's K.

    Raises:
        ConfigError: the design fails.
    """
    from hil.control.design import build_controller

    return build_controller("lqr", model.rig, gains=settings.get("gains", "designed"))


lqr.name = "lqr"  # type: ignore[attr-defined]
lqr.settings = {"gains": _GAINS}  # type: ignore[attr-defined]


def pidnnc(model: DesignModel, settings: Mapping[str, Any]) -> Controller:
    """The paper's PIDNNC, initial weights from K, the rest from ``[pidnnc]`` (with
    ``eta``, ``eta_mode`` and ``history_init`` here overriding it).

    Raises:
        ConfigError: an invalid ``[pidnnc]`` table or setting.
    """
    from hil.control.design import build_controller

    history = settings.get("history_init")
    return build_controller(
        "pidnnc",
        model.rig,
        eta=settings.get("eta"),
        eta_mode=settings.get("eta_mode"),
        gains=settings.get("gains", "designed"),
        overrides={"history_init": history} if history is not None else None,
    )


pidnnc.name = "pidnnc"  # type: ignore[attr-defined]
pidnnc.settings = {  # type: ignore[attr-defined]
    "gains": _GAINS,
    "eta": Num(-1.0e6, 1.0e6, required=False, doc="fixed learning rate (overrides [pidnnc])"),
    "eta_mode": Choice(("fixed", "adaptive"), required=False, doc="overrides [pidnnc]"),
    "history_init": Choice(("first-sample", "paper"), required=False, doc="overrides [pidnnc]"),
}
