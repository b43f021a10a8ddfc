"""Tests of sim_backend.can_node.SimCanNode over python-can's virtual bus."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from sim_backend.can_node import SimCanNode
from sim_backend.firmware import CardFirmware
from tests.sim_backend.sim_fixtures import make_params

GENEROUS_TIMEOUT_S = 10.0  # only ever an upper bound, never a timing assertion


@pytest.fixture
def channel() -> str:
    return f"sim-test-{uuid.uuid4().hex}"


@pytest.fixture
def host_bus(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def card_bus(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def send(bus: can.BusABC, msg: m.Message, node_id: int = 1) -> None:
    arb_id, data = encode(msg, node_id)
    bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))


def drain(bus: can.BusABC) -> list[m.Message]:
    """Everything already queued for the host (poll() has sent it synchronously)."""
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(decode(msg.arbitration_id, bytes(msg.data))[1])
    return out


def wait_for(bus: can.BusABC, kind: type, timeout_s: float = GENEROUS_TIMEOUT_S) -> m.Message:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        raw = bus.recv(0.1)
        if raw is None:
            continue
        _node, msg = decode(raw.arbitration_id, bytes(raw.data))
        if isinstance(msg, kind):
            return msg
    raise AssertionError(f"no {kind.__name__} within {timeout_s} s")


def test_poll_answers_a_sync(host_bus: can.BusABC, card_bus: can.BusABC) -> None:
    fw = CardFirmware(make_params(), initial_state=0.1)
    node = SimCanNode(card_bus, fw)
    node.poll()  # nothing pending: a no-op
    assert drain(host_bus) == []
    send(host_bus, m.Sync(7))
    node.poll()
    frames = drain(host_bus)
    assert [type(f) for f in frames] == [m.AxisFeedback] * 4 + [m.FeedbackTime]
    assert [f.axis for f in frames[:4]] == [0, 1, 2, 3]  # type: ignore[union-attr]
    assert all(f.seq == 7 for f in frames)  # type: ignore[union-attr]
    truth = node.truth_for(7)
    assert truth is not None and truth.theta_rad == (0.1,)
    assert node.stats.syncs == 1
    node.close()


def test_swapped_arguments_are_refused(card_bus: can.BusABC) -> None:
    with pytest.raises(TypeError):
        SimCanNode(CardFirmware(make_params()), card_bus)  # type: ignore[arg-type]


def test_poll_skips_non_protocol_frames(host_bus: can.BusABC, card_bus: can.BusABC) -> None:
    node = SimCanNode(card_bus, CardFirmware(make_params()))
    arb_id, data = encode(m.Sync(1), 1)
    host_bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=True))
    host_bus.send(can.Message(arbitration_id=arb_id, is_remote_frame=True, is_extended_id=False))
    node.poll()
    assert drain(host_bus) == []
    assert node.skipped_frames == 2 and node.stats.frames_rx == 0
    node.close()


def test_lockstep_over_the_bus_matches_the_bare_firmware(
    host_bus: can.BusABC, card_bus: can.BusABC
) -> None:
    def script() -> list[m.Message]:
        msgs: list[m.Message] = [m.Hello(), m.AxisEnable(1, 1)]
        for k in range(60):
            msgs += [m.Sync(k), m.Command(k, 0, m.CommandMode.ACCELERATION, 300_000 * (k % 7))]
        return msgs

    bare = CardFirmware(make_params(noise_counts=0.5), seed=5, initial_state=0.02)
    expected = [decode(*f)[1] for msg in script() for f in bare.handle(*encode(msg, 1), 0.0)]

    node = SimCanNode(
        card_bus, CardFirmware(make_params(noise_counts=0.5), seed=5, initial_state=0.02)
    )
    got: list[m.Message] = []
    for msg in script():
        send(host_bus, msg)
        node.poll()  # as CanCard(peer=node) does before waiting
        got += drain(host_bus)
    assert got == expected
    assert node.events == bare.events
    node.close()


def test_inject_fault_and_reboot_through_the_node(
    host_bus: can.BusABC, card_bus: can.BusABC
) -> None:
    node = SimCanNode(card_bus, CardFirmware(make_params()))
    node.inject_fault(0, m.FaultCode.DRIVE)
    assert drain(host_bus) == [m.FaultEvent(0, m.FaultCode.DRIVE, 0)]
    node.reboot()
    send(host_bus, m.Hello())
    node.poll()
    assert drain(host_bus) == [m.HelloReply(1, 1, 1, 1, 0, 4, 2)]
    assert [e.kind for e in node.events] == ["drive", "reboot"]
    node.close()


def test_real_time_thread_answers_hello_and_stops(
    host_bus: can.BusABC, card_bus: can.BusABC
) -> None:
    node = SimCanNode(card_bus, CardFirmware(make_params(), lockstep=False))
    node.start()
    try:
        assert node.running
        with pytest.raises(RuntimeError):
            node.start()
        with pytest.raises(RuntimeError):
            node.poll()  # two readers on one bus
        send(host_bus, m.Hello())
        assert wait_for(host_bus, m.HelloReply) == m.HelloReply(1, 1, 1, 1, 0, 4, 1)
        send(host_bus, m.Sync(321))
        ft = wait_for(host_bus, m.FeedbackTime)
        assert isinstance(ft, m.FeedbackTime) and ft.seq == 321
        assert node.truth_for(321) is not None
        # The card's own clock runs: a 10 Hz CardHeartbeat shows up unprompted.
        hb = wait_for(host_bus, m.CardHeartbeat)
        assert isinstance(hb, m.CardHeartbeat) and hb.boot_counter == 1
    finally:
        node.stop()
    assert not node.running and node.error is None
    node.stop()  # idempotent
    # Stopped: poll() works again (e.g. to finish a run cooperatively).
    send(host_bus, m.Hello())
    node.poll()
    assert m.HelloReply(1, 1, 1, 1, 0, 4, 1) in drain(host_bus)
    node.close()


def test_thread_survives_malformed_frames(host_bus: can.BusABC, card_bus: can.BusABC) -> None:
    with SimCanNode(card_bus, CardFirmware(make_params(), lockstep=False)) as node:
        node.start()
        host_bus.send(can.Message(arbitration_id=0x021, data=b"\x00", is_extended_id=False))
        send(host_bus, m.Hello())
        wait_for(host_bus, m.HelloReply)
        assert node.running and node.stats.malformed == 1
    assert not node.running


def test_close_is_idempotent_and_shuts_an_owned_bus(channel: str, host_bus: can.BusABC) -> None:
    node = SimCanNode.open(CardFirmware(make_params()), interface="virtual", channel=channel)
    node.start()
    node.close()
    assert not node.running
    node.close()
    node.poll()  # a no-op once closed
    with pytest.raises(RuntimeError):
        node.start()
    with pytest.raises(can.CanOperationError):
        node.bus.send(can.Message(arbitration_id=0x100, is_extended_id=False))


def test_close_leaves_a_borrowed_bus_open(host_bus: can.BusABC, card_bus: can.BusABC) -> None:
    with SimCanNode(card_bus, CardFirmware(make_params(), initial_state=math.pi)):
        pass
    card_bus.send(can.Message(arbitration_id=0x100, is_extended_id=False))  # still open
    assert host_bus.recv(GENEROUS_TIMEOUT_S) is not None


@pytest.mark.parametrize("skip", [True, False])
def test_real_time_node_skips_a_process_pause(card_bus: can.BusABC, skip: bool) -> None:
    """A pause of the whole process (seen as a jump of the clock between two wake-ups)
    is skipped by the card's clock only when the node is built with skip_stalls_s."""
    jump = {"s": 0.0}

    def clock() -> float:
        return time.monotonic() + jump["s"]

    fw = CardFirmware(make_params(), lockstep=False)
    node = SimCanNode(card_bus, fw, clock=clock, skip_stalls_s=0.02 if skip else None)
    t_start = time.monotonic()
    node.start()
    try:
        time.sleep(0.05)
        jump["s"] = 1.0  # the process "slept" a second between two wake-ups
        deadline = time.monotonic() + GENEROUS_TIMEOUT_S
        while fw.time_s < 0.1 + (0.0 if skip else 1.0) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        node.stop()
    elapsed = time.monotonic() - t_start
    if skip:
        assert node.stalls_skipped >= 1 and node.stall_time_skipped_s >= 0.99
        assert fw.time_s <= elapsed + 1e-3  # the jump never reached the card's clock
        assert any(e.kind == "clock_stall" for e in fw.events)
    else:
        assert node.stalls_skipped == 0
        assert fw.time_s >= 1.0  # strict wall time: the card lived through the second
    node.close()
