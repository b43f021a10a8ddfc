"""What a run did: :class:`RunSummary`, filled by :class:`hil.control.loop.ControlLoop` and
printed by ``hil run`` (``hil.cli.ui``); re-exported by :mod:`hil.control.loop`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RunSummary"]


@dataclass
class RunSummary:
    """What a run did. Angles in rad, positions in m, times in µs."""

    cycles: int = 0
    duration_s: float = 0.0
    max_abs_x_m: float = 0.0
    final_x_m: float = math.nan
    rms_theta_rad: tuple[float, ...] = ()
    events: list[dict[str, Any]] = field(default_factory=list)
    late_p99_us: float = 0.0
    late_max_us: float = 0.0
    compute_median_us: float = 0.0
    compute_p99_us: float = 0.0
    missed_deadlines: int = 0
    saturated_cycles: int = 0
    stop_kind: str | None = None
    stop_message: str | None = None
    #: cycles without valid feedback (the previous command was held)
    missed_feedback: int = 0
    #: error frames the card's transport saw (CAN bus errors, a card gone bus-off)
    bus_errors: int = 0
    #: PIDNNC cycles whose Theorem-1 bound was defined, and those of them on which the
    #: adaptive cap ``eta_max`` bound η (``/controller`` ``eta_capped``)
    eta_bound_cycles: int = 0
    eta_capped_cycles: int = 0
    #: the PIDNNC's ``eta_mode`` (``fixed``, ``adaptive``; None for another controller)
    eta_mode: str | None = None
    #: how the run left the drive: ``disabled`` (disable acknowledged), ``estop`` (the
    #: disable failed, an EStop was acknowledged), ``unconfirmed`` (neither was: only
    #: the card's watchdog stops it), ``not_enabled`` (no enable was ever sent)
    drive_at_end: str = ""
    #: controller steps longer than their budget (hil.control.controllers.plugin), and
    #: the longest step, µs
    step_overruns: int = 0
    step_max_us: float = 0.0
