"""Tests of the card's state machine (sim_backend.firmware_core.FirmwareCore, through
CardFirmware and its frames): the initial state and the clock, the command watchdog, the
limit switches, the heartbeat, real time, reboot and the force pulses. The frames of
the protocol (handshake, feedback, enable, e-stop, bad input) are test_firmware.py.
"""

from __future__ import annotations

import math

import pytest

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from sim_backend.firmware import CardFirmware, PulseDisturbance
from tests.sim_backend.sim_fixtures import (
    ACC,
    CART_CPM,
    CART_MASS_KG,
    LIMIT_SWITCH_M,
    PERIOD_S,
    POLE_COM_M,
    POLE_MASS_KG,
    Host,
    fault_events,
    feedback,
    make_params,
)

# --- initial state, time ------------------------------------------------------------


@pytest.mark.parametrize(
    "initial_state",
    [0.2, (0.1, 0.0, 0.2, 0.0), (0.1, 0.0, [0.2], [0.0]), [0.1, 0.0, 0.2, 0.0]],
)
def test_initial_state_forms(initial_state: object) -> None:
    fw = CardFirmware(make_params(), initial_state=initial_state)  # type: ignore[arg-type]
    truth = fw.truth()
    assert truth.theta_rad == (0.2,)
    assert truth.x_m == (0.0 if isinstance(initial_state, float) else 0.1)


def test_initial_angle_rad_keyword() -> None:
    fw = CardFirmware(make_params(), initial_angle_rad=0.3)
    assert fw.truth().theta_rad == (0.3,) and fw.truth().x_m == 0.0
    assert CardFirmware(make_params()).truth().theta_rad == (0.0,)  # default: upright
    with pytest.raises(ValueError):
        CardFirmware(make_params(), initial_state=0.1, initial_angle_rad=0.3)


def _run_lockstep(seed: int, cycles: int = 200) -> list[tuple[int, bytes]]:
    fw = CardFirmware(make_params(noise_counts=0.7), seed=seed, initial_state=0.05)
    stream: list[tuple[int, bytes]] = []

    def tx(msg: m.Message) -> None:
        stream.extend(fw.handle(*encode(msg, 1), 0.0))

    tx(m.Hello())
    tx(m.SetWatchdog(50))
    tx(m.AxisEnable(1, 1))
    for k in range(cycles):
        tx(m.Sync(k))
        # A fixed, varied input sequence (no feedback: the same for both runs).
        tx(m.Command(k, 0, ACC, round(2e6 * math.sin(0.05 * k))))
    return stream


def test_lockstep_is_bit_reproducible() -> None:
    a = _run_lockstep(seed=42)
    b = _run_lockstep(seed=42)
    assert len(a) >= 200 * 5
    assert a == b
    # The seed really drives the encoder noise.
    assert _run_lockstep(seed=43) != a


def test_lockstep_time_advances_exactly_one_period_per_sync() -> None:
    fw = CardFirmware(make_params())
    host = Host(fw)
    times = []
    for k in range(50):
        _, ft = feedback(host.sync())
        times.append(ft.card_time_us)
        truth = fw.truth_for(k)
        assert truth is not None
        assert truth.t_s == pytest.approx(k * PERIOD_S, abs=1e-12)
    # PROTOCOL.md §5: the k-th sample is at t = k * period; 5 ms = 5000 µs.
    assert times == [5000 * k for k in range(50)]
    # Other frames do not move time in lockstep.
    host.send(m.Hello(), now_s=123.0)
    host.send(m.HostHeartbeat(1), now_s=456.0)
    assert fw.time_s == pytest.approx(49 * PERIOD_S)


def test_truth_for_keeps_the_last_64_and_matches_the_counts() -> None:
    fw = CardFirmware(make_params(offsets=(13, 0)), initial_state=0.3)
    host = Host(fw)
    counts = {}
    for k in range(70):
        axes, _ = feedback(host.sync())
        counts[k] = axes[0].count
    assert fw.truth_for(0) is None and fw.truth_for(5) is None
    assert fw.truth_for(6) is not None
    latest = fw.truth_for(69)
    assert latest is not None and fw.truth_for(69 + 65536) is latest
    for k in (6, 40, 69):
        truth = fw.truth_for(k)
        assert truth is not None
        assert counts[k] == math.floor(truth.x_m * CART_CPM) + 13


# --- watchdog ----------------------------------------------------------------------


