"""One run of the loop, end to end: rig → controller → backend → loop → log.

Shared by ``hil run``, the tests and ``tools/``; it prints nothing.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Protocol

from hil.control.controllers.plugin import GuardedController, build, controller_ref
from hil.control.loop import ControlLoop, FrameCollector, LoopStatus, RunSummary
from hil.control.start import StartSequence
from hil.errors import ConfigError, HilError, Interrupted, NoCard
from hil.provenance import git_revision, versions
from hil.rig.backends import Backend, is_simulated, open_backend
from hil.rig.config import RigConfig, load_rig, with_assignments
from hil.runlog.recording import McapRecorder, MessageSink
from hil.runlog.scene import RigGeometry, attach_scene

if TYPE_CHECKING:  # both imported where used: a run without --rt or tuning needs neither
    from hil.control.tuning import Tuner
    from hil.run.realtime import RtSettings

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOptions:
    """What ``hil run`` was asked to do (CLI flags override the rig file)."""

    backend: str = "vcan"
    rig: str = "single"
    #: a name, ``FILE.py:Class`` or ``package.module:Class``; None: the rig file's
    #: ``[controller] name``, else ``pidnnc`` (hil.control.controllers.registry)
    controller: str | None = "pidnnc"
    duration_s: float = 10.0
    lockstep: bool = False
    log_path: Path | None = None
    initial_angle_rad: float = 0.05
    seed: int = 0
    eta: float | None = None
    eta_mode: str | None = None
    gains: str = "designed"
    sim_options: dict[str, Any] = field(default_factory=dict)
    #: ``--set TABLE.KEY=VALUE`` overrides of the rig file, in order.
    assignments: tuple[tuple[str, Any], ...] = ()
    #: ``--pulse`` disturbances added to the rig file's ``[[disturbance.pulse]]``.
    pulses: tuple[dict[str, Any], ...] = ()
    #: ``--fault KIND[:KEY=VALUE,...]`` lab faults injected into the simulated card
    #: (``vcan`` only), after the rig file's ``[[fault]]`` tables (sim_backend.faults).
    faults: tuple[str, ...] = ()
    #: how the run starts (hil.control.start): ``now`` (balance at once), ``catch`` (drive
    #: off until the pendulum is caught; the simulated rig starts hanging and a scripted
    #: operator raises it), ``swing-up`` (single rig, from hanging)
    start: str = "now"
    #: ``--rt``: real-time treatment of the loop (SCHED_FIFO, locked memory, one CPU,
    #: no garbage collection; :mod:`hil.run.realtime`); real-time runs only.
    rt: RtSettings | None = None
    #: ``/rig/scene``, the rig in 3D (hil.runlog.scene); ``--no-scene``: not drawn.
    scene: bool = True
    #: ``--tune K:NAME=VALUE``: live-tuning changes scripted for cycle K, in cycle order
    #: (:meth:`hil.control.tuning.Tuner.schedule`).
    tune: tuple[tuple[int, str, Any], ...] = ()


class RunRecorder(AbstractContextManager[Any], Protocol):
    """What records a run: the loop's :class:`hil.control.loop.Recorder` (``write``),
    ``metadata`` and a context manager that finalises the record; an
    :class:`~hil.runlog.recording.McapRecorder` is one."""

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None: ...

    def metadata(self, name: str, data: Mapping[str, str]) -> None: ...


@dataclass
class RunResult:
    """What happened. ``error`` is the exception that ended the run, if any."""

    options: RunOptions
    summary: RunSummary
    rig: RigConfig | None = None
    backend: str = ""
    log_path: Path | None = None
    error: BaseException | None = None


#: The run record's ``units``, JSON-encoded (the same every run).
_UNITS: Final = json.dumps(
    {
        "x": "m",
        "theta": "rad",
        "u": "m/s^2",
        "e": "SI (m, rad)",
        "t": "s",
        "late_us": "us",
        "compute_us": "us",
    }
)


def _run_metadata(
    opts: RunOptions,
    rig: RigConfig,
    controller: Any,
    backend: Backend,
    versions: dict[str, str],
    git_rev: str | None,
) -> dict[str, str]:
    return {
        "rig": rig.derived("run_metadata_json", lambda r: json.dumps(r.to_dict())),
        "controller": json.dumps(controller.describe()),
        "backend": json.dumps(opts.backend),
        "backend_description": json.dumps(backend.description),
        "lockstep": json.dumps(opts.lockstep),
        "duration_s": json.dumps(opts.duration_s),
        "initial_angle_rad": json.dumps(opts.initial_angle_rad),
        "seed": json.dumps(opts.seed),
        "period_s": json.dumps(rig.period_s),
        "units": _UNITS,
        "outputs": json.dumps(list(rig.output_names)),
        "versions": json.dumps(versions),
        "format": json.dumps("hil-run/1"),
        "git_revision": json.dumps(git_rev),
        "faults": json.dumps(_fault_specs(backend)),
        "start": json.dumps(opts.start),
    }


def start_sequence(opts: RunOptions, rig: RigConfig) -> StartSequence:
    """How the run starts (:mod:`hil.control.start`), with the swing-up for ``swing-up``.

    Raises:
        ConfigError: an unknown ``start``, or ``swing-up`` on a double rig.
    """
    from hil.control.start import start_sequence_for

    return start_sequence_for(opts.start, rig)


#: The vcan backend's scripted operator for ``--start catch`` unless ``sim_options`` has
#: one: takes the hanging pole at 1 s and raises it into the capture window
#: (``hil sim --operator`` actions, :mod:`sim_backend.operator`; the simulated rig's side).
CATCH_OPERATOR = ("raise-at=1",)


def _fault_specs(backend: Backend) -> list[str]:
    """The faults injected into the simulated card, as ``--fault`` strings."""
    firmware = getattr(backend.sim, "firmware", None)
    injector = getattr(firmware, "fault_injector", None)
    return list(injector.plan.specs()) if injector is not None else []


def configured_rig(opts: RunOptions, loaded: RigConfig | None = None) -> RigConfig:
    """The rig file (or ``loaded``, the rig ``opts.rig`` names, already loaded) with the
    run's ``--set`` and ``--pulse`` overrides applied.

    Raises:
        ConfigError: a bad file or override.
    """
    rig = load_rig(opts.rig) if loaded is None else loaded
    assignments = list(opts.assignments)
    if opts.pulses:
        existing = rig.table("disturbance").get("pulse", [])
        assignments.append(("disturbance.pulse", [*existing, *map(dict, opts.pulses)]))
    return with_assignments(rig, assignments) if assignments else rig


def run_once(
    opts: RunOptions,
    *,
    on_status: Callable[[LoopStatus], None] | None = None,
    register_stop: Callable[[Callable[..., None]], None] | None = None,
    run_versions: dict[str, str] | None = None,
    git_rev: str | None = None,
    confirm: Callable[[RigConfig], None] | None = None,
    sinks: Sequence[MessageSink] = (),
    recorder: RunRecorder | None = None,
    rig: RigConfig | None = None,
    started: Callable[[], None] | None = None,
) -> RunResult:
    """Run once. Errors before the loop starts (bad rig, missing interface)
    are raised; errors during the loop end the run cleanly (drive disabled,
    event logged, log finalised) and are returned in ``RunResult.error``.
    ``confirm(rig)``: on a hardware backend, called after the handshake and before the
    first enable (``hil run``'s question); what it raises ends the run, nothing enabled.

    ``sinks`` get every message of the log as it is written (``hil run --foxglove``:
    a :class:`hil.runlog.live.LiveView`); the caller opens and closes them.

    ``recorder``: records the run instead of an MCAP log at ``opts.log_path`` (then
    unused, and ``sinks`` too); entered and left by the run (``hil sweep`` without
    ``--keep-mcap``: only what the run's metrics need, no file); one whose
    ``keeps_metadata`` is False is given no ``run`` metadata record (not built). A
    recorder whose ``topics`` (a set) lacks ``/can/rx``, ``/sim/truth`` or
    ``/sim/events`` gets no raw frames, simulated truth or simulated card's events.

    The simulated card's events go to ``/sim/events`` as the card makes them (the loop
    looks at the end of every cycle), at the log time of the cycle that saw them.

    ``rig``: the rig ``opts.rig`` names, already loaded (``hil sweep``: parsed from the
    run's document, :func:`hil.rig.config.parse_rig`, without a file).

    ``started``: called once the run is set up (controller, backend, log), before the
    loop is made and real time (``--rt``) begins (``hil run``'s collector,
    :mod:`hil.cli.collector`).

    Raises:
        ConfigError, BackendUnavailable, HilError: before anything was logged.
        NoCard: no card answered the handshake (nothing ran, nothing was enabled;
            the log, finalised, has the ``no_card`` event and the Hello frame).
    """
    if opts.rt is not None and opts.lockstep:
        raise ConfigError(
            "--rt is for real-time runs: a lockstep run never sleeps and would hold its CPU"
        )
    rig = configured_rig(opts, rig)
    start = start_sequence(opts, rig)
    # A handover mid-run is bumpless only if the controller's history starts at its first
    # sample (PIDNNC's "paper" history takes e(-1) = 0: a derivative kick).
    overrides = {"history_init": "first-sample"} if start.mode != "now" else None
    controller = build_for_run(opts, rig, overrides)
    scene = RigGeometry.of_rig(rig) if opts.scene and recorder is None else None
    # Live tuning: the live view's Foxglove parameters (a sink with attach_tuner), --tune;
    # before the backend opens (an LQR's tuner starts its designer's process, ~1 s, during
    # which a real-time simulated rig would already be falling).
    ports: list[Any] = [s for s in sinks if callable(getattr(s, "attach_tuner", None))]
    tuner: Tuner | None = None
    if ports or opts.tune:
        from hil.control.tuning import Tuner

        tuner = Tuner.for_run(rig, controller, opts.tune)
    # A recorder that keeps only some topics (``topics``, hil sweep's) needs neither the
    # raw frames collected nor the simulated truth looked up: neither steers the run.
    topics = getattr(recorder, "topics", None)
    frames = FrameCollector() if topics is None or "/can/rx" in topics else None
    sim_options = dict(opts.sim_options)
    initial_angle_rad = opts.initial_angle_rad
    if start.mode != "now" and is_simulated(opts.backend):
        initial_angle_rad = math.pi  # the lab pendulum hangs with the drive off
        if start.mode == "catch" and "operator" not in sim_options:
            sim_options["operator"] = CATCH_OPERATOR
    if opts.faults:
        sim_options = {
            **sim_options,
            "faults": (*sim_options.get("faults", ()), *opts.faults),
        }
    try:
        backend = open_backend(
            opts.backend,
            rig,
            lockstep=opts.lockstep,
            seed=opts.seed,
            initial_angle_rad=initial_angle_rad,
            tap=None if frames is None else frames.tap,
            sim_options=sim_options,
        )
    except BaseException:
        if tuner is not None:
            tuner.close()
        raise
    result = RunResult(options=opts, summary=RunSummary(), rig=rig, backend=backend.description)
    if recorder is None:
        try:
            log_path = opts.log_path
            if log_path is None:
                raise ConfigError("no log path given")
            try:
                log_path.parent.mkdir(parents=True, exist_ok=True)
                recorder = McapRecorder(log_path, sinks=sinks)
                if scene is not None:
                    attach_scene(recorder, scene)
            except OSError as err:
                raise ConfigError(f"cannot write the log {log_path}: {err.strerror}") from err
        except BaseException:
            backend.close()
            if tuner is not None:
                tuner.close()
            raise
        result.log_path = log_path
    rt_context: AbstractContextManager[Any] = nullcontext(None)
    if opts.rt is not None:
        from hil.run.realtime import realtime

        rt_context = realtime(opts.rt)
    if started is not None:
        started()
    with recorder, rt_context as rt_report:
        loop = ControlLoop(
            backend.card,
            controller,
            rig,
            recorder=recorder,
            lockstep=opts.lockstep,
            frames=frames,
            truth=(
                backend.truth_lookup()
                if backend.sim is not None and (topics is None or "/sim/truth" in topics)
                else None
            ),
            sim_events=(
                backend.take_sim_events
                if backend.sim is not None and (topics is None or "/sim/events" in topics)
                else None
            ),
            on_status=on_status,
            backend=opts.backend,
            start=start,
            confirm=(
                (lambda: confirm(rig))
                if confirm is not None and not is_simulated(opts.backend)
                else None
            ),
            tuning=tuner,
        )
        if getattr(recorder, "keeps_metadata", True) is not False:
            meta = _run_metadata(
                opts,
                rig,
                controller,
                backend,
                run_versions if run_versions is not None else versions(),
                git_rev if git_rev is not None else git_revision(),
            )
            meta["estimator"] = json.dumps(loop.estimator.describe())
            if rt_report is not None:  # realtime()'s RtReport
                meta["realtime"] = json.dumps(rt_report.to_dict())
            recorder.metadata("run", meta)
        else:  # (hil sweep's: a record of no metadata) a plug-in's describe() still checked
            controller.describe()
        _declare_internals(recorder, controller)
        if register_stop is not None:
            register_stop(loop.request_stop)
        for port in ports:
            port.attach_tuner(tuner)
        try:
            loop.run(opts.duration_s)
        except (HilError, KeyboardInterrupt) as err:
            result.error = err if isinstance(err, HilError) else Interrupted(str(err))
        finally:
            for port in ports:
                port.attach_tuner(None)  # the run is over: nothing more to change
            if tuner is not None:
                tuner.close()
            result.summary = loop.summary
            _count_overruns(recorder, loop, controller)
            try:
                backend.close()
            except HilError as err:
                log.warning("closing the backend: %s", err)
            loop.flush_frames()  # what closing the card sent (its disable), and the card's events
    if isinstance(result.error, NoCard):
        # Not a run: one line says so, no summary of zeros.
        raise result.error
    return result


def build_for_run(
    opts: RunOptions, rig: RigConfig, overrides: Mapping[str, Any] | None = None
) -> GuardedController:
    """The run's controller (``opts.controller``, else the rig's ``[controller] name``),
    guarded (:mod:`hil.control.controllers.plugin`).

    Raises:
        ConfigError: unresolvable, bad settings, not a Controller.
    """
    from hil.rig.specs import RigFileError

    ref, base_dir, where = controller_ref(rig, opts.controller)
    try:
        return build(
            ref,
            rig,
            base_dir=base_dir,
            where=where,
            eta=opts.eta,
            eta_mode=opts.eta_mode,
            gains=opts.gains,
            overrides=overrides,
        )
    except RigFileError as err:  # a setting: name the --set that made it, if one did
        for path, _value in reversed(opts.assignments):
            parts = tuple(path.split("."))
            if any(tuple(map(str, p))[: len(parts)] == parts[: len(p)] for p in err.paths):
                raise ConfigError(err.text(f"--set {path}")) from err
        raise


def _declare_internals(recorder: RunRecorder, controller: GuardedController) -> None:
    """A controller's own ``/controller`` schema, where it declares one."""
    props = controller.plugin.internals_schema
    declare = getattr(recorder, "declare", None)
    if props and declare is not None:
        from hil.runlog.topics import controller_spec

        declare("/controller", controller_spec(controller.plugin.name, props))


def _count_overruns(
    recorder: RunRecorder, loop: ControlLoop, controller: GuardedController
) -> None:
    """The steps longer than their budget: in the summary, and in the log as the metadata
    record ``controller_timing`` (``step_overruns``, ``step_max_us``, ``step_budget_us``),
    written at the end of every run, lockstep ones too (whose count is only a look at
    the host's speed: a lockstep run has no deadline)."""
    s = loop.summary
    s.step_overruns = controller.overruns
    s.step_max_us = controller.max_step_s * 1e6
    recorder.metadata(
        "controller_timing",
        {
            "step_overruns": json.dumps(controller.overruns),
            "step_max_us": json.dumps(round(s.step_max_us, 3)),
            "step_budget_us": json.dumps(round(controller.budget_s * 1e6, 3)),
        },
    )
