"""The controller plug-in API: how a controller of anyone's is built for a run, and the
guard that gives it the guarantees of the built-in ones (docs/controllers.md).

A plug-in is a *factory* (a class, or a function) found by
:func:`hil.control.controllers.registry.resolve`, with these attributes (all optional
but ``name``)::

    name = "pole_placement"          # its settings table [controller.pole_placement]
    settings = {"speed": Num(0.1, 10.0, default=1.0, doc="...")}   # hil.rig.specs
    internals_schema = {"x_hat": {"type": "array", "items": {"type": "number"}}}
    step_budget_s = 0.0005           # a step() longer than this is an overrun
    fixed_period = False             # True: its equations need one T between samples

It is called as ``factory(model, settings)``: ``model`` is the rig's
:class:`DesignModel` (A, B, the period, the limits, the LQR design on request) and
``settings`` its ``[controller.<name>]`` table, checked against ``settings`` by
:func:`hil.rig.validate.check_settings` (unknown key: an error with a "did you mean";
every number finite and in range; defaults filled in). What it returns must be a
:class:`~hil.control.controllers.base.Controller`.

:class:`GuardedController` wraps what the factory built, for the run, the replay and the
counterfactual alike: an exception inside ``reset`` or ``step`` becomes the
``controller_error`` safety trip (:class:`~hil.errors.SafetyStop`, exit 7, the
exception's last traceback line in ``/events``), a command that is not a number or
internals that are not JSON are the same trip, and a ``step`` longer than its budget is
counted (:attr:`GuardedController.overruns`). NaN commands, saturation and the limits
are the loop's :class:`~hil.control.safety.SafetyMonitor`'s, as for every controller.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from hil.control.controllers.base import Controller, ControlOutput, Measurement
from hil.control.controllers.lqr import LqrDesign
from hil.control.controllers.registry import Resolved, resolve
from hil.errors import ConfigError, HilError, SafetyStop
from hil.rig.config import RigConfig
from hil.rig.specs import Array, Choice, NodeSet, Num, Text
from hil.rig.validate import check_settings

if TYPE_CHECKING:
    from hil.control.controllers.base import FloatArray

__all__ = [
    "CONTROLLER_ERROR",
    "DEFAULT_BUDGET_FRACTION",
    "DesignModel",
    "GuardedController",
    "Plugin",
    "build",
    "controller_ref",
    "internals_schema_problems",
    "rebuild",
]

log = logging.getLogger(__name__)

#: The ``/events`` kind (and :class:`SafetyStop` kind) of a controller that failed.
CONTROLLER_ERROR: Final = "controller_error"
#: A step's budget, unless the controller or ``[controller] step_budget_us`` says.
DEFAULT_BUDGET_FRACTION: Final = 0.2
#: A controller's name: its settings table, a campaign's column (no '-', no '.').
_NAME: Final = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
#: ``/controller`` keys the loop writes itself.
RESERVED_INTERNALS: Final = frozenset({"k", "t"})


@dataclass(frozen=True, eq=False)
class DesignModel:
    """What a controller designs itself from (the rig's nominal model: ``[model]``, else
    ``[plant]``), continuous time, the paper's state ordering, ``u`` in m/s^2.

    Attributes:
        A: state matrix ``(n, n)`` of ``Xdot = A X + B u``.
        B: input matrix ``(n, 1)``.
        period_s: the control period T, s.
        kind: ``single`` or ``double``.
        state_names: ``x, xdot, theta, thetadot, ...``.
        output_names: the measured outputs ``y``.
        u_max_mps2: the loop's command limit (``[safety]``), m/s^2.
        theta_max_rad: the angle beyond which the pendulum has fallen, rad.
        rig: the whole rig configuration, for anything else.
    """

    period_s: float
    kind: str
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    u_max_mps2: float
    theta_max_rad: float
    rig: RigConfig = field(repr=False)
    #: A and B as lists of rows of floats: the arrays are made when asked for (numpy,
    #: ~0.15 s of imports, only for a controller that uses them).
    a_rows: list[list[float]] = field(repr=False, default_factory=list)
    b_rows: list[list[float]] = field(repr=False, default_factory=list)

    @cached_property
    def A(self) -> FloatArray:
        """State matrix ``(n, n)`` of ``Xdot = A X + B u`` (read-only)."""
        return _read_only(self.a_rows)

    @cached_property
    def B(self) -> FloatArray:
        """Input matrix ``(n, 1)`` (read-only)."""
        return _read_only(self.b_rows)

    @classmethod
    def for_rig(cls, rig: RigConfig) -> DesignModel:
        """The design model of ``rig``.

        Raises:
            ConfigError: the rig's design table is invalid.
        """
        from hil.control.design import design_rows, state_names

        a, b = design_rows(rig)
        return cls(
            a_rows=a,
            b_rows=b,
            period_s=rig.period_s,
            kind=rig.kind,
            state_names=state_names(rig),
            output_names=rig.output_names,
            u_max_mps2=rig.safety.u_max_mps2,
            theta_max_rad=rig.safety.theta_max_rad,
            rig=rig,
        )

    def lqr(self) -> LqrDesign:
        """The rig's discrete LQR (``[lqr]`` Q and R, zero-order hold at ``period_s``);
        its ``Ad`` and ``Bd`` are the discretised model.

        Raises:
            ConfigError: no stabilising solution.
        """
        return self._lqr

    @cached_property
    def _lqr(self) -> LqrDesign:
        from hil.control.design import lqr_design

        return lqr_design(self.rig)

    def discrete(self) -> tuple[FloatArray, FloatArray]:
        """``(Ad, Bd)``: the model discretised with a zero-order hold at ``period_s``."""
        import numpy as np

        d = self.lqr()
        return np.asarray(d.Ad), np.asarray(d.Bd)


def _read_only(rows: list[list[float]]) -> FloatArray:
    import numpy as np

    arr = np.array(rows, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Plugin:
    """A resolved controller factory and what it declares (module docstring)."""

    resolved: Resolved
    name: str
    settings: Mapping[str, Num | Choice | Text | NodeSet | Array]
    internals_schema: Mapping[str, Any]
    step_budget_s: float | None

    @property
    def builtin(self) -> bool:
        """One of hil's own (logged as before: rebuilt from its description alone)."""
        return self.resolved.builtin

    @classmethod
    def load(cls, ref: str, *, base_dir: Path | None = None, where: str) -> Plugin:
        """Resolve ``ref`` and read its declarations.

        Raises:
            ConfigError: unresolvable, or a declaration of the wrong kind.
        """
        res = resolve(ref, base_dir=base_dir, where=where)
        f = res.factory
        if not callable(f):
            raise ConfigError(f"{where}: {res.ref} is not a class or function")
        name = getattr(f, "name", None)
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise ConfigError(
                f"{where}: {res.ref}.name must be a string of letters, digits and '_', "
                f"starting with a letter (its settings table [controller.<name>]), got {name!r}"
            )
        settings = getattr(f, "settings", {}) or {}
        if not isinstance(settings, Mapping) or not all(
            isinstance(s, Num | Choice | Text | NodeSet | Array) for s in settings.values()
        ):
            raise ConfigError(
                f"{where}: {res.ref}.settings must map each key to a Num, Choice, Text or "
                "Array of hil.control.controllers"
            )
        schema = getattr(f, "internals_schema", {}) or {}
        problems = internals_schema_problems(schema)
        if problems:
            raise ConfigError(f"{where}: {res.ref}.internals_schema: {problems[0]}")
        budget = getattr(f, "step_budget_s", None)
        if budget is not None and not (
            isinstance(budget, int | float) and math.isfinite(budget) and budget > 0
        ):
            raise ConfigError(f"{where}: {res.ref}.step_budget_s must be a number > 0 s")
        fixed = getattr(f, "fixed_period", False)
        if not isinstance(fixed, bool):
            raise ConfigError(f"{where}: {res.ref}.fixed_period must be true or false")
        return cls(res, name, dict(settings), dict(schema), budget)


