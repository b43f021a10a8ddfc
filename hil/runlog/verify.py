"""``hil replay --verify``: every logged command recomputed offline, compared bit for bit.

:func:`verify` rebuilds the estimator, the controller and the safety limits from the
run's metadata (:mod:`hil.runlog.rebuild`), feeds them the logged ``/feedback`` outputs
``y`` (with a tuned run's ``/tuning`` changes applied at the cycles the loop applied them)
and checks that every logged ``/command`` (``u``, ``u_raw``, ``saturated``) comes out
*bit for bit* the same. Floats are compared by their IEEE-754 bits (:func:`same_float`);
JSON stores floats with ``repr`` so they survive the round trip exactly.

Nothing here prints; :mod:`hil.cli.logs` does.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

from hil.control.tuning import TUNING_TOPIC, applied_changes
from hil.runlog.contents import COUNTERFACTUAL_MODE, require_host_log, run_metadata, stop_event
from hil.runlog.mcap_read import RunLog, RunLogError
from hil.runlog.rebuild import (
    ReplayStop,
    controller_from_log,
    estimator_from_log,
    replay_commands,
    rig_from_log,
    start_from_log,
)

__all__ = ["Divergence", "VerifyResult", "same_float", "verify"]

_DOUBLE: Final = struct.Struct("<d")


def same_float(a: Any, b: Any) -> bool:
    """True if ``a`` and ``b`` are numbers with identical IEEE-754 double bits.

    Unlike ``==`` this tells ``0.0`` from ``-0.0`` and treats equal NaNs as the same.
    """
    if isinstance(a, bool) or isinstance(b, bool):
        return False
    if not isinstance(a, int | float) or not isinstance(b, int | float):
        return False
    return _DOUBLE.pack(float(a)) == _DOUBLE.pack(float(b))


@dataclass(frozen=True)
class Divergence:
    """The first cycle where the replay does not reproduce the log.

    Attributes:
        k: cycle index.
        field: ``u``, ``u_raw``, ``saturated``, ``trip`` (the replay tripped where the
            log has a command), ``missing_command`` or ``missing_feedback``.
        logged: the logged value (None if absent).
        replayed: the recomputed value (None if absent; the trip text for ``trip``).
    """

    k: int
    field: str
    logged: Any
    replayed: Any

    def describe(self) -> str:
        """One line: the cycle and both values (floats with ``repr``, i.e. all digits)."""
        return f"cycle k={self.k}: {self.field} logged {self.logged!r}, replayed {self.replayed!r}"


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :func:`verify`.

    Attributes:
        ok: every logged command was reproduced bit for bit.
        cycles: commands compared and found identical (before any divergence).
        divergence: the first difference, or None.
        end: how the replay ended, in words.
        truncated: the log file was truncated.
        logged_stop: the run's logged stop/trip event, if any.
        replay_stop: the trip the replay met, if any.
    """

    ok: bool
    cycles: int
    divergence: Divergence | None
    end: str
    truncated: bool
    logged_stop: dict[str, Any] | None = None
    replay_stop: ReplayStop | None = None


def _by_k(messages: Sequence[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    for m in messages:
        if isinstance(m.get("k"), int):
            out.setdefault(int(m["k"]), m)
    return out


def verify(runlog: RunLog) -> VerifyResult:
    """Check every logged command against an offline replay of the run, bit for bit.

    A run that ended in a trip has feedback without a command for its last cycle(s): the
    replay must stop there too (or at least not produce a command the log lacks). A
    counterfactual file (metadata ``mode``) is replayed open-loop, as it was made.

    Raises:
        RunLogError: a ``hil sim`` log; the log lacks the metadata, or has no
            feedback/commands to verify.
        ConfigError: the metadata does not describe a rebuildable run.
    """
    require_host_log(runlog, "hil replay --verify")
    meta = run_metadata(runlog)
    rig = rig_from_log(runlog)
    controller = controller_from_log(runlog)
    estimator = estimator_from_log(runlog, rig)
    feedback = runlog.topic("/feedback")
    commands = _by_k(runlog.topic("/command"))
    if not feedback or not commands:
        raise RunLogError(f"{runlog.path}: no /feedback and /command messages to verify")
    open_loop = meta.get("mode") == COUNTERFACTUAL_MODE
    start = start_from_log(runlog, rig)  # a counterfactual of a phased run has them too
    # A tuned run's changes, at the cycles the loop applied them (hil.control.tuning).
    tuning = applied_changes(runlog.topic(TUNING_TOPIC))
    cycles, stops = replay_commands(
        feedback, controller, estimator, rig, open_loop=open_loop, start=start, tuning=tuning
    )
    final_stop = stops[-1] if stops and not stops[-1].continued else None
    logged_stop = stop_event(runlog)
    checked = 0
    replayed_ks: set[int] = set()
    last_cmd_k = max(commands)

    def result(div: Divergence | None, end: str) -> VerifyResult:
        return VerifyResult(
            ok=div is None,
            cycles=checked,
            divergence=div,
            end=end,
            truncated=runlog.truncated,
            logged_stop=logged_stop,
            replay_stop=final_stop,
        )

    for cyc in cycles:
        replayed_ks.add(cyc.k)
        cmd = commands.get(cyc.k)
        if cmd is None:
            if cyc.k < last_cmd_k:
                return result(Divergence(cyc.k, "missing_command", None, cyc.u), "")
            continue  # after the last logged command: the run stopped or the file was cut
        for name, replayed in (("u", cyc.u), ("u_raw", cyc.u_raw)):
            if not same_float(cmd.get(name), replayed):
                return result(Divergence(cyc.k, name, cmd.get(name), replayed), "")
        if cmd.get("saturated") is not cyc.saturated:
            return result(Divergence(cyc.k, "saturated", cmd.get("saturated"), cyc.saturated), "")
        checked += 1
    if final_stop is not None and final_stop.k in commands:
        cmd = commands[final_stop.k]
        trip = f"safety trip {final_stop.kind}: {final_stop.message}"
        return result(Divergence(final_stop.k, "trip", cmd.get("u"), trip), "")
    missing = sorted(set(commands) - replayed_ks)
    if missing:
        return result(
            Divergence(missing[0], "missing_feedback", commands[missing[0]].get("u"), None), ""
        )
    return result(None, _end_text(runlog, final_stop, logged_stop, len(feedback), checked))


def _end_text(
    runlog: RunLog,
    final_stop: ReplayStop | None,
    logged_stop: dict[str, Any] | None,
    n_feedback: int,
    checked: int,
) -> str:
    logged = f"{logged_stop['kind']}" if logged_stop is not None else None
    if final_stop is not None:
        text = f"replay stops at cycle k={final_stop.k} with trip '{final_stop.kind}'"
        if logged is not None:
            same = "as logged" if logged == final_stop.kind else f"logged: '{logged}'"
            text += f" ({same})"
        return text
    extra = n_feedback - checked
    if runlog.truncated and logged is None:
        # The recorder never closed the file: the run went on past what was recovered.
        text = "file truncated: the rest of the run is not in the file"
        if extra > 0:
            text += f" ({extra} last feedback sample(s) without their command)"
        return text
    if extra > 0:
        why = f"run stopped: '{logged}'" if logged is not None else "no stop event"
        text = f"{extra} last feedback sample(s) without a command ({why})"
    else:
        text = f"run stopped: '{logged}'" if logged is not None else "run complete"
    if runlog.truncated:
        text += "; file truncated"
    return text
