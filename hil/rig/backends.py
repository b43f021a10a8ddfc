"""Backends by URI: ``vcan`` (a simulated card started here) or real hardware.

``vcan`` puts the simulated card on SocketCAN ``vcan0`` when it is up, else on a
private in-process link (:mod:`drivers.local_bus`: frames as tuples, no python-can, the
fastest);
``vcan:local`` always takes that private bus (parallel runs cannot see each other),
``vcan:virtual`` python-can's own ``virtual`` interface on a private channel (the same
frames through python-can's code: deep copies and queues), ``vcan:vcan0`` insists on the
kernel's.

``vcan`` starts the simulated rig and card (:mod:`sim_backend`) and connects the
same :class:`drivers.can_card.CanCard` that drives a real card, over SocketCAN's
``vcan0`` where the kernel has one that is up (or python-can's virtual bus), else
:class:`drivers.local_card.LocalCard` (the same protocol logic, :class:`FramedCard`'s)
over a two-ended in-process link (no kernel needed). Every other URI goes to
:func:`drivers.registry.open_card`. python-can is imported only where a python-can bus is
opened: the in-process link needs none of it.
"""

from __future__ import annotations

import functools
import logging
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

from drivers.base import Card
from drivers.registry import open_card, socketcan_up
from drivers.types import AxisConfig, FrameTap
from hil.errors import BackendUnavailable, ConfigError
from hil.rig.config import RigConfig

if TYPE_CHECKING:
    import can

    from sim_backend.firmware_api import Firmware

log = logging.getLogger(__name__)

SIM_SCHEMES = ("vcan",)

FIRMWARES: Final = ("python", "c")
"""The simulated card's firmwares (``--firmware``): the Python model of the card
(:class:`sim_backend.firmware.CardFirmware`) or the portable C card of
``firmware_protocol/c`` (:class:`sim_backend.c_firmware.CFirmware`)."""

SIMS: Final = ("auto", "python", "c")
"""The simulated rig's implementations (``--sim``): ``c`` the compiled sim
(:class:`sim_backend.c_sim.CSim`: the C card on the physics in C, bit for bit the Python
sim's), ``python`` the sim in Python (its card per ``--firmware``), ``auto`` (the default)
the compiled one for a lockstep run with the default firmware where a C compiler exists
and the scenario is one it covers, else the Python one."""

#: A pause of the host process longer than this, s, is skipped by the in-process
#: simulated card's clock (and logged as a ``clock_stall`` sim event).
STALL_SKIP_S = 0.02


def axis_configs(rig: RigConfig) -> list[AxisConfig]:
    """The host's SI conversion of each card axis, from the rig's ``[[encoders]]``."""
    return [
        AxisConfig(
            name=e.name, unit=e.unit, counts_per_unit=e.counts_per_unit, zero_count=e.zero_count
        )
        for e in rig.encoders
    ]


def is_simulated(uri: str) -> bool:
    """Whether ``uri`` names a simulated card started by hil."""
    return uri.split(":", 1)[0] in SIM_SCHEMES