def internals_schema_problems(properties: Any, where: str = "") -> list[str]:
    """What Foxglove's JSON-schema parser would refuse in the ``properties`` of a
    ``/controller`` schema (tests/hil/runlog/test_foxglove.py has the rules): each field
    one ``type`` (number, integer, string, boolean, object with properties, or an array
    of one of those: no array of arrays)."""
    if not isinstance(properties, Mapping):
        return [f"{where or 'internals_schema'} must be a table of field schemas"]
    out: list[str] = []
    for key, sub in properties.items():
        path = f"{where}.{key}" if where else str(key)
        if where == "" and key in RESERVED_INTERNALS:
            out.append(f"{path}: reserved (the loop writes k and t)")
            continue
        kind = sub.get("type") if isinstance(sub, Mapping) else None
        if kind in ("number", "integer", "boolean", "string"):
            continue
        if kind == "object":
            out += internals_schema_problems(sub.get("properties"), path)
        elif kind == "array":
            items = sub.get("items")
            item = items.get("type") if isinstance(items, Mapping) else None
            if item == "object":
                out += internals_schema_problems(items.get("properties"), path)
            elif item not in ("number", "integer", "boolean", "string"):
                out.append(f"{path}: array items need one scalar or object type, got {item!r}")
        else:
            out.append(
                f"{path}: needs one type (number, integer, string, boolean, "
                f"object, array), got {kind!r}"
            )
    return out


