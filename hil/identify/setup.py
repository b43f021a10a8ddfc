"""The model space of a rig file: what :mod:`hil.identify.model` starts from."""

from __future__ import annotations

from typing import Any

from hil.errors import ConfigError
from hil.identify.model import ModelSpace
from hil.rig.config import RigConfig
from sim_backend.params import PlantParams, RailParams, ServoParams

__all__ = ["model_space", "sim_operator"]


def model_space(rig: RigConfig) -> ModelSpace:
    """The model of ``rig`` as the fit starts from it: its ``[model]`` (else ``[plant]``),
    ``[servo]``, ``[rail]``, the period and ``[sim] rk4_hz``.

    Raises:
        ConfigError: a table that is not a valid plant, servo or rail.
    """
    try:
        plant = PlantParams.from_dict(rig.design_table(), "model")
        servo = ServoParams.from_dict(rig.table("servo"))
        rail = RailParams.from_dict(rig.table("rail"))
    except ValueError as err:
        raise ConfigError(f"{rig.source}: {err}") from err
    rk4_hz = float(rig.table("sim").get("rk4_hz", 1000.0))
    return ModelSpace(plant, servo, rail, rig.period_s, rk4_hz)


def sim_operator(specs: tuple[str, ...]) -> Any:
    """The simulated card's scripted operator of ``--operator`` strings
    (:func:`sim_backend.operator.parse_operator`): the person who swings the pendulum on
    the simulated rig. The procedure itself never sees it.

    Raises:
        ConfigError: a bad action.
    """
    from sim_backend.operator import parse_operator

    try:
        return parse_operator(specs)
    except ValueError as err:
        raise ConfigError(str(err)) from err