@dataclass
class Backend:
    """An open card plus, for ``vcan``, the simulated card behind it."""

    card: Card
    description: str
    sim: Any | None = None  # sim_backend.link_node.SimLinkNode or can_node.SimCanNode
    sim_events: list[tuple[float, str, str]] | None = None  # filled by close()
    #: the simulated card's node, kept after close() for :meth:`take_sim_events`
    _node: Any | None = field(default=None, init=False, repr=False)
    _events_taken: int = field(default=0, init=False, repr=False)
    _firmware: Any | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self._node = self.sim
        # the simulated card's firmware, whose event count take_sim_events reads (None: a
        # sim without one, asked through its node every time)
        self._firmware = getattr(self.sim, "firmware", None)

    def take_sim_events(self) -> list[tuple[float, str, str]]:
        """The simulated card's events not taken yet, oldest first, as ``(t_s, kind,
        message)`` (``t_s`` on the card's clock, s); ``[]`` for hardware. Works after
        :meth:`close` too (the events of the close itself)."""
        node = self._node
        if node is None:
            return []
        fw = self._firmware
        # The usual cycle, nothing new: told by the count alone, without the node's lock
        # and calls (~4 k instructions a cycle; an int's read needs no lock, and a count
        # read just before the card's thread notes one more is taken the next cycle).
        if fw is not None and fw.event_count <= self._events_taken:
            return []
        self._events_taken, new = node.events_since(self._events_taken)
        if not new:  # the usual cycle (the loop asks every cycle): no comprehension's call
            return []
        return [(e.t_s, e.kind, e.message) for e in new]

    def truth_lookup(self) -> Callable[[int, float], dict[str, Any] | None]:
        """What the loop calls a cycle for ``/sim/truth``: :meth:`truth_record`, or while
        the simulated card runs its ``truth_record_for`` itself (every sim takes the seq
        mod 65536; one Python call a cycle less)."""
        fast = getattr(self.sim, "truth_record_for", None)
        return fast if callable(fast) else self.truth_record

    def truth(self, k: int) -> dict[str, Any] | None:
        """Ground truth the simulated card latched at cycle ``k`` (None for hardware)."""
        if self.sim is None:
            return None
        # A new dict each call: the caller may keep or change it.
        truth: dict[str, Any] | None = self.sim.truth_dict_for(k & 0xFFFF)
        return truth

    def truth_record(self, k: int, t_s: float) -> dict[str, Any] | None:
        """``/sim/truth``'s record of cycle ``k`` at ``t_s``: ``{"k": k, "t": t_s}`` and
        :meth:`truth` (None for hardware, or a cycle the card did not latch)."""
        truth = self.truth(k)
        return None if truth is None else {"k": k, "t": t_s, **truth}

    def close(self) -> None:
        """Close the card (drive disabled) and stop the sim. Idempotent."""
        try:
            self.card.close()
        finally:
            if self.sim is not None:
                self.sim.close()
                self.sim_events = list(self.sim.events)
                self.sim = None


def sim_params(rig: RigConfig) -> Any:
    """The simulator's parameters from the rig file (frozen; made once per rig:
    :meth:`RigConfig.derived`).

    Raises:
        ConfigError: the sim rejects a value.
    """
    return rig.derived("sim_params", _make_sim_params)


def _make_sim_params(rig: RigConfig) -> Any:
    from sim_backend.params import SimParams

    try:
        return SimParams.from_dict(rig.to_dict()["tables"])
    except ValueError as err:
        raise ConfigError(f"{rig.source}: {err}") from err


def pulse_disturbances(rig: RigConfig) -> list[Any]:
    """The rig's ``[[disturbance.pulse]]`` tables as the sim's pulse disturbances.

    Raises:
        ConfigError: a pulse table is invalid.
    """
    pulses = rig.table("disturbance").get("pulse", [])
    if isinstance(pulses, Mapping):
        pulses = [pulses]
    out = []
    for i, p in enumerate(pulses):
        where = f"{rig.source} [[disturbance.pulse]] #{i}"
        if not isinstance(p, Mapping):
            raise ConfigError(f"{where}: must be a table")
        unknown = set(p) - {"t_start_s", "width_s", "force_N", "target"}
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        from sim_backend.card_types import PulseDisturbance  # made only for a pulse

        try:
            out.append(
                PulseDisturbance(
                    t_start_s=float(p["t_start_s"]),
                    width_s=float(p["width_s"]),
                    force_N=float(p["force_N"]),
                    target=p.get("target", "cart"),
                )
            )
        except KeyError as err:
            raise ConfigError(f"{where}: missing key {err.args[0]!r}") from err
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{where}: {err}") from err
    return out