def _last_line(err: BaseException) -> str:
    """The last line of the traceback, with where in the controller's code it came from."""
    text = traceback.format_exception_only(type(err), err)[-1].strip()
    # the controller's own frames (the call from here is not one)
    frames = [f for f in traceback.extract_tb(err.__traceback__) if f.filename != __file__]
    if frames:
        fr = frames[-1]
        text += f" ({Path(fr.filename).name}:{fr.lineno} in {fr.name})"
    return text


class GuardedController:
    """A controller with the run's guarantees around it (module docstring).

    Attributes:
        inner: the controller the factory built.
        overruns: steps longer than ``budget_s`` since the last reset.
        max_step_s: the longest step since the last reset, s.
        on_overrun: called ``(k, step_s)`` at each overrun (a loop-health policy).
    """

    def __init__(
        self, inner: Controller, plugin: Plugin, settings: Mapping[str, Any], budget_s: float
    ) -> None:
        self.inner = inner
        self.plugin = plugin
        self.settings = dict(settings)
        self.name = str(getattr(inner, "name", plugin.name))
        self.budget_s = budget_s
        self.overruns = 0
        self.max_step_s = 0.0
        self.on_overrun: Callable[[int, float], None] | None = None
        self._step = inner.step
        self._checked = False
        #: the inner controller's ``takes_floats`` (base.Controller), for the loop
        self.takes_floats = getattr(inner, "takes_floats", False) is True
        #: hil's own controller's ``internals_logged`` (its internals, k and t first, are
        #: /controller's record): the loop's
        self.internals_logged = plugin.builtin and getattr(inner, "internals_logged", 0) is True
        # hil's own controllers' internals are JSON by construction; anyone else's are
        # looked at every cycle (a shallow walk, ~0.1 µs a value), so that a bad one is a
        # trip, not an error of the recorder's
        self._check_every = not plugin.builtin

    def _fail(self, what: str, err: BaseException) -> SafetyStop:
        return SafetyStop(CONTROLLER_ERROR, f"{self.name}: {what}: {_last_line(err)}")

    def reset(self) -> None:
        """The controller's reset (an exception in it: the ``controller_error`` trip)."""
        self._checked = False
        try:
            self.inner.reset()
        except HilError:
            raise
        except Exception as err:
            raise self._fail("reset() raised", err) from err

    def step(self, meas: Measurement) -> ControlOutput:
        """The controller's step, timed and checked.

        Raises:
            SafetyStop: ``controller_error``: it raised, or returned no number or
                internals that are not JSON; or the controller's own SafetyStop.
        """
        t0 = time.perf_counter()
        try:
            out = self._step(meas)
        except HilError:
            raise
        except Exception as err:
            raise self._fail(f"step() raised at k={meas.k}", err) from err
        dt = time.perf_counter() - t0
        if dt > self.max_step_s:
            self.max_step_s = dt
        if dt > self.budget_s:
            self.overruns += 1
            if self.on_overrun is not None:
                self.on_overrun(meas.k, dt)
        if out.__class__ is not ControlOutput or out.u.__class__ is not float:
            self._check_output(out, meas.k)
        if not self._checked:
            self._check_internals(out, meas.k)
        elif self._check_every:
            bad = _not_json(out.internals)
            if bad is not None:
                raise SafetyStop(
                    CONTROLLER_ERROR, f"{self.name}: internals at k={meas.k} are not JSON: {bad}"
                )
        return out

    def _check_output(self, out: Any, k: int) -> None:
        if not isinstance(out, ControlOutput):
            raise SafetyStop(
                CONTROLLER_ERROR,
                f"{self.name}: step() at k={k} returned {type(out).__name__}, not a ControlOutput",
            )
        u = out.u
        np = sys.modules.get("numpy")  # not imported: u is no numpy number
        numbers = (int, float) if np is None else (int, float, np.floating, np.integer)
        if isinstance(u, bool) or not isinstance(u, numbers):
            raise SafetyStop(
                CONTROLLER_ERROR,
                f"{self.name}: step() at k={k} returned u of type {type(u).__name__}; "
                "u is one number, m/s^2",
            )

    def _check_internals(self, out: ControlOutput, k: int) -> None:
        internals = out.internals
        if not isinstance(internals, Mapping):
            raise SafetyStop(CONTROLLER_ERROR, f"{self.name}: internals must be a dict")
        clash = RESERVED_INTERNALS & set(internals)
        if clash and not self.internals_logged:
            raise SafetyStop(
                CONTROLLER_ERROR,
                f"{self.name}: internals may not use the key(s) {', '.join(sorted(clash))} "
                "(the loop writes k and t)",
            )
        bad = _not_json(internals)
        if bad is not None:
            raise SafetyStop(
                CONTROLLER_ERROR, f"{self.name}: internals at k={k} are not JSON: {bad}"
            )
        try:
            json.dumps(internals, default=_numpy_json)
        except (TypeError, ValueError) as err:
            raise self._fail(f"internals at k={k} are not JSON", err) from err
        self._checked = True

    def describe(self) -> dict[str, Any]:
        """The controller's own description; for a plug-in that is not hil's, with
        ``type`` (its name, unless it gives one) and ``plugin``: how to build it again
        (reference, settings, the file's SHA-256), which ``hil replay`` uses."""
        try:
            d = dict(self.inner.describe())
        except HilError:
            raise
        except Exception as err:  # before the run: a configuration error, exit 2
            raise ConfigError(f"{self.name}: describe() raised: {_last_line(err)}") from err
        if self.plugin.builtin:
            return d
        try:  # numpy values as lists and floats, as the run's metadata stores them
            d = json.loads(json.dumps(d, default=_numpy_json))
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{self.name}: describe() is not JSON: {err}") from err
        d.setdefault("type", self.plugin.name)
        d["plugin"] = {
            "ref": self.plugin.resolved.ref,
            "name": self.plugin.name,
            "settings": self.settings,
            "sha256": self.plugin.resolved.sha256,
            "step_budget_us": self.budget_s * 1e6,
        }
        return d


