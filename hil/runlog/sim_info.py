"""Summary of a ``hil sim`` log for ``hil info``: what ran, how long, what the card saw.

A sim log (:func:`hil.runlog.contents.log_kind` ``== "sim"``) is the simulated card's own
record (:mod:`hil.sim.sim_log`), not a host run: it has no control cycles, so
:func:`hil.runlog.info.run_info` has nothing to say about it. :func:`sim_info` computes a
:class:`SimInfo` from it (truncated files included); :func:`format_sim_info` renders it as
text lines. Nothing here prints.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from hil.runlog.contents import describe_rig, sim_metadata
from hil.runlog.mcap_read import RunLog

__all__ = ["SimInfo", "format_sim_info", "sim_info", "sim_info_dict"]


@dataclass(frozen=True)
class SimInfo:
    """What ``hil info`` reports about a sim log. Times are simulation time, s.

    Attributes:
        path: the file.
        truncated: the file was not closed by the sim process.
        message_count: messages recovered.
        format: metadata ``format`` (``hil-sim/1``), None if absent.
        rig_name, rig_kind: from metadata ``rig``.
        period_s: control period of the rig, s.
        node_id: the card's node id.
        transport: ``pty``, ``slcan-pty`` or ``vcan0``.
        endpoint: where the card listened (the pty's path, ``vcan0``).
        backend_uri: the ``hil run --backend`` URI that reached it.
        lockstep: each Sync advanced one period (else real time).
        hold: real time: the plant was held until the first enable.
        seed: encoder-noise seed.
        initial_angle_rad: initial angle of every link, rad.
        watchdog_ms: the card's watchdog timeout at boot, ms (a host sets its own).
        rk4_hz: the plant's integration rate, Hz.
        faults: the injected faults (``--fault`` and the rig's ``[[fault]]``).
        sim_time_s: the last simulation time in the log, s (None: no timed message).
        syncs: Syncs the card latched (``/sim/truth``).
        commands: Commands the card received (``/sim/command``).
        first_command_s, last_command_s: when the first and last Command came, s.
        stop_message: the process's ``stop`` event (None: not in the file).
        card_events: the card's events ``{t, kind, message}`` (``/sim/events``).
        topics: message count per topic.
        kind: always ``"sim"`` (tells a sim summary from a run's in ``--json``).
    """

    path: str
    truncated: bool
    message_count: int
    format: str | None
    rig_name: str | None
    rig_kind: str | None
    period_s: float | None
    node_id: int | None
    transport: str | None
    endpoint: str | None
    backend_uri: str | None
    lockstep: bool | None
    hold: bool | None
    seed: int | None
    initial_angle_rad: float | None
    watchdog_ms: int | None
    rk4_hz: float | None
    faults: list[Any]
    sim_time_s: float | None
    syncs: int
    commands: int
    first_command_s: float | None
    last_command_s: float | None
    stop_message: str | None
    card_events: list[dict[str, Any]]
    topics: dict[str, int] = field(default_factory=dict)
    kind: str = "sim"


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _str(v: Any) -> str | None:
    return None if v is None or v == "" else str(v)


def _times(messages: Sequence[Mapping[str, Any]]) -> list[float]:
    return [t for t in (_num(m.get("t")) for m in messages) if t is not None]


def sim_info(runlog: RunLog) -> SimInfo:
    """Summarise the sim log ``runlog``. Never raises on missing topics or metadata."""
    meta = sim_metadata(runlog)
    rig_raw = meta.get("rig")
    rig: Mapping[str, Any] = rig_raw if isinstance(rig_raw, Mapping) else {}
    commands = runlog.topic("/sim/command")
    cmd_times = _times(commands)
    all_times = [
        t
        for topic in ("/sim/truth", "/sim/command", "/sim/events", "/events")
        for t in _times(runlog.topic(topic))
    ]
    stops = [e for e in runlog.topic("/events") if e.get("kind") == "stop"]
    lockstep = meta.get("lockstep")
    hold = meta.get("hold")
    faults = meta.get("faults")
    return SimInfo(
        path=runlog.path,
        truncated=runlog.truncated,
        message_count=runlog.recovered_count,
        format=_str(meta.get("format")),
        rig_name=_str(rig.get("name")),
        rig_kind=_str(rig.get("kind")),
        period_s=_num(meta.get("period_s", rig.get("period_s"))),
        node_id=_int(meta.get("node_id")),
        transport=_str(meta.get("transport")),
        endpoint=_str(meta.get("endpoint")),
        backend_uri=_str(meta.get("backend_uri")),
        lockstep=lockstep if isinstance(lockstep, bool) else None,
        hold=hold if isinstance(hold, bool) else None,
        seed=_int(meta.get("seed")),
        initial_angle_rad=_num(meta.get("initial_angle_rad")),
        watchdog_ms=_int(meta.get("watchdog_ms")),
        rk4_hz=_num(meta.get("rk4_hz")),
        faults=list(faults) if isinstance(faults, list) else [],
        sim_time_s=max(all_times) if all_times else None,
        syncs=len(runlog.topic("/sim/truth")),
        commands=len(commands),
        first_command_s=min(cmd_times) if cmd_times else None,
        last_command_s=max(cmd_times) if cmd_times else None,
        stop_message=_str(stops[-1].get("message")) if stops else None,
        card_events=[
            {k: v for k, v in e.items() if k != "log_time_ns"} for e in runlog.topic("/sim/events")
        ],
        topics={t: len(m) for t, m in sorted(runlog.messages_by_topic.items())},
    )


def _fmt(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def format_sim_info(info: SimInfo, *, max_events: int = 20) -> list[str]:
    """Render ``info`` as text lines for ``hil info``."""
    lines = [
        f"sim log:    {info.path}",
        "            hil sim: the simulated card's own log, not a host run "
        "(no control cycles: hil plot, export and replay need the host's log)",
    ]
    if info.truncated:
        lines.append(
            f"truncated: {info.message_count} messages recovered (the sim process did not "
            "close the file)"
        )
    else:
        lines.append(f"messages:   {info.message_count} (file complete)")
    rig = describe_rig(info.rig_name, info.rig_kind, info.period_s)
    if info.node_id is not None:
        rig += f", card node {info.node_id}"
    lines.append(f"rig:        {rig}")
    transport = info.transport or "n/a"
    if info.endpoint:
        transport += f" on {info.endpoint}"
    if info.backend_uri:
        transport += f" (host: hil run --backend {info.backend_uri})"
    lines.append(f"transport:  {transport}")
    if info.lockstep is None:
        clock = "n/a"
    elif info.lockstep:
        clock = "lockstep (each Sync advances one period)"
    else:
        clock = "real time" + (", plant held until the first enable" if info.hold else "")
    lines.append(f"clock:      {clock}")
    card = [
        f"watchdog {info.watchdog_ms} ms at boot" if info.watchdog_ms is not None else None,
        f"RK4 {info.rk4_hz:g} Hz" if info.rk4_hz is not None else None,
        f"seed {info.seed}" if info.seed is not None else None,
        f"initial angle {info.initial_angle_rad:g} rad"
        if info.initial_angle_rad is not None
        else None,
        "faults: " + (", ".join(str(f) for f in info.faults) if info.faults else "none"),
    ]
    lines.append("card:       " + ", ".join(c for c in card if c))
    lines.append(f"duration:   {_fmt(info.sim_time_s, '.3f')} s of simulation time")
    host = f"{info.syncs} Syncs, {info.commands} Commands"
    if info.first_command_s is not None and info.last_command_s is not None:
        host += f" (Commands from t = {info.first_command_s:.3f} s to {info.last_command_s:.3f} s)"
    elif info.syncs == 0:
        host += " (no host ran against it)"
    lines.append(f"host:       {host}")
    if info.stop_message is not None:
        stop = info.stop_message
    elif info.truncated:
        stop = "unknown (the file ends before the sim process did)"
    else:
        stop = "n/a (no stop event)"
    lines.append(f"stop:       {stop}")
    lines.append(f"card events: {len(info.card_events)}")
    for ev in info.card_events[:max_events]:
        lines.append(
            f"  t = {_fmt(_num(ev.get('t')), '8.3f')} s  {ev.get('kind')}: {ev.get('message')}"
        )
    if len(info.card_events) > max_events:
        lines.append(f"  ... {len(info.card_events) - max_events} more")
    lines.append("topics:     " + ", ".join(f"{t} {n}" for t, n in info.topics.items()))
    return lines


def sim_info_dict(info: SimInfo) -> dict[str, Any]:
    """``info`` as a JSON-serialisable dict (for ``hil info --json``)."""
    return asdict(info)
