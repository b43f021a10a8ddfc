"""``hil replay --controller``: another controller run open loop over the logged feedback.

:func:`counterfactual` runs it (the commands it computes were never applied, so the
feedback does not react to them) and compares its commands with the logged ones
(:func:`compare_commands`); :func:`write_counterfactual` stores the result as a new MCAP
run log, itself verifiable with ``hil replay --verify``.

Nothing here prints; :mod:`hil.cli.logs` does.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.control.tuning import TUNABLES, TUNING_TOPIC, AppliedChange, applied_changes
from hil.errors import HilError
from hil.runlog.contents import COUNTERFACTUAL_MODE, require_host_log, run_metadata
from hil.runlog.mcap_read import RunLog, RunLogError
from hil.runlog.rebuild import (
    ReplayedCycle,
    ReplayStop,
    estimator_from_log,
    replay_commands,
    rig_from_log,
    start_from_log,
)
from hil.runlog.recording import RUN_METADATA, McapRecorder
from hil.runlog.verify import same_float

__all__ = [
    "Comparison",
    "CounterfactualResult",
    "compare_commands",
    "counterfactual",
    "write_counterfactual",
]


@dataclass(frozen=True)
class Comparison:
    """Commands of two controllers over the same cycles, m/s^2.

    Attributes:
        cycles: number of cycles compared (both have a command).
        rms_a: RMS of the first (original) commands.
        rms_b: RMS of the second (counterfactual) commands.
        rms_difference: RMS of ``b - a``.
        max_abs_difference: ``max |b - a|``.
        max_difference_k: the cycle of that maximum (None if no cycles).
        correlation: Pearson correlation of a and b (NaN if either is constant).
        identical: every pair is bit-for-bit identical and no cycle is missing.
    """

    cycles: int
    rms_a: float
    rms_b: float
    rms_difference: float
    max_abs_difference: float
    max_difference_k: int | None
    correlation: float
    identical: bool


def compare_commands(a: Mapping[int, float], b: Mapping[int, float]) -> Comparison:
    """Compare two command sequences keyed by cycle ``k`` over their common cycles."""
    ks = sorted(set(a) & set(b))
    identical = set(a) == set(b) and all(same_float(a[k], b[k]) for k in ks)
    if not ks:
        nan = math.nan
        return Comparison(0, nan, nan, nan, nan, None, nan, identical)
    ua = np.asarray([a[k] for k in ks], dtype=np.float64)
    ub = np.asarray([b[k] for k in ks], dtype=np.float64)
    diff = ub - ua
    i_max = int(np.argmax(np.abs(diff)))
    sa = float(np.std(ua))
    sb = float(np.std(ub))
    corr = math.nan
    if sa > 0.0 and sb > 0.0:
        corr = float(np.mean((ua - ua.mean()) * (ub - ub.mean())) / (sa * sb))
    return Comparison(
        cycles=len(ks),
        rms_a=float(np.sqrt(np.mean(ua * ua))),
        rms_b=float(np.sqrt(np.mean(ub * ub))),
        rms_difference=float(np.sqrt(np.mean(diff * diff))),
        max_abs_difference=float(abs(diff[i_max])),
        max_difference_k=ks[i_max],
        correlation=corr,
        identical=identical,
    )


@dataclass(frozen=True)
class CounterfactualResult:
    """Outcome of :func:`counterfactual`.

    Attributes:
        controller: ``describe()`` of the counterfactual controller.
        original_controller: the run's controller description (None if absent).
        cycles: the recomputed cycles.
        stops: trips met (a ``continued`` saturation trip, or the one that ended it).
        comparison: original commands (a) vs counterfactual (b).
        limits_applied: the run's live changes of its rig limits (``safety.*``), applied
            here at the cycles the loop applied them: the clamp in force is the rig's,
            whichever controller runs.
        left_out: the run's live changes of its own controller (``pidnnc.*``,
            ``lqr.*``), not applied: this controller's settings are the ones asked for.
    """

    controller: dict[str, Any]
    original_controller: dict[str, Any] | None
    cycles: list[ReplayedCycle]
    stops: list[ReplayStop]
    comparison: Comparison
    limits_applied: tuple[AppliedChange, ...] = ()
    left_out: tuple[AppliedChange, ...] = ()


def counterfactual(
    runlog: RunLog,
    controller_name: str,
    *,
    eta: float | None = None,
    eta_mode: str | None = None,
    gains: str = "designed",
) -> CounterfactualResult:
    """Run another controller, open loop, over the logged feedback.

    The controller (a name, ``FILE.py:Class`` or ``package.module:Class``) is built by
    :func:`hil.control.controllers.plugin.build` for the run's rig, its settings from the
    logged rig's ``[controller.<name>]``; the estimator is the run's, and so are the phases
    of a ``--start catch`` or ``swing-up`` run (the start sequence's command until the
    handover, where this controller takes over). Only the feedback cycles the original run
    accepted are used: the replay stops where the safety check of the logged outputs trips.
    A tuned run's changes of its rig limits are applied at their cycles; its changes of
    its own controller are not (:class:`CounterfactualResult`'s ``left_out``).

    Raises:
        RunLogError: a ``hil sim`` log; the log lacks the metadata or feedback.
        ConfigError: invalid controller settings or rig.
    """
    # control's import is slow; only when needed
    from hil.control.controllers.plugin import build

    require_host_log(runlog, "hil replay --controller")
    rig = rig_from_log(runlog)
    controller = build(controller_name, rig, eta=eta, eta_mode=eta_mode, gains=gains)
    estimator = estimator_from_log(runlog, rig)
    feedback = runlog.topic("/feedback")
    if not feedback:
        raise RunLogError(f"{runlog.path}: no /feedback messages to replay")
    # A run with phases (--start catch, swing-up): the same phases, driven by the logged
    # feedback; the other controller takes over at the same handover.
    start = start_from_log(runlog, rig)
    changes = applied_changes(runlog.topic(TUNING_TOPIC))
    limits = tuple(c for c in changes if TUNABLES[c.name].applies_to == "any")
    cycles, stops = replay_commands(
        feedback, controller, estimator, rig, open_loop=True, start=start, tuning=limits
    )
    original = {
        int(c["k"]): float(c["u"])
        for c in runlog.topic("/command")
        if isinstance(c.get("k"), int) and isinstance(c.get("u"), int | float)
    }
    comparison = compare_commands(original, {c.k: c.u for c in cycles})
    orig_desc = run_metadata(runlog).get("controller")
    return CounterfactualResult(
        controller=controller.describe(),
        original_controller=dict(orig_desc) if isinstance(orig_desc, Mapping) else None,
        cycles=cycles,
        stops=stops,
        comparison=comparison,
        limits_applied=limits,
        left_out=tuple(c for c in changes if c not in limits),
    )


def _strip(payload: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in payload.items() if k != "log_time_ns"}


def write_counterfactual(
    runlog: RunLog, result: CounterfactualResult, out_path: str | Path
) -> Path:
    """Write the counterfactual as an MCAP run log.

    It holds the original ``/feedback``, the counterfactual's ``/command`` and
    ``/controller``, the original commands as ``/original/command``, ``/events``
    saying it is an open-loop counterfactual, and the ``/tuning`` records of the limit
    changes it applied (so that ``hil replay --verify`` of it applies them too). Its
    ``"run"`` metadata is the original's with ``controller`` replaced,
    ``mode = "open-loop counterfactual"`` and a ``counterfactual`` record (source file,
    original controller).

    Raises:
        HilError: the output cannot be written (or would overwrite the input).
    """
    out = Path(out_path)
    if out.resolve() == Path(runlog.path).resolve():
        raise HilError(f"refusing to overwrite the input log {runlog.path}")
    meta = run_metadata(runlog)
    meta["controller"] = result.controller
    meta["mode"] = COUNTERFACTUAL_MODE
    meta["counterfactual"] = {
        "source": str(runlog.path),
        "source_truncated": runlog.truncated,
        "original_controller": result.original_controller,
        "note": "open loop: these commands were never applied; /feedback is the original run's",
    }
    encoded = {k: json.dumps(v) for k, v in meta.items()}
    first_ns = result.cycles[0].log_time_ns if result.cycles else 0
    try:
        with McapRecorder(out) as rec:
            rec.metadata(RUN_METADATA, encoded)
            rec.write(
                "/events",
                first_ns,
                {
                    "t": 0.0,
                    "kind": "counterfactual",
                    "message": f"{COUNTERFACTUAL_MODE} of {runlog.path} with "
                    f"{result.controller.get('type')}",
                },
            )
            # In log-time order: each before the first cycle it is in force at.
            limit_ks = {(c.k, c.name) for c in result.limits_applied}
            limit_records = [
                r
                for r in runlog.topic(TUNING_TOPIC)
                if r.get("status") == "applied" and (r.get("k"), r.get("name")) in limit_ks
            ]
            cmd_by_k = {int(c["k"]): c for c in runlog.topic("/command") if "k" in c}
            by_k = {c.k: c for c in result.cycles}
            stops = {s.k: s for s in result.stops}
            for fb in runlog.topic("/feedback"):
                k = int(fb["k"])
                ns = int(fb.get("log_time_ns", first_ns))
                while limit_records and int(limit_records[0]["k"]) <= k:
                    record = limit_records.pop(0)
                    rec.write(TUNING_TOPIC, int(record.get("log_time_ns", ns)), _strip(record))
                rec.write("/feedback", ns, _strip(fb))
                cyc = by_k.get(k)
                if cyc is not None:
                    rec.write("/controller", ns, {"k": k, "t": cyc.t_s, **cyc.internals})
                    rec.write(
                        "/command",
                        ns,
                        {
                            "k": k,
                            "t": cyc.t_s,
                            "u": cyc.u,
                            "u_raw": cyc.u_raw,
                            "saturated": cyc.saturated,
                        },
                    )
                orig = cmd_by_k.get(k)
                if orig is not None:
                    rec.write("/original/command", ns, _strip(orig))
                stop = stops.get(k)
                if stop is not None:
                    what = "would trip (open loop, continued)" if stop.continued else "trip"
                    rec.write(
                        "/events",
                        ns,
                        {
                            "t": float(fb.get("t", 0.0)),
                            "kind": stop.kind,
                            "message": f"{what}: {stop.message}",
                            # a trip the open-loop replay carried on past is no stop
                            "level": "warning" if stop.continued else "error",
                        },
                    )
    except OSError as err:
        raise HilError(f"cannot write {out}: {err.strerror or err}") from err
    return out
