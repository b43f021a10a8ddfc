"""One run of the loop, end to end: rig → controller → backend → loop → log.

Shared by ``hil run``, the tests and ``tools/``; it prints nothing.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.control.design import build_controller
from hil.control.loop import ControlLoop, FrameCollector, LoopStatus, RunSummary
from hil.errors import ConfigError, HilError, Interrupted, NoCard
from hil.provenance import git_revision, versions
from hil.rig.backends import Backend, open_backend
from hil.rig.config import RigConfig, load_rig, with_assignments
from hil.run.realtime import RtReport, RtSettings, realtime
from hil.runlog.recording import McapRecorder, MessageSink

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOptions:
    """What ``hil run`` was asked to do (CLI flags override the rig file)."""

    backend: str = "vcan"
    rig: str = "single"
    controller: str = "pidnnc"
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
    #: ``--rt``: real-time treatment of the loop (SCHED_FIFO, locked memory, one CPU,
    #: no garbage collection; :mod:`hil.run.realtime`); real-time runs only.
    rt: RtSettings | None = None


@dataclass
class RunResult:
    """What happened. ``error`` is the exception that ended the run, if any."""

    options: RunOptions
    summary: RunSummary
    rig: RigConfig | None = None
    backend: str = ""
    log_path: Path | None = None
    error: BaseException | None = None


def _run_metadata(
    opts: RunOptions,
    rig: RigConfig,
    controller: Any,
    backend: Backend,
    versions: dict[str, str],
    git_rev: str | None,
) -> dict[str, str]:
    return {
        "rig": json.dumps(rig.to_dict()),
        "controller": json.dumps(controller.describe()),
        "backend": json.dumps(opts.backend),
        "backend_description": json.dumps(backend.description),
        "lockstep": json.dumps(opts.lockstep),
        "duration_s": json.dumps(opts.duration_s),
        "initial_angle_rad": json.dumps(opts.initial_angle_rad),
        "seed": json.dumps(opts.seed),
        "period_s": json.dumps(rig.period_s),
        "units": json.dumps(
            {
                "x": "m",
                "theta": "rad",
                "u": "m/s^2",
                "e": "SI (m, rad)",
                "t": "s",
                "late_us": "us",
                "compute_us": "us",
            }
        ),
        "outputs": json.dumps(list(rig.output_names)),
        "versions": json.dumps(versions),
        "format": json.dumps("hil-run/1"),
        "git_revision": json.dumps(git_rev),
        "faults": json.dumps(_fault_specs(backend)),
    }


def _fault_specs(backend: Backend) -> list[str]:
    """The faults injected into the simulated card, as ``--fault`` strings."""
    firmware = getattr(backend.sim, "firmware", None)
    injector = getattr(firmware, "fault_injector", None)
    return list(injector.plan.specs()) if injector is not None else []


def configured_rig(opts: RunOptions) -> RigConfig:
    """The rig file with the run's ``--set`` and ``--pulse`` overrides applied.

    Raises:
        ConfigError: a bad file or override.
    """
    rig = load_rig(opts.rig)
    assignments = list(opts.assignments)
    if opts.pulses:
        existing = rig.table("disturbance").get("pulse", [])
        assignments.append(("disturbance.pulse", [*existing, *map(dict, opts.pulses)]))
    return with_assignments(rig, assignments) if assignments else rig


def run_once(
    opts: RunOptions,
    *,
    on_status: Callable[[LoopStatus], None] | None = None,
    register_stop: Callable[[Callable[[str], None]], None] | None = None,
    run_versions: dict[str, str] | None = None,
    git_rev: str | None = None,
    sinks: Sequence[MessageSink] = (),
) -> RunResult:
    """Run once. Errors before the loop starts (bad rig, missing interface)
    are raised; errors during the loop end the run cleanly (drive disabled,
    event logged, log finalised) and are returned in ``RunResult.error``.

    ``sinks`` get every message of the log as it is written (``hil run --foxglove``:
    a :class:`hil.runlog.live.LiveView`); the caller opens and closes them.

    Raises:
        ConfigError, BackendUnavailable, HilError: before anything was logged.
        NoCard: no card answered the handshake (nothing ran, nothing was enabled;
            the log, finalised, has the ``no_card`` event and the Hello frame).
    """
    if opts.rt is not None and opts.lockstep:
        raise ConfigError(
            "--rt is for real-time runs: a lockstep run never sleeps and would hold its CPU"
        )
    rig = configured_rig(opts)
    controller = build_controller(
        opts.controller, rig, eta=opts.eta, eta_mode=opts.eta_mode, gains=opts.gains
    )
    frames = FrameCollector()
    sim_options = opts.sim_options
    if opts.faults:
        sim_options = {
            **sim_options,
            "faults": (*sim_options.get("faults", ()), *opts.faults),
        }
    backend = open_backend(
        opts.backend,
        rig,
        lockstep=opts.lockstep,
        seed=opts.seed,
        initial_angle_rad=opts.initial_angle_rad,
        tap=frames.tap,
        sim_options=sim_options,
    )
    result = RunResult(options=opts, summary=RunSummary(), rig=rig, backend=backend.description)
    try:
        log_path = opts.log_path
        if log_path is None:
            raise ConfigError("no log path given")
        try:
            log_path.parent.mkdir(parents=True, exist_ok=True)
            recorder = McapRecorder(log_path, sinks=sinks)
        except OSError as err:
            raise ConfigError(f"cannot write the log {log_path}: {err.strerror}") from err
    except BaseException:
        backend.close()
        raise
    result.log_path = log_path
    rt_context = realtime(opts.rt) if opts.rt is not None else nullcontext(None)
    with recorder, rt_context as rt_report:
        loop = ControlLoop(
            backend.card,
            controller,
            rig,
            recorder=recorder,
            lockstep=opts.lockstep,
            frames=frames,
            truth=backend.truth if backend.sim is not None else None,
            on_status=on_status,
            backend=opts.backend,
        )
        meta = _run_metadata(
            opts,
            rig,
            controller,
            backend,
            run_versions if run_versions is not None else versions(),
            git_rev if git_rev is not None else git_revision(),
        )
        meta["estimator"] = json.dumps(loop.estimator.describe())
        if isinstance(rt_report, RtReport):
            meta["realtime"] = json.dumps(rt_report.to_dict())
        recorder.metadata("run", meta)
        if register_stop is not None:
            register_stop(loop.request_stop)
        try:
            loop.run(opts.duration_s)
        except (HilError, KeyboardInterrupt) as err:
            result.error = err if isinstance(err, HilError) else Interrupted(str(err))
        finally:
            result.summary = loop.summary
            try:
                backend.close()
            except HilError as err:
                log.warning("closing the backend: %s", err)
            loop.flush_frames()  # what closing the card sent (its disable)
            _log_sim_events(recorder, backend, 0 if opts.lockstep else loop.wall0_ns)
    if isinstance(result.error, NoCard):
        # Not a run: one line says so, no summary of zeros.
        raise result.error
    return result


def _log_sim_events(recorder: McapRecorder, backend: Backend, wall0_ns: int) -> None:
    """Copy the simulated card's own events (watchdog, limits, e-stop) to ``/sim/events``."""
    if backend.sim_events is None:
        return
    for t_s, kind, message in backend.sim_events:
        log_ns = wall0_ns + round(t_s * 1e9)
        recorder.write("/sim/events", log_ns, {"t": t_s, "kind": kind, "message": message})
