"""Live tuning: settings a person changes during a run, as QUARC and tview allow.

The tunable settings are rig-file keys (:data:`TUNABLES`): the PIDNNC's learning rate and
its mode (``pidnnc.eta``, ``pidnnc.eta_mode``, ``pidnnc.adaptive_fraction``,
``pidnnc.eta_max``), the LQR's weights (``lqr.q_diag``, ``lqr.r``) and the command clamp
``safety.u_max_mps2`` (lower only: never above the run's rig file). A :class:`Tuner` takes
a request from any thread (the live view's Foxglove parameters,
:mod:`hil.runlog.live_params`, or a script: :meth:`Tuner.schedule`) and answers it at
once:

* the value is checked where every setting is: the rig with the change is parsed again
  (:func:`hil.rig.config.parse_rig`: the schema's type and range, the cross-checks), and
  a PIDNNC setting then by :class:`~hil.control.controllers.pidnnc.PidnncConfig`
  (adaptive mode needs ``eta_max``); an unknown name, a setting of another controller or
  a ``u_max_mps2`` above the file's is refused too;
* a change of the LQR's weights is re-designed there and then, never on the loop's
  thread: python-control's ``dlqr`` on the rig's model (the design of ``hil design``), in
  a process of its own during a run (:class:`hil.control.lqr_designer.LqrDesigner`); a
  design that fails is
  refused as ``tune_failed``;
* an accepted change waits in :attr:`Tuner.pending` for the loop, which applies it
  between two cycles (:meth:`Tuner.apply_pending`, after the cycle's stop checks: never
  inside a cycle, never once the drive is being stopped). It is logged there: an event
  ``tune`` on ``/events`` with the old and the new value and the cycle from which it is
  in force, and a ``/tuning`` record (the value as JSON text, the LQR's new ``K``), which
  ``hil replay --verify`` applies at the same cycle (:func:`apply_change`, the one
  function both use, so that a tuned run verifies bit for bit);
* a refused change changes nothing; it is logged at the next cycle boundary as a
  ``tune_refused`` (or ``tune_failed``) event and a ``/tuning`` record with the reason.

Controllers stay pure objects: a change is a call of their own between two cycles
(:meth:`~hil.control.controllers.pidnnc.Pidnnc.retune`,
:meth:`~hil.control.controllers.lqr.LqrController.set_gains`,
:meth:`~hil.control.safety.SafetyMonitor.set_u_max`).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Final, Protocol

from hil.control.controllers.base import Controller
from hil.control.controllers.lqr import LqrController, LqrDesign
from hil.control.controllers.pidnnc import TUNABLE_FIELDS, Pidnnc, PidnncConfig
from hil.control.lqr_designer import LqrDesigner
from hil.control.safety import SafetyMonitor
from hil.errors import ConfigError, HilError
from hil.rig.config import RigConfig, parse_rig
from hil.rig.specs import RigFileError

__all__ = [
    "TUNABLES",
    "TUNING_TOPIC",
    "AppliedChange",
    "Tunable",
    "Tuner",
    "Verdict",
    "applied_changes",
    "apply_change",
    "tunables_for",
    "tunables_markdown",
]

log = logging.getLogger(__name__)

#: The run log's topic of the changes (applied and refused).
TUNING_TOPIC: Final = "/tuning"


@dataclass(frozen=True)
class Tunable:
    """A setting that can change during a run.

    Attributes:
        name: its rig-file path, ``table.key`` (the Foxglove parameter's name).
        kind: ``number``, ``string`` or ``numbers`` (an array), for the parameter's type.
        applies_to: ``pidnnc``, ``lqr`` or ``any`` (every controller).
        doc: what it is, with its unit.
    """

    name: str
    kind: str
    applies_to: str
    doc: str

    @property
    def table(self) -> str:
        """The rig-file table."""
        return self.name.split(".", 1)[0]

    @property
    def key(self) -> str:
        """The key in its table."""
        return self.name.split(".", 1)[1]


TUNABLES: Final[Mapping[str, Tunable]] = {
    t.name: t
    for t in (
        Tunable("pidnnc.eta", "number", "pidnnc", "the fixed learning rate η"),
        Tunable("pidnnc.eta_mode", "string", "pidnnc", "η fixed, or adaptive (Theorem 1)"),
        Tunable("pidnnc.adaptive_fraction", "number", "pidnnc", "adaptive: η's share of the bound"),
        Tunable("pidnnc.eta_max", "number", "pidnnc", "adaptive: the cap on η's size"),
        Tunable("lqr.q_diag", "numbers", "lqr", "LQR state weights, diag(Q)"),
        Tunable("lqr.r", "number", "lqr", "LQR input weight R, (m/s^2)^-2"),
        Tunable("safety.u_max_mps2", "number", "any", "command clamp, m/s^2 (lower only)"),
    )
}
"""Every tunable setting, by name (the module docstring)."""

assert {t.key for t in TUNABLES.values() if t.table == "pidnnc"} == set(TUNABLE_FIELDS)


def tunables_markdown() -> str:
    """The tunable settings as a markdown table, each with the range the rig schema gives
    it (docs/live-tuning.md carries it; a test keeps the two equal)."""
    from hil.rig.schema import spec_at

    rows = ["| parameter | controller | range (the rig schema's) | meaning |", "|---|---|---|---|"]
    for t in TUNABLES.values():
        spec = spec_at(t.name.split("."))
        bounds = spec.bounds() if spec is not None and hasattr(spec, "bounds") else ""
        if t.name == "safety.u_max_mps2":
            bounds += ", at most the run's rig file's"
        who = "every" if t.applies_to == "any" else t.applies_to
        rows.append(f"| `{t.name}` | {who} | {bounds} | {t.doc} |")
    return "\n".join(rows) + "\n"


def _inner(controller: Controller) -> Any:
    """The controller a :class:`~hil.control.controllers.plugin.GuardedController` wraps
    (the controller itself otherwise)."""
    return getattr(controller, "inner", controller)


def _family(controller: Controller) -> str:
    inner = _inner(controller)
    if isinstance(inner, Pidnnc):
        return "pidnnc"
    if isinstance(inner, LqrController):
        return "lqr"
    return "other"


def tunables_for(controller: Controller) -> tuple[str, ...]:
    """The names of :data:`TUNABLES` that apply to ``controller``'s run (an LQR whose K is
    not a design of ``[lqr]``, the paper's of ``--gains paper``, has no weights to tune)."""
    family = _family(controller)
    if family == "lqr" and _inner(controller).design is None:
        family = "other"
    return tuple(n for n, t in TUNABLES.items() if t.applies_to in (family, "any"))


def _json(value: Any) -> str:
    try:
        return json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        return json.dumps(repr(value))


def _show(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.10g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    return repr(value) if isinstance(value, str) else str(value)


def parse_tune(text: str) -> tuple[int, str, Any]:
    """``K:NAME=VALUE`` (``hil run --tune``) as ``(k, name, value)``; VALUE is read as a
    TOML value, as ``--set`` reads it. The value is checked when the run schedules it
    (a refusal is logged, as one from Foxglove is).

    Raises:
        ConfigError: not ``K:NAME=VALUE`` with K a cycle >= 0, or an unknown NAME.
    """
    from hil.rig.config import parse_assignment
    from hil.rig.specs import suggest

    head, sep, rest = text.partition(":")
    if not sep or not head.strip().isdigit() or "=" not in rest:
        raise ConfigError(f"--tune expects K:NAME=VALUE (K a cycle >= 0), got {text!r}")
    name, value = parse_assignment(rest)
    if name not in TUNABLES:
        raise ConfigError(
            f"--tune {text!r}: no tunable setting {name!r}{suggest(name, TUNABLES)}; "
            f"tunable: {', '.join(TUNABLES)}"
        )
    return int(head), name, value


@dataclass(frozen=True)
class AppliedChange:
    """A change as the loop applies it (and the replay from the log's ``/tuning``).

    Attributes:
        k: the first cycle it is in force (applied just before that cycle).
        name: one of :data:`TUNABLES`.
        value: the new value (a float, a string, a list of floats).
        gains: the LQR's re-designed K (``lqr.*``), else None.
    """

    k: int
    name: str
    value: Any
    gains: tuple[float, ...] | None = None

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> AppliedChange:
        """From a logged ``/tuning`` record whose ``status`` is ``applied``.

        Raises:
            ConfigError: the record is not one.
        """
        name = record.get("name")
        k = record.get("k")
        if name not in TUNABLES or not isinstance(k, int) or not isinstance(record.get("new"), str):
            raise ConfigError(f"a /tuning record that cannot be replayed: {dict(record)!r}")
        try:
            value = json.loads(record["new"])
        except ValueError as err:
            raise ConfigError(f"/tuning at k={k}: 'new' is not JSON: {err}") from err
        gains = record.get("K")
        lqr = TUNABLES[str(name)].table == "lqr"
        if lqr and not (
            isinstance(gains, list)
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in gains)
        ):
            raise ConfigError(f"/tuning at k={k}: {name} without the re-designed K")
        k_gains = tuple(float(v) for v in gains) if lqr and isinstance(gains, list) else None
        return cls(k, str(name), value, k_gains)


def applied_changes(records: Iterable[Mapping[str, Any]]) -> list[AppliedChange]:
    """The applied changes of a log's ``/tuning`` records, in the order they were applied.

    Raises:
        ConfigError: an applied record that cannot be replayed.
    """
    return [AppliedChange.from_record(r) for r in records if r.get("status") == "applied"]


def apply_change(
    change: AppliedChange,
    controller: Controller,
    safety: SafetyMonitor,
    design: LqrDesign | None = None,
) -> None:
    """Put ``change`` in force, between two cycles: the loop's and the replay's one way.

    Raises:
        ConfigError: the controller does not take it (another kind, a bad value: a
            damaged log's).
    """
    tunable = TUNABLES[change.name]
    inner = _inner(controller)
    if tunable.table == "safety":
        try:
            safety.set_u_max(float(change.value))
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{change.name} at k={change.k}: {err}") from err
    elif tunable.table == "pidnnc":
        if not isinstance(inner, Pidnnc):
            raise ConfigError(f"{change.name} applies to the PIDNNC, not {type(inner).__name__}")
        inner.retune(replace(inner.config, **{tunable.key: change.value}))
    else:
        if not isinstance(inner, LqrController) or change.gains is None:
            raise ConfigError(f"{change.name} applies to the LQR, with its re-designed K")
        inner.set_gains(change.gains, design)


@dataclass(frozen=True)
class Verdict:
    """The answer to a request.

    Attributes:
        name: the setting asked for.
        value: the value it has now (the new one if accepted, else the old one; None for
            an unknown name).
        reason: why it was refused (None: accepted).
    """

    name: str
    value: Any
    reason: str | None = None

    @property
    def accepted(self) -> bool:
        """Whether the change will be applied at the next cycle boundary."""
        return self.reason is None


@dataclass(frozen=True)
class _Pending:
    """A tuning change waiting for its cycle (``due_k``): what was asked, where from, and
    what applying it will do (``change``, ``design``), or why it was refused."""

    name: str
    asked: Any
    source: str
    due_k: int  # applied (or logged) at the first boundary k >= due_k
    change: AppliedChange | None = None  # None: refused
    kind: str = "tune"  # or tune_refused, tune_failed
    reason: str = ""
    design: LqrDesign | None = None


class _Recorder(Protocol):
    """The run log, as the loop writes it (:class:`hil.control.loop.Recorder`)."""

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None: ...


#: The loop's ``/events`` writer: ``(k, t_s, kind, message)``.
EventWriter = Callable[[int, float, str, str], None]


class Tuner:
    """The live-tuning settings of one run (module docstring); thread-safe.

    Args:
        rig: the run's rig (after ``--set``): the ranges, and the ``u_max_mps2`` no change
            may exceed.
        controller: the run's controller (what it takes: :func:`tunables_for`).
        designer: where an LQR is re-designed (None: on the requesting thread, with
            :func:`hil.control.design.lqr_design`).
    """

    def __init__(
        self, rig: RigConfig, controller: Controller, *, designer: LqrDesigner | None = None
    ) -> None:
        self._rig = rig
        self._designer = designer
        self._doc: dict[str, Any] = rig.to_dict()["tables"]
        self._u_max_file = rig.safety.u_max_mps2
        self._controller = controller
        self._names = tunables_for(controller)
        self._request_lock = threading.Lock()
        self._queue_lock = threading.Lock()
        self._pidnnc: PidnncConfig | None = None
        inner = _inner(controller)
        values: dict[str, Any] = {"safety.u_max_mps2": rig.safety.u_max_mps2}
        if isinstance(inner, Pidnnc):
            self._pidnnc = inner.config
            values.update({f"pidnnc.{f}": getattr(inner.config, f) for f in TUNABLE_FIELDS})
        if isinstance(inner, LqrController):
            values.update({"lqr.q_diag": list(rig.lqr.q_diag), "lqr.r": rig.lqr.r})
        self._values = values  # what is (or will be, once pending ones apply) in force
        self._applied = dict(values)  # what is in force
        #: changes and refusals waiting for the next cycle boundary, oldest first (the
        #: loop reads its truth value alone, without the lock)
        self.pending: list[_Pending] = []
        self.applied = 0
        self.refused = 0

    @classmethod
    def for_run(
        cls, rig: RigConfig, controller: Controller, script: Iterable[tuple[int, str, Any]] = ()
    ) -> Tuner:
        """The tuner of a run, with ``script``'s changes (``(k, name, value)``, in cycle
        order) scheduled. An LQR's is re-designed in a process of its own
        (:class:`~hil.control.lqr_designer.LqrDesigner`, started here, before the loop);
        :meth:`close` ends it."""
        tuner = cls(
            rig, controller, designer=LqrDesigner() if _family(controller) == "lqr" else None
        )
        try:
            for k, name, value in sorted(script, key=lambda item: item[0]):
                tuner.schedule(k, name, value)
        except BaseException:
            tuner.close()
            raise
        return tuner

    def close(self) -> None:
        """End the designer's process, if any (idempotent)."""
        if self._designer is not None:
            self._designer.close()

    @property
    def names(self) -> tuple[str, ...]:
        """The settings this run can change."""
        return self._names

    def values(self) -> dict[str, Any]:
        """Each setting's value, as answered (accepted changes included)."""
        with self._request_lock:
            return {n: (list(v) if isinstance(v, list) else v) for n, v in self._values.items()}

    def request(self, name: str, value: Any, *, source: str = "") -> Verdict:
        """Ask for ``name = value`` from the next cycle boundary on (any thread; an LQR
        re-design runs here, on the caller's). Refused: nothing changes, and the refusal
        is logged at the next boundary."""
        return self._ask(name, value, source, -1)

    def schedule(self, k: int, name: str, value: Any, *, source: str = "script") -> Verdict:
        """As :meth:`request`, applied (or its refusal logged) at the boundary of cycle
        ``k`` (a scripted run: ``hil run --tune``, the tests). Schedule in cycle order."""
        return self._ask(name, value, source, k)

    def _ask(self, name: str, value: Any, source: str, due_k: int) -> Verdict:
        # Requests one at a time (a re-design included); the queue has a lock of its own,
        # which the loop takes for a moment only, so a re-design never holds the loop up.
        with self._request_lock:
            try:
                change, design = self._check(name, value, max(due_k, 0))
            except _Refused as err:
                self.refused += 1
                item = _Pending(name, value, source, due_k, None, err.kind, err.reason)
                log.warning("%s = %r refused: %s", name, value, err.reason)
                verdict = Verdict(name, self._values.get(name), err.reason)
            else:
                self._values[name] = change.value
                item = _Pending(name, value, source, due_k, change, design=design)
                verdict = Verdict(name, change.value)
            with self._queue_lock:
                self.pending.append(item)
        return verdict

    def _check(self, name: str, value: Any, k: int) -> tuple[AppliedChange, LqrDesign | None]:
        """The change, checked (and re-designed); raises :class:`_Refused`."""
        if not isinstance(name, str) or name not in TUNABLES:
            raise _Refused(f"no tunable setting {name!r}; tunable: {', '.join(self._names)}")
        lqr_weights = TUNABLES[name].table == "lqr"
        if name not in self._names and lqr_weights and _family(self._controller) == "lqr":
            raise _Refused(
                f"{name}: this run's LQR has gains no [lqr] weights made (--gains paper): "
                "there is nothing to re-design"
            )
        if name not in self._names:
            raise _Refused(
                f"{name} does not apply to the {_family(self._controller)} controller of this "
                f"run; tunable: {', '.join(self._names)}"
            )
        tunable = TUNABLES[name]
        if isinstance(value, tuple):
            value = list(value)
        doc = json.loads(json.dumps(self._doc))  # a deep copy of plain tables
        doc.setdefault(tunable.table, {})[tunable.key] = value
        try:
            rig = parse_rig(doc, self._rig.source)  # the schema and its cross-checks
        except RigFileError as err:
            raise _Refused(err.text(name)) from err
        except ConfigError as err:
            raise _Refused(f"{name}: {err}") from err
        if tunable.kind == "number":
            value = float(value)
        elif tunable.kind == "numbers":
            value = [float(v) for v in value]
        if name == "safety.u_max_mps2" and value > self._u_max_file:
            raise _Refused(
                f"{name} can only be lowered: {_show(value)} is above the rig file's "
                f"{_show(self._u_max_file)} m/s^2"
            )
        design: LqrDesign | None = None
        pidnnc = self._pidnnc
        if tunable.table == "pidnnc" and pidnnc is not None:
            try:
                pidnnc = replace(pidnnc, **{tunable.key: value})
            except ConfigError as err:
                raise _Refused(f"{name}: {err}") from err
        elif tunable.table == "lqr":
            design = self._design(rig)
        self._pidnnc = pidnnc
        self._doc = doc
        return AppliedChange(k, name, value, None if design is None else design.gains), design

    def _design(self, rig: RigConfig) -> LqrDesign:
        from hil.control.design import lqr_design

        try:
            design = lqr_design(rig) if self._designer is None else self._designer.design(rig)
        except HilError as err:
            raise _Refused(f"the LQR re-design failed: {err}", "tune_failed") from err
        except Exception as err:  # python-control's own errors: the old K stays
            raise _Refused(
                f"the LQR re-design failed: {type(err).__name__}: {err}", "tune_failed"
            ) from err
        if not design.spectral_radius < 1.0:
            raise _Refused(
                "the LQR re-design does not stabilise the rig's model "
                f"(max |lambda| = {design.spectral_radius:.6f})",
                "tune_failed",
            )
        return design

    # -- the loop's side ---------------------------------------------------------------

    def apply_pending(
        self,
        k: int,
        t_s: float,
        log_time_ns: int,
        controller: Controller,
        safety: SafetyMonitor,
        event: EventWriter,
        recorder: _Recorder | None,
    ) -> None:
        """Between two cycles (before cycle ``k``): apply the changes that are due, log
        them and the refusals (``event``: the loop's ``/events``; ``recorder``: the run
        log, for ``/tuning``). The loop's thread only."""
        with self._queue_lock:
            due: list[_Pending] = []
            while self.pending and self.pending[0].due_k <= k:
                due.append(self.pending.pop(0))
        for item in due:
            record: dict[str, Any] = {"k": k, "t": t_s, "name": item.name, "source": item.source}
            if item.change is not None:
                change = replace(item.change, k=k)
                old = self._applied.get(item.name)
                try:
                    apply_change(change, controller, safety, item.design)
                except HilError as err:  # checked when asked: not expected
                    item = replace(item, kind="tune_failed", reason=str(err))
                else:
                    self._applied[item.name] = change.value
                    self.applied += 1
                    record.update(status="applied", old=_json(old), new=_json(change.value))
                    if change.gains is not None:
                        record["K"] = list(change.gains)
                    gains = "" if change.gains is None else f" (K = {_show(change.gains)})"
                    event(
                        k,
                        t_s,
                        "tune",
                        f"{item.name}: {_show(old)} -> {_show(change.value)}{gains}"
                        f"{_by(item.source)}, in force from cycle k={k}",
                    )
            if item.kind != "tune":
                event(
                    k,
                    t_s,
                    item.kind,
                    f"{item.name} = {_show(item.asked)} refused{_by(item.source)}: {item.reason}; "
                    "nothing changed",
                )
                record.update(
                    status="refused" if item.kind == "tune_refused" else "failed",
                    new=_json(item.asked),
                    reason=item.reason,
                )
            if recorder is not None:
                recorder.write(TUNING_TOPIC, log_time_ns, record)


def _by(source: str) -> str:
    return f" (by {source})" if source else ""


class _Refused(Exception):
    def __init__(self, reason: str, kind: str = "tune_refused") -> None:
        super().__init__(reason)
        self.reason = reason
        self.kind = kind