@pytest.mark.parametrize("timeout_ms", [None, 37, 50])
def test_watchdog_trips_after_timeout_of_sim_time(timeout_ms: int | None) -> None:
    fw = CardFirmware(make_params(), initial_state=math.pi)
    host = Host(fw)
    if timeout_ms is not None:
        assert host.send(m.SetWatchdog(timeout_ms)) == [m.Ack(0x24, m.AckResult.OK, 0)]
    expected_ms = 100 if timeout_ms is None else timeout_ms  # §6.2 default: 100 ms
    assert host.enable() == m.Ack(0x22, m.AckResult.OK, 1)
    # Enabled at t = 0, no Command ever: the deadline is t = timeout; Sync k is at
    # 5k ms, so the first faulted sample is k = ceil(timeout / 5 ms).
    k_trip = math.ceil(expected_ms / 5)
    for k in range(k_trip):
        axes, ft = feedback(host.sync())
        assert axes[0].status == m.StatusFlags.ENABLED, k
        assert ft.state is m.CardState.RUNNING
    frames = host.sync()
    (event,) = fault_events(frames)
    assert event == m.FaultEvent(0, m.FaultCode.WATCHDOG, expected_ms * 1000)
    axes, ft = feedback(frames)
    assert axes[0].status == m.StatusFlags.WATCHDOG | m.StatusFlags.FAULT
    assert axes[0].fault is m.FaultCode.WATCHDOG
    assert ft.state is m.CardState.FAULT
    assert not fw.drive_enabled
    (ev,) = [e for e in fw.events if e.kind == "watchdog"]
    assert "watchdog" in ev.message and ev.t_s == pytest.approx(expected_ms / 1000)

    # Latched: Commands do not revive it, re-enabling is refused.
    for _ in range(10):
        host.command(1.0)
        axes, _ = feedback(host.sync())
        assert axes[0].fault is m.FaultCode.WATCHDOG
    assert host.enable() == m.Ack(0x22, m.AckResult.FAULT_ACTIVE, 1)
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, m.AckResult.OK, 1)]
    axes, ft = feedback(host.sync())
    assert axes[0].fault is m.FaultCode.NONE and axes[0].status == m.StatusFlags(0)
    assert ft.state is m.CardState.READY  # clearing never enables (§6.5)
    assert host.enable() == m.Ack(0x22, m.AckResult.OK, 1)


def test_watchdog_quiet_while_commands_come_then_trips() -> None:
    fw = CardFirmware(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.send(m.SetWatchdog(50))
    host.enable()
    for k in range(300):  # 1.5 s, ten times the timeout
        axes, _ = feedback(host.sync())
        assert axes[0].status == m.StatusFlags.ENABLED, k
        # Any Command feeds the watchdog, even one for an axis without a drive.
        host.command(0.0, axis=0 if k % 2 else 1)
    assert fw.stats.ignored_commands == 150
    # Last Command after Sync 299 (t = 1.495 s): trip at 1.545 s, i.e. at Sync 309.
    for _ in range(9):
        assert fault_events(host.sync()) == []
    (event,) = fault_events(host.sync())
    assert event.card_time_us == 1_545_000 and event.fault is m.FaultCode.WATCHDOG


# --- limit switches ----------------------------------------------------------------


@pytest.mark.parametrize("sign", [+1, -1])
def test_limit_switch_disables_the_drive(sign: int) -> None:
    fw = CardFirmware(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()
    accel = 2.0 * sign
    side = m.FaultCode.LIMIT_MAX if sign > 0 else m.FaultCode.LIMIT_MIN
    flag = m.StatusFlags.LIMIT_MAX if sign > 0 else m.StatusFlags.LIMIT_MIN
    k_trip = None
    for k in range(400):
        frames = host.sync()
        if fault_events(frames):
            k_trip = k
            break
        host.command(accel)
    assert k_trip is not None
    # x = a t^2 / 2 reaches 0.36 m at t = sqrt(2 * 0.36 / 2) = 0.6 s = Sync 120; the
    # 6.4 ms servo lag and the swinging pole delay it by a few cycles at most.
    assert 118 <= k_trip <= 128
    (event,) = fault_events(frames)
    assert event.axis == 0 and event.fault is side
    axes, ft = feedback(frames)
    assert axes[0].fault is side
    assert axes[0].status == flag | m.StatusFlags.FAULT  # ENABLED is gone
    assert ft.state is m.CardState.FAULT
    before, at = fw.truth_for(k_trip - 1), fw.truth_for(k_trip)
    assert before is not None and at is not None
    assert sign * before.x_m < LIMIT_SWITCH_M <= sign * at.x_m
    (ev,) = [e for e in fw.events if e.kind == side.name.lower()]
    assert "limit switch" in ev.message

    # The cart coasts on to the end stop and stays on the switch: clearing is refused.
    for _ in range(100):
        host.sync()
    assert sign * fw.truth().x_m >= LIMIT_SWITCH_M
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, m.AckResult.REJECTED, 1)]
    fw.physics.set_state(0.0, 0.0, [math.pi], [0.0])  # an operator pushes it back
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, m.AckResult.OK, 1)]
    assert host.enable() == m.Ack(0x22, m.AckResult.OK, 1)