def firmware_class(name: str) -> Callable[..., Firmware]:
    """The simulated card's firmware named ``name`` (one of :data:`FIRMWARES`); both take
    :class:`sim_backend.firmware_core.FirmwareCore`'s arguments. For ``"c"`` the library is
    built (on first use) and loaded here, so a missing compiler fails before any bus or
    pty is opened.

    Raises:
        ConfigError: ``name`` is not one of :data:`FIRMWARES`.
        BackendUnavailable: ``"c"``, and the C firmware cannot be built or loaded (no C
            compiler, a failed build): one line, exit code 3.
    """
    if name == "python":
        from sim_backend.firmware import CardFirmware

        return CardFirmware
    if name != "c":
        raise ConfigError(f"--firmware must be {' or '.join(FIRMWARES)}, got {name!r}")
    from sim_backend.c_firmware import CFirmware, CFirmwareUnavailable, load_library

    try:
        load_library()
    except CFirmwareUnavailable as err:
        raise BackendUnavailable(str(err)) from err
    return CFirmware


@functools.cache
def compiled_sim() -> Callable[..., Firmware] | str:
    """The compiled sim's class with its library built and loaded (once per process), or
    why it cannot be (no C compiler, a failed build)."""
    from sim_backend.c_sim import CFirmwareUnavailable, CSim, load_sim_library

    try:
        load_sim_library()
    except CFirmwareUnavailable as err:
        return str(err)
    return CSim


@functools.cache
def _say_fallback(why: str) -> None:
    """The one log line of a process whose lockstep runs fall back to the Python sim."""
    log.warning("the compiled sim is unavailable, lockstep runs use the Python sim: %s", why)


def sim_class(
    sim: str,
    firmware: str,
    *,
    lockstep: bool,
    disturbances: Sequence[Any] = (),
    operator: Any = None,
) -> Callable[..., Firmware]:
    """The simulated card's class for ``--sim`` (:data:`SIMS`) and ``--firmware``:
    ``auto`` gives the compiled sim to a lockstep run with the default firmware where it
    can be built and covers the scenario, else the Python sim of ``firmware``.

    Raises:
        ConfigError: an unknown ``sim``, or ``c`` for a scenario the compiled sim does not
            cover (:func:`sim_backend.c_sim.unsupported`: more than 16 force pulses).
        BackendUnavailable: ``c`` and the compiled sim cannot be built (no C compiler),
            or ``--firmware c`` and the C firmware cannot.
    """
    if sim not in SIMS:
        raise ConfigError(f"--sim must be {' or '.join(SIMS)}, got {sim!r}")
    if sim == "python":
        return firmware_class(firmware)
    from sim_backend.c_sim import unsupported

    why = unsupported(disturbances, operator)
    if sim == "c":
        if why is not None:
            raise ConfigError(f"--sim c: {why}; use --sim python")
        compiled = compiled_sim()
        if isinstance(compiled, str):
            raise BackendUnavailable(compiled)
        return compiled
    if not lockstep or firmware != "python":
        return firmware_class(firmware)
    if why is not None:
        log.info("the Python sim runs this: %s", why)
        return firmware_class(firmware)
    compiled = compiled_sim()
    if isinstance(compiled, str):
        _say_fallback(compiled)
        return firmware_class(firmware)
    return compiled


def rig_fault_plan(rig: RigConfig, specs: Sequence[Any] = (), transport: str = "can") -> Any:
    """The simulated card's faults (:class:`sim_backend.faults.FaultPlan`): the rig's
    ``[[fault]]`` tables, then ``specs`` (``--fault`` strings or fault objects), checked
    against ``transport`` (``"can"``, ``"serial"`` or ``"slcan"``).

    Raises:
        ConfigError: a bad table or specification, or a fault the transport cannot carry.
    """
    from sim_backend.faults import FaultPlan, fault_from_table, fault_plan

    tables = rig.tables.get("fault", ())
    if isinstance(tables, Mapping):
        tables = [tables]
    try:
        from_rig = [fault_from_table(t, f"[[fault]] #{i}") for i, t in enumerate(tables)]
    except ValueError as err:
        raise ConfigError(f"{rig.source}: {err}") from err
    try:
        plan = FaultPlan((*from_rig, *fault_plan(specs).faults))
        plan.check_transport(transport)  # type: ignore[arg-type]
    except ValueError as err:
        raise ConfigError(str(err)) from err
    return plan