_SCALARS: Final = (float, int, str, bool, type(None))


def _not_json(value: Any, depth: int = 0) -> str | None:
    """What in ``value`` JSON cannot hold (None: nothing): scalars, lists, tuples, dicts
    with string keys, numpy arrays and scalars."""
    cls = value.__class__
    if cls in _SCALARS:
        return None
    if depth > 32:
        return "nested deeper than 32"
    if cls is list or cls is tuple:
        for item in value:
            if item.__class__ not in _SCALARS:
                bad = _not_json(item, depth + 1)
                if bad is not None:
                    return bad
        return None
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                return f"a key of type {type(key).__name__}"
            if item.__class__ not in _SCALARS:
                bad = _not_json(item, depth + 1)
                if bad is not None:
                    return f"{key}: {bad}"
        return None
    np = sys.modules.get("numpy")  # not imported: no value is numpy's
    if np is not None and isinstance(value, np.ndarray):
        return None if value.dtype.kind in "biuf" else f"an array of {value.dtype}"
    if np is not None and isinstance(value, np.generic):
        return None if value.dtype.kind in "biuf" else f"a numpy {value.dtype}"
    return f"a value of type {cls.__name__}"


def _numpy_json(value: Any) -> Any:
    np = sys.modules.get("numpy")
    if np is not None and isinstance(value, np.ndarray):
        return value.tolist()
    if np is not None and isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def controller_ref(rig: RigConfig, cli: str | None) -> tuple[str, Path | None, str]:
    """Which controller a run uses: ``--controller`` (relative to the current directory),
    else the rig file's ``[controller] name`` (relative to the rig file), else
    ``pidnnc``; returns ``(ref, base_dir, where)``."""
    if cli:
        return cli, None, "--controller"
    name = rig.table("controller").get("name")
    if isinstance(name, str) and name.strip():
        src = Path(rig.source)
        base = src.parent if src.suffix == ".toml" and src.exists() else None
        return name, base, f"{rig.source}: [controller] name"
    return "pidnnc", None, "--controller"


