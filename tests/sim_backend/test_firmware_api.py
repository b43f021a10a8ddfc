"""Both cards are a sim_backend.firmware_api.Firmware (and so a faults.FaultTarget), and the
nodes take either one, and nothing else."""

from __future__ import annotations

import os
import socket
import types
from pathlib import Path

import can
import pytest

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.serial_framing import Deframer, encode_message
from sim_backend.c_firmware import CFirmware
from sim_backend.can_node import SimCanNode
from sim_backend.faults import FaultTarget
from sim_backend.firmware import CardFirmware
from sim_backend.firmware_api import Firmware, _member_names, has_firmware_members
from sim_backend.physics import CartPendulum
from sim_backend.stream_node import StreamNode
from tests.sim_backend.sim_fixtures import make_params


def _firmware(name: str, library: Path) -> Firmware:
    if name == "python":
        return CardFirmware(make_params())
    return CFirmware(make_params(), library=library)


@pytest.mark.parametrize("name", ["python", "c"])
def test_both_cards_satisfy_the_interfaces(name: str, c_library: Path) -> None:
    fw = _firmware(name, c_library)
    assert isinstance(fw, Firmware) and has_firmware_members(fw)
    assert FaultTarget in Firmware.__mro__  # so the fault injector takes either card


@pytest.mark.parametrize("not_a_card", [object(), "firmware", 42])
def test_the_interface_refuses_other_objects(not_a_card: object) -> None:
    assert not isinstance(not_a_card, Firmware)
    assert not has_firmware_members(not_a_card)


def test_the_nodes_check_reads_no_property_and_misses_no_member() -> None:
    read: list[str] = []

    class Watched(CardFirmware):
        @property
        def physics(self) -> CartPendulum:
            read.append("physics")
            return super().physics

    fw = Watched(make_params())
    read.clear()
    assert has_firmware_members(fw) and not read
    assert isinstance(fw, Firmware) and read == ["physics"]  # what the protocol's check does

    names = _member_names()  # the card's own and the fault injector's
    assert {"params", "handle", "physics", "stats", "time_s", "note_event", "reboot"} <= set(names)
    assert has_firmware_members(types.SimpleNamespace(**dict.fromkeys(names, 0)))
    for missing in names:
        partial = types.SimpleNamespace(**{n: 0 for n in names if n != missing})
        assert not has_firmware_members(partial), missing


@pytest.mark.parametrize("name", ["python", "c"])
def test_a_can_node_carries_either_card(name: str, c_library: Path) -> None:
    fw = _firmware(name, c_library)
    channel = f"fw-api-{name}-{os.getpid()}"
    host = can.Bus(interface="virtual", channel=channel)
    try:
        with SimCanNode(can.Bus(interface="virtual", channel=channel), fw, owns_bus=True) as node:
            assert node.firmware is fw
            arb, data = encode(m.Hello(1, 0), 1)
            host.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            node.poll()
            reply = host.recv(timeout=1.0)
            assert reply is not None
            assert decode(reply.arbitration_id, bytes(reply.data))[1] == m.HelloReply(
                1, 1, 1, 1, 0, 4, 1
            )
    finally:
        host.shutdown()


@pytest.mark.parametrize("name", ["python", "c"])
def test_a_stream_node_carries_either_card(name: str, c_library: Path) -> None:
    host, card_end = socket.socketpair()
    try:
        with StreamNode(card_end.fileno(), _firmware(name, c_library)) as node:
            host.sendall(encode_message(m.Hello(1, 0), 1))
            host.settimeout(1.0)
            node.poll(timeout_s=1.0)
            got = Deframer("host").feed(host.recv(256))
            assert [decode(a, d)[1] for a, d in got] == [m.HelloReply(1, 1, 1, 1, 0, 4, 1)]
    finally:
        host.close()
        card_end.close()


def test_a_node_refuses_what_is_not_a_card() -> None:
    bus = can.Bus(interface="virtual", channel=f"fw-api-bad-{os.getpid()}")
    try:
        with pytest.raises(TypeError, match="got VirtualBus as firmware"):
            SimCanNode(bus, bus)  # type: ignore[arg-type]  # swapped arguments
    finally:
        bus.shutdown()