def _bus_pair(interface: str, channel: str) -> tuple[can.BusABC, can.BusABC]:
    """Two ends of python-can ``interface`` on ``channel``: the card's, the host's.

    Raises:
        BackendUnavailable: python-can cannot open them.
    """
    import can

    try:
        sim_bus = can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ImportError) as err:
        raise BackendUnavailable(f"cannot open the simulated bus: {err}") from err
    try:
        return sim_bus, can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ImportError) as err:
        sim_bus.shutdown()
        raise BackendUnavailable(f"cannot open the simulated bus: {err}") from err


def open_backend(
    uri: str,
    rig: RigConfig,
    *,
    lockstep: bool = False,
    seed: int = 0,
    initial_angle_rad: float = 0.0,
    tap: FrameTap | None = None,
    sim_options: Mapping[str, Any] | None = None,
    bitrate: int = 1_000_000,
) -> Backend:
    """Open the backend named by ``uri`` for ``rig``.

    Args:
        uri: ``vcan`` or a hardware URI (``can0``, ``slcan:PATH``, ...).
        lockstep: simulated card only: each SYNC advances one period.
        seed: simulated card only: seed of its encoder noise.
        initial_angle_rad: simulated card only: initial angle of every link.
        tap: frame tap for raw-frame logging.
        sim_options: extra keyword arguments for the simulated card's firmware;
            ``faults`` (``--fault`` strings) are added to the rig's ``[[fault]]`` tables.

    Raises:
        BackendUnavailable: the interface is missing or the URI is unknown.
        ConfigError: ``--lockstep`` asked of real hardware, or a bad sim value.
    """
    axes = axis_configs(rig)
    sim_kw = dict(sim_options or {})
    firmware_name = sim_kw.pop("firmware", "python")
    sim_name = sim_kw.pop("sim", "auto")
    if firmware_name not in FIRMWARES:
        raise ConfigError(f"--firmware must be {' or '.join(FIRMWARES)}, got {firmware_name!r}")
    if sim_name not in SIMS:
        raise ConfigError(f"--sim must be {' or '.join(SIMS)}, got {sim_name!r}")
    if not is_simulated(uri):
        if firmware_name != "python":
            raise ConfigError(f"--firmware needs a simulated backend (vcan), not '{uri}'")
        if sim_name != "auto":
            raise ConfigError(f"--sim needs a simulated backend (vcan), not '{uri}'")
        if lockstep:
            raise ConfigError(f"--lockstep needs a simulated backend (vcan), not '{uri}'")
        if sim_kw.get("faults"):
            raise ConfigError(f"--fault needs a simulated backend (vcan), not '{uri}'")
        if rig.tables.get("fault"):
            log.warning("%s: [[fault]] ignored: faults go into a simulated card only", rig.source)
        return Backend(
            card=open_card(uri, axes, node_id=rig.node_id, tap=tap, bitrate=bitrate),
            description=uri,
        )

    operator = sim_kw.get("operator")
    if isinstance(operator, list | tuple):
        from sim_backend.operator import parse_operator

        # the vcan backend's own option: --operator actions, as for hil sim
        try:
            sim_kw["operator"] = parse_operator(operator)
        except ValueError as err:
            raise ConfigError(str(err)) from err
    params = sim_params(rig)
    specs = sim_kw.pop("faults", None) or ()
    planned = specs or rig.tables.get("fault")  # else None: no fault module imported
    firmware_kw: dict[str, Any] = {
        "disturbances": pulse_disturbances(rig),
        "watchdog_timeout_ms": rig.safety.watchdog_ms,
        "faults": rig_fault_plan(rig, specs) if planned else None,
    }
    firmware_kw.update(sim_kw)
    firmware_cls = sim_class(
        sim_name,
        firmware_name,
        lockstep=lockstep,
        disturbances=firmware_kw["disturbances"],
        operator=firmware_kw.get("operator"),
    )
    where_to = uri.split(":", 1)[1] if ":" in uri else "auto"
    if where_to not in ("auto", "local", "virtual", "vcan0"):
        raise BackendUnavailable(
            f"unknown simulated bus {uri!r}: use vcan, vcan:local, vcan:virtual or vcan:vcan0"
        )
    if where_to == "vcan0" and not socketcan_up("vcan0"):
        raise BackendUnavailable("vcan:vcan0 asked for, but SocketCAN vcan0 is missing or down")
    if where_to == "vcan0" or (where_to == "auto" and socketcan_up("vcan0")):
        where = "SocketCAN vcan0"
        kernel_bus = True
        buses: tuple[can.BusABC, can.BusABC] | None = _bus_pair("socketcan", "vcan0")
    elif where_to == "virtual":
        channel = f"hil-{uuid.uuid4().hex[:12]}"
        where = f"python-can virtual bus '{channel}'"
        kernel_bus = False
        buses = _bus_pair("virtual", channel)
    else:
        channel = f"hil-{uuid.uuid4().hex[:12]}"
        where = f"in-process bus '{channel}'"
        buses = None
    firmware = firmware_cls(
        params,
        node_id=rig.node_id,
        lockstep=lockstep,
        seed=seed,
        initial_angle_rad=initial_angle_rad,
        **firmware_kw,
    )
    # The card shares this process: it is polled from the host's own thread (every
    # frame the host sends is handed to it at once, and it is polled while the host
    # waits), lockstep or real time. In real time its clock follows the wall clock,
    # except that a pause of the host's thread longer than STALL_SKIP_S (a VM
    # deschedule, a long GC) is skipped: with a card thread of its own, such a pause
    # advanced the simulated world while the host could not act, and tripped the
    # card's watchdog for a host that never stalled on a real rig.
    # On kernel vcan0 a frame takes its time through the kernel, so a real-time card
    # there keeps a thread of its own (and a pause of the whole process is skipped).
    skip_stalls_s = None if lockstep else STALL_SKIP_S
    card: Card
    node: Any
    if buses is None:
        # A link of two ends in this process: frames as tuples, without python-can's
        # Message per frame, the virtual bus's deep copy and queue locks.
        from drivers.local_bus import local_bus_pair
        from drivers.local_card import LocalCard
        from sim_backend.link_node import SimLinkNode

        sim_end, host_end = local_bus_pair(channel)
        node = SimLinkNode(sim_end, firmware, owns_link=True, skip_stalls_s=skip_stalls_s)
        card = LocalCard(host_end, axes, node_id=rig.node_id, peer=node, tap=tap)
    else:
        from drivers.can_card import CanCard
        from sim_backend.can_node import SimCanNode

        sim_bus, host_bus = buses
        node = SimCanNode(sim_bus, firmware, owns_bus=True, skip_stalls_s=skip_stalls_s)
        if lockstep or not kernel_bus:
            card = CanCard(host_bus, axes, node_id=rig.node_id, peer=node, tap=tap)
        else:
            node.start()
            card = CanCard(host_bus, axes, node_id=rig.node_id, tap=tap)
    mode = "lockstep" if lockstep else "real time"
    if getattr(firmware_cls, "COMPILED", False):
        mode += ", compiled sim"
    log.info("simulated %s rig on %s (%s)", rig.name, where, mode)
    return Backend(
        card=card, description=f"vcan: simulated {rig.name} rig on {where}, {mode}", sim=node
    )


def sim_pulse(t_start_s: float, width_s: float, force_N: float, target: str = "cart") -> Any:
    """One force pulse for the simulated rig (``sim_options["disturbances"]``).

    The campaigns and experiments build their pulses here, so only :mod:`hil.rig`
    reaches into :mod:`sim_backend` (docs/architecture.md).

    Args:
        t_start_s: start, s of simulation time.
        width_s: duration, s.
        force_N: force, N.
        target: ``"cart"`` or ``"pole"`` (the tip of the top link).

    Raises:
        ValueError: an invalid pulse.
    """
    from sim_backend.firmware import PulseDisturbance

    return PulseDisturbance(t_start_s, width_s, force_N, target)  # type: ignore[arg-type]
