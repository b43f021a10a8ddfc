"""The compiled sim's numbers: the parameter arrays of ``sim_backend/c/hil_sim.h``
(``HIL_SIM_P_*``, ``HIL_SIM_I_*``, ``HIL_SIM_OP_*``, ``HIL_SIM_OI_*``) from the Python
classes, every float the very one they computed (:class:`sim_backend.c_sim.CSim` hands
them to the library)."""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from typing import TYPE_CHECKING, Final

from sim_backend.card_types import pulse_windows
from sim_backend.params import AXIS_COUNT

if TYPE_CHECKING:  # a scenario without operator runs without sim_backend.operator
    from sim_backend.operator import ScriptedOperator
    from sim_backend.params import SimParams
    from sim_backend.plant_state import PlantState
    from sim_backend.pulse import PulseDisturbance

__all__ = ["MAX_PULSES", "operator_numbers", "sim_numbers"]

MAX_PULSES: Final = 16
"""Force pulses the compiled sim takes (``HIL_SIM_MAX_PULSES``)."""

_P_COUNT: Final = 50  # HIL_SIM_P_COUNT
_I_COUNT: Final = 57  # HIL_SIM_I_COUNT
_OP_COUNT: Final = 14  # HIL_SIM_OP_COUNT
_OI_COUNT: Final = 10  # HIL_SIM_OI_COUNT


def sim_numbers(
    params: SimParams,
    phys: PlantState,
    disturbances: Sequence[PulseDisturbance],
    lockstep: bool,
) -> tuple[
    ctypes.Array[ctypes.c_double], ctypes.Array[ctypes.c_int64], ctypes.Array[ctypes.c_double]
]:
    """The plant's and the card's numbers (``HIL_SIM_P_*``), the integer settings
    (``HIL_SIM_I_*``) and the pulses' forces, of ``phys`` at its initial state.

    Raises:
        ValueError: more than :data:`MAX_PULSES` pulses.
    """
    sv = phys.servo
    model = phys.model
    hj = [*model._hj, 0.0][:2]
    djj = [*model._djj, 0.0][:2]
    th = [*phys._th, 0.0][:2]
    thd = [*phys._thd, 0.0][:2]
    encoders = list(phys.encoders)[:AXIS_COUNT]
    pad = AXIS_COUNT - len(encoders)
    values = [
        phys._h,
        1e6 / params.rk4_hz,
        phys._mtot,
        sv.velocity_gain_Ns_per_m,
        sv.force_max_N,
        sv.accel_max_mps2,
        sv.vel_max_mps,
        phys._tau,
        phys._e_half,
        phys._e_full,
        phys.rail.stop_m,
        phys.rail.limit_switch_m,
        *model.constants,
        *hj,
        *djj,
        phys._x,
        phys._xd,
        *th,
        *thd,
        *[e.counts_per_unit for e in encoders],
        *[0.0] * pad,
        *[e.noise_counts for e in encoders],
        *[0.0] * pad,
    ]
    if len(values) != _P_COUNT:
        raise RuntimeError(f"hil_sim: {len(values)} parameters, the library takes {_P_COUNT}")
    pulses = pulse_windows(disturbances, params.rk4_hz)
    if len(pulses) > MAX_PULSES:
        raise ValueError(f"the compiled sim takes at most {MAX_PULSES} pulses")
    ints = [phys.n_links, int(lockstep), params.substeps_per_period, len(encoders)]
    ints += [e.offset_counts for e in encoders] + [0] * pad
    ints.append(len(pulses))
    for start, end, on_pole, _force in pulses:
        ints += [start, end, int(on_pole)]
    ints += [0] * (_I_COUNT - len(ints))
    dp = (ctypes.c_double * _P_COUNT)(*values)
    ip = (ctypes.c_int64 * _I_COUNT)(*ints)
    forces = (ctypes.c_double * MAX_PULSES)(*[p[3] for p in pulses])
    return dp, ip, forces


def operator_numbers(
    operator: ScriptedOperator, rk4_hz: float
) -> tuple[ctypes.Array[ctypes.c_double], ctypes.Array[ctypes.c_int64]]:
    """A scripted operator's numbers (``HIL_SIM_OP_*``) and ticks (``HIL_SIM_OI_*``), the
    ticks rounded as :class:`sim_backend.operator.Hands` rounds them."""
    r, p, w = operator.pole_raise, operator.switch_push_off, operator.pole_swing
    op = [0.0] * _OP_COUNT
    oi = [0] * _OI_COUNT
    if r is not None:
        op[0:5] = [
            r.t_start_s,
            r.raise_s,
            r.target_rad,
            r.stiffness_Nm_per_rad,
            r.damping_Nms_per_rad,
        ]
        oi[0:5] = [
            1,
            round(r.t_start_s * rk4_hz),
            round(r.t_release_s * rk4_hz),
            int(r.release_s is not None),
            round(r.release_s * rk4_hz) if r.release_s is not None else 0,
        ]
    if p is not None:
        op[5:8] = [p.force_N, p.clear_m, p.rest_mps]
        oi[5:7] = [1, round(p.delay_s * rk4_hz)]
    if w is not None:
        upper = w.amplitude_rad if w.upper_rad is None else w.upper_rad
        op[8:14] = [
            w.t_start_s,
            w.amplitude_rad,
            upper,
            w.move_s,
            w.stiffness_Nm_per_rad,
            w.damping_Nms_per_rad,
        ]
        oi[7:10] = [1, round(w.t_start_s * rk4_hz), round(w.t_release_s * rk4_hz)]
    return (ctypes.c_double * _OP_COUNT)(*op), (ctypes.c_int64 * _OI_COUNT)(*oi)
