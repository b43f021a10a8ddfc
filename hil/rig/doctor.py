"""``hil doctor``: a preflight check of a rig before anything moves.

It never enables the drive. Each check passes or fails with a hint:

1. the interface is present and up (and, for SocketCAN, its bitrate);
2. the card answers the handshake with a compatible protocol version;
3. feedback arrives for every SYNC, and the round-trip latency;
4. the encoders are sane: a pendulum hanging down reads about pi, the cart is
   inside the rail;
5. no limit switch is pressed and no fault is latched;
6. the card reports every drive disabled (doctor enables none: a card that says otherwise
   does not do what the host asks, docs/safety.md "Signals and a card that lies").
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import statistics
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from drivers.base import Card
from drivers.registry import parse_uri, socketcan_up
from drivers.types import Feedback
from firmware_protocol import BITRATE
from hil.errors import BackendUnavailable, CardTimeout, HilError, ProtocolMismatch
from hil.rig.backends import Backend, is_simulated, open_backend
from hil.rig.config import RigConfig

log = logging.getLogger(__name__)

#: How far from pi a hanging pendulum may read, rad (it may swing a little).
HANGING_TOLERANCE_RAD = 0.3


@dataclass(frozen=True)
class Check:
    """One preflight check: ``ok`` with a one-line ``detail``, and a ``hint`` if not."""

    name: str
    ok: bool
    detail: str
    hint: str = ""


def _interface_check(uri: str) -> Check:
    if is_simulated(uri):
        return Check("interface", True, "simulated card (vcan): started by hil")
    try:
        parsed = parse_uri(uri)
    except BackendUnavailable as err:
        return Check("interface", False, str(err), "see `hil run --help` for backend URIs")
    if parsed.scheme == "socketcan":
        name = parsed.channel
        if not Path("/sys/class/net", name).exists():
            return Check(
                "interface",
                False,
                f"SocketCAN interface {name!r} not found",
                "no kernel CAN here: plug in the adapter, load its driver, or use --backend vcan",
            )
        if not socketcan_up(name):
            return Check(
                "interface",
                False,
                f"{name} is down",
                f"ip link set {name} up type can bitrate {BITRATE}",
            )
        bitrate = _socketcan_bitrate(name)
        if bitrate is not None and bitrate != BITRATE:
            return Check(
                "interface",
                False,
                f"{name} is up at {bitrate} bit/s, the card speaks {BITRATE}",
                f"ip link set {name} down && ip link set {name} up type can bitrate {BITRATE}",
            )
        rate = "bitrate unknown" if bitrate is None else f"{bitrate} bit/s"
        return Check("interface", True, f"{name} is up ({rate})")
    if parsed.scheme in ("serial", "slcan"):
        path = Path(parsed.channel)
        if "://" not in parsed.channel and not path.exists():
            return Check(
                "interface",
                False,
                f"{parsed.channel} does not exist",
                "is the adapter plugged in? (ls /dev/ttyUSB* /dev/ttyACM*)",
            )
        return Check("interface", True, f"{parsed.channel} present")
    return Check("interface", True, f"{parsed.interface}:{parsed.channel} (not inspected)")


def _socketcan_bitrate(name: str) -> int | None:
    ip = shutil.which("ip")
    if ip is None:
        return None
    try:
        out = subprocess.run(
            [ip, "-details", "-json", "link", "show", name],
            capture_output=True,
            text=True,
            timeout=2,
            check=False,
        )
        info = json.loads(out.stdout)[0]
        return int(info["linkinfo"]["info_data"]["bittiming"]["bitrate"])
    except (OSError, subprocess.SubprocessError, ValueError, KeyError, IndexError, TypeError):
        return None


def _encoder_checks(rig: RigConfig, fb: Feedback) -> list[Check]:
    checks = []
    x = fb.y[0]
    inside = abs(x) < rig.rail.soft_limit_m
    checks.append(
        Check(
            "cart position",
            inside,
            f"x = {x:+.4f} m (soft limit ±{rig.rail.soft_limit_m} m)",
            ""
            if inside
            else "move the cart to the middle of the rail, or check the x "
            "encoder's zero_count and counts_per_unit",
        )
    )
    for name, th in zip(rig.output_names[1:], fb.y[1 : rig.n_outputs], strict=False):
        off = abs(abs(th) - math.pi)
        ok = off < HANGING_TOLERANCE_RAD
        checks.append(
            Check(
                f"{name} encoder",
                ok,
                f"{name} = {th:+.4f} rad ({math.degrees(th):+.1f}°), hanging down reads ±π",
                ""
                if ok
                else "let the pendulum hang still, then check the encoder's "
                "zero_count (upright = 0) and counts_per_unit (counts/rad)",
            )
        )
    return checks


def _status_check(fb: Feedback) -> Check:
    bad = []
    for axis, st in enumerate(fb.status):
        flags = st.flag_names
        if st.fault.name != "NONE" or flags:
            bad.append(f"axis {axis}: {st.fault.name} {' '.join(flags)}".strip())
    if bad:
        return Check(
            "limits and faults",
            False,
            "; ".join(bad),
            "move the cart off the limit switch; release the e-stop; the run clears latched "
            "faults at start",
        )
    return Check("limits and faults", True, "no limit switch pressed, no fault latched")


def _drive_check(enabled_axes: set[int], samples: int) -> Check:
    """Whether any of ``samples`` feedback sets reported a drive enabled (``enabled_axes``)."""
    if enabled_axes:
        axes = ", ".join(map(str, sorted(enabled_axes)))
        return Check(
            "drive off",
            False,
            f"the card reports the drive of axis {axes} enabled, but nothing enabled it",
            "the card's enable state does not follow the host: check its firmware before "
            "any run (hil run trips on this, exit 6)",
        )
    return Check("drive off", True, f"every drive disabled in all {samples} feedback sets")


def _feedback_checks(rig: RigConfig, card: Card, cycles: int) -> list[Check]:
    rtt_us: list[float] = []
    fb: Feedback | None = None
    enabled_axes: set[int] = set()
    timeout = max(0.05, 4 * rig.period_s)
    missed = 0
    for k in range(cycles):
        t0 = time.monotonic()
        card.sync(k)
        try:
            fb = card.read_feedback(k, timeout)
        except CardTimeout:
            missed += 1
            continue
        rtt_us.append((fb.rx_time_s - t0) * 1e6)
        enabled_axes.update(axis for axis, st in enumerate(fb.status) if st.enabled)
        time.sleep(rig.period_s)
    if fb is None:
        return [
            Check(
                "feedback",
                False,
                f"no feedback for any of {cycles} SYNCs",
                "the card answers the handshake but not SYNC: check its node id and firmware",
            )
        ]
    med = statistics.median(rtt_us)
    ok = missed == 0 and med < rig.period_s * 1e6 / 2
    checks = [
        Check(
            "feedback latency",
            ok,
            f"{cycles - missed}/{cycles} SYNCs answered; round trip median {med:.0f} µs, "
            f"max {max(rtt_us):.0f} µs (period {rig.period_s * 1e3:.0f} ms)",
            ""
            if ok
            else "lost or slow feedback: check the bus termination and load, or the "
            "USB adapter's latency timer",
        )
    ]
    checks += _encoder_checks(rig, fb)
    checks.append(_status_check(fb))
    checks.append(_drive_check(enabled_axes, len(rtt_us)))
    return checks


def run_doctor(
    uri: str,
    rig: RigConfig,
    *,
    cycles: int = 50,
    sim_options: dict[str, object] | None = None,
) -> list[Check]:
    """Run every preflight check against the backend ``uri``; the drive stays disabled.

    For ``vcan`` the simulated pendulum hangs down, as on a rig at rest;
    ``sim_options`` go to the simulated card (tests).
    """
    checks = [_interface_check(uri)]
    if not checks[0].ok:
        return checks
    backend: Backend | None = None
    try:
        backend = open_backend(uri, rig, initial_angle_rad=math.pi, sim_options=sim_options)
    except HilError as err:
        checks.append(Check("open", False, str(err), "see the interface check"))
        return checks
    try:
        card = backend.card
        try:
            info = card.handshake()
        except ProtocolMismatch as err:
            checks.append(
                Check(
                    "handshake",
                    False,
                    str(err),
                    "host and card firmware speak different protocol versions",
                )
            )
            return checks
        except CardTimeout as err:
            checks.append(
                Check(
                    "handshake",
                    False,
                    str(err),
                    f"is the card powered, at node id {rig.node_id}, on this bus?",
                )
            )
            return checks
        checks.append(
            Check(
                "handshake",
                True,
                f"protocol {info.proto_major}.{info.proto_minor}, firmware "
                f"{'.'.join(map(str, info.fw_version))}, {info.axis_count} axes, "
                f"boot {info.boot_counter}",
            )
        )
        checks += _feedback_checks(rig, card, cycles)
    except HilError as err:
        checks.append(Check("card", False, str(err), "the card stopped answering"))
    finally:
        backend.close()
    return checks