# --- heartbeat, real time, reboot ----------------------------------------------------


def test_heartbeat_every_100_ms_of_card_time() -> None:
    host = Host(CardFirmware(make_params()))
    beats: list[tuple[int, m.CardHeartbeat]] = []
    for k in range(61):
        frames = host.sync()
        for i, f in enumerate(frames):
            if isinstance(f, m.CardHeartbeat):
                beats.append((k, f))
                assert i == 0  # before the feedback set it precedes in time
    # Sync k is at 5k ms: beats at 100, 200, 300 ms = Syncs 20, 40, 60.
    assert [k for k, _ in beats] == [20, 40, 60]
    assert [b for _, b in beats] == [m.CardHeartbeat(c, m.CardState.READY, 0, 1) for c in range(3)]


def test_real_time_mode_follows_now_s() -> None:
    fw = CardFirmware(make_params(), lockstep=False)
    host = Host(fw)
    _axes, ft = feedback(host.send(m.Sync(0), now_s=0.0123))
    assert ft.card_time_us == 12_000  # whole 1 ms sub-steps
    assert host.send(m.AxisEnable(1, 1), now_s=0.02) == [m.Ack(0x22, m.AckResult.OK, 1)]
    frames = [decode(*f)[1] for f in fw.advance_to(0.25)]
    # Heartbeat at 100 ms, watchdog (100 ms after the enable at 20 ms) at 120 ms,
    # heartbeat at 200 ms, in time order.
    assert frames == [
        m.CardHeartbeat(0, m.CardState.RUNNING, 0, 1),
        m.FaultEvent(0, m.FaultCode.WATCHDOG, 120_000),
        m.CardHeartbeat(1, m.CardState.FAULT, 1, 1),
    ]
    assert fw.advance_to(0.1) == []  # never backwards
    with pytest.raises(ValueError):
        fw.advance_to(math.nan)


def test_reboot_new_boot_counter_and_clean_state() -> None:
    fw = CardFirmware(make_params(), boot_counter=255)
    host = Host(fw)
    host.send(m.SetWatchdog(1000))
    host.enable()
    for _ in range(10):
        host.sync()
    host.send(m.EStop())
    fw.reboot()
    assert fw.boot_counter == 0  # 255 + 1 wraps
    assert fw.state is m.CardState.READY and fw.fault_mask == 0 and not fw.drive_enabled
    assert fw.watchdog_timeout_ms == 100
    (reply,) = host.send(m.Hello())
    assert isinstance(reply, m.HelloReply) and reply.boot_counter == 0
    axes, ft = feedback(host.sync())
    # The card clock restarted at the reboot; one period has passed since.
    assert ft.card_time_us == 5000 and ft.boot_counter == 0
    assert all(a.fault is m.FaultCode.NONE for a in axes)
    assert fw.time_s == pytest.approx(10 * PERIOD_S)  # 11 Syncs: the plant goes on
    assert fw.events[-1].kind == "reboot"


# --- disturbances ---------------------------------------------------------------------


@pytest.mark.parametrize("target", ["cart", "pole"])
def test_pulse_disturbance_delivers_its_impulse(target: str) -> None:
    # Drive disabled and no cart friction: the only horizontal external force is the
    # pulse, so the total horizontal momentum
    #   p = (M + m) xdot - m c cos(theta) thetadot
    # goes from 0 to F * width = 2 N * 0.05 s = 0.1 kg m/s.
    params = make_params(cart_viscous_Ns_per_m=0.0, cart_coulomb_N=0.0)
    pulse = PulseDisturbance(t_start_s=0.02, width_s=0.05, force_N=2.0, target=target)  # type: ignore[arg-type]
    fw = CardFirmware(params, initial_state=math.pi, disturbances=(pulse,))
    host = Host(fw)

    def momentum() -> float:
        t = fw.truth()
        th, thd = t.theta_rad[0], t.thetadot_radps[0]
        return (CART_MASS_KG + POLE_MASS_KG) * t.xdot_mps - POLE_MASS_KG * POLE_COM_M * math.cos(
            th
        ) * thd

    for _ in range(4):  # up to t = 15 ms: before the pulse
        host.sync()
    assert momentum() == 0.0
    for _ in range(100):
        host.sync()
    assert momentum() == pytest.approx(0.1, rel=1e-6)