def _cli_settings(
    plugin: Plugin,
    eta: float | None,
    eta_mode: str | None,
    gains: str | None,
    overrides: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """``--eta``, ``--eta-mode``, ``--gains`` and the run's own overrides as settings, for
    a controller that declares them."""
    out: dict[str, Any] = {}
    for key, value in (("eta", eta), ("eta_mode", eta_mode)):
        if value is not None:
            if key not in plugin.settings:
                raise ConfigError(
                    f"--eta and --eta-mode apply to --controller pidnnc only, not {plugin.name}"
                )
            out[key] = value
    if gains is not None and "gains" in plugin.settings:
        out["gains"] = gains
    elif gains not in (None, "designed"):
        raise ConfigError(f"--gains {gains} applies to lqr and pidnnc, not {plugin.name}")
    for key, value in (overrides or {}).items():
        if key in plugin.settings:
            out[key] = value
    return out


def build(
    ref: str,
    rig: RigConfig,
    *,
    base_dir: Path | None = None,
    where: str = "--controller",
    eta: float | None = None,
    eta_mode: str | None = None,
    gains: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    settings: Mapping[str, Any] | None = None,
) -> GuardedController:
    """Build the controller ``ref`` names for ``rig``, guarded (module docstring).

    ``settings``: the settings table to use instead of the rig's ``[controller.<name>]``
    (a replay: the logged ones). ``eta``, ``eta_mode``, ``gains``, ``overrides``: the
    ``hil run`` options, for the controllers that declare them.

    Raises:
        ConfigError: unresolvable, bad settings, a factory that raises or does not
            return a Controller (one line, exit 2).
    """
    plugin = Plugin.load(ref, base_dir=base_dir, where=where)
    table: Any = settings
    if table is None:
        tables = rig.table("controller")
        table = tables.get(plugin.name, {})
    merged = {**dict(table or {}), **_cli_settings(plugin, eta, eta_mode, gains, overrides)}
    label = f"[controller.{plugin.name}]"
    checked = check_settings(
        plugin.settings, merged, label, rig.source, ("controller", plugin.name)
    )
    model = DesignModel.for_rig(rig)
    try:
        inner = plugin.resolved.factory(model, dict(checked))
    except HilError:
        raise
    except Exception as err:  # the user's constructor: one line, exit 2
        raise ConfigError(
            f"{where}: {plugin.resolved.ref}(model, settings) failed: {_last_line(err)}"
        ) from err
    if not isinstance(inner, Controller):
        missing = [a for a in ("name", "reset", "step", "describe") if not hasattr(inner, a)]
        raise ConfigError(
            f"{where}: {plugin.resolved.ref} built a {type(inner).__name__}, which is not a "
            f"Controller (missing: {', '.join(missing)})"
        )
    budget_us = rig.table("controller").get("step_budget_us")
    if budget_us is not None:
        budget_s = float(budget_us) * 1e-6
    elif plugin.step_budget_s is not None:
        budget_s = float(plugin.step_budget_s)
    else:
        budget_s = DEFAULT_BUDGET_FRACTION * rig.period_s
    ctl = GuardedController(inner, plugin, checked, budget_s)
    try:  # logged with the run: it must be JSON, and is checked before anything starts
        json.dumps(ctl.describe(), default=_numpy_json)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {plugin.resolved.ref}.describe() is not JSON: {err}") from err
    if not plugin.builtin:
        # The loop's first reset comes before the card is even opened: one that fails is
        # a controller that cannot start, said here (exit 2); a later one (the handover of
        # --start catch) is the controller_error trip.
        try:
            ctl.reset()
        except SafetyStop as err:
            raise ConfigError(f"{where}: {err.message}") from err
    return ctl


def rebuild(desc: Mapping[str, Any], rig: RigConfig) -> GuardedController:
    """The plug-in controller of a log, from its description's ``plugin`` record, on the
    logged rig with the logged settings. A file that changed since the run is used
    (a warning says so): the replay then shows where it differs.

    Raises:
        ConfigError: no ``plugin`` record, or the controller cannot be built again.
    """
    rec = desc.get("plugin")
    if not isinstance(rec, Mapping) or not isinstance(rec.get("ref"), str):
        raise ConfigError("the logged controller has no plug-in record to rebuild it from")
    settings = rec.get("settings")
    ctl = build(
        rec["ref"],
        rig,
        where="the logged controller",
        settings=settings if isinstance(settings, Mapping) else {},
    )
    sha = rec.get("sha256")
    if sha and ctl.plugin.resolved.sha256 not in (None, sha):
        log.warning(
            "%s changed since the run (SHA-256 %s..., logged %s...)",
            ctl.plugin.resolved.ref,
            str(ctl.plugin.resolved.sha256)[:12],
            str(sha)[:12],
        )
    return ctl
