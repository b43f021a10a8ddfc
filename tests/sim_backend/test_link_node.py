"""Tests of sim_backend.link_node.SimLinkNode: the card on the host's in-process link.

The lockstep and real-time runs of ``hil run --backend vcan`` (tests/hil/run) drive it
polled; here the same node against SimCanNode frame for frame, its real-time thread, its
error frames, and its behaviour once the link is gone.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import can

from drivers.local_bus import local_bus_pair
from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from sim_backend.c_sim import CSim
from sim_backend.can_node import SimCanNode
from sim_backend.faults import ERROR_FRAME
from sim_backend.firmware import CardFirmware
from sim_backend.link_node import SimLinkNode
from tests.sim_backend.sim_fixtures import make_params

GENEROUS_TIMEOUT_S = 10.0  # only ever an upper bound, never a timing assertion


def _script() -> list[tuple[int, bytes]]:
    frames = [encode(m.Hello(*m.PROTOCOL_VERSION), 1), encode(m.AxisEnable(0x1, 1), 1)]
    for k in range(30):
        frames.append(encode(m.Sync(k), 1))
        frames.append(encode(m.Command(k, 0, m.CommandMode.ACCELERATION, 250_000 - k), 1))
    return frames


def test_polled_it_answers_as_the_can_node_does_frame_for_frame() -> None:
    channel = f"link-test-{uuid.uuid4().hex}"
    host_bus = can.Bus(interface="virtual", channel=channel)
    can_node = SimCanNode(
        can.Bus(interface="virtual", channel=channel),
        CardFirmware(make_params(), initial_state=0.1, seed=3),
        owns_bus=True,
    )
    card_end, host_end = local_bus_pair()
    link_node = SimLinkNode(
        card_end, CardFirmware(make_params(), initial_state=0.1, seed=3), owns_link=True
    )
    try:
        for arb_id, data in _script():
            host_bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
            can_node.poll()
            host_end.send(arb_id, data)
            link_node.poll()
        over_can = []
        while (msg := host_bus.recv(0.0)) is not None:
            over_can.append((msg.arbitration_id, bytes(msg.data)))
        over_link = [host_end.recv(0.0) for _ in range(host_end.pending)]
        assert len(over_can) > 30 * 5 and over_link == over_can
        assert link_node.truth_for(29) == can_node.truth_for(29)
    finally:
        can_node.close()
        link_node.close()
        host_bus.shutdown()


def test_its_real_time_thread_answers_and_stops() -> None:
    card_end, host_end = local_bus_pair()
    node = SimLinkNode(card_end, CardFirmware(make_params(), lockstep=False), owns_link=True)
    node.start()
    try:
        host_end.send(*encode(m.Sync(5), 1))
        got = []
        deadline = time.monotonic() + GENEROUS_TIMEOUT_S
        while len(got) < 5 and time.monotonic() < deadline:
            frame = host_end.recv(0.1)
            if frame is not None:
                got.append(decode(*frame)[1])
        assert [type(f) for f in got] == [m.AxisFeedback] * 4 + [m.FeedbackTime]
        assert node.running and node.error is None
    finally:
        node.close()
    assert not node.running and card_end.is_shutdown


def test_error_frames_are_skipped_and_a_gone_link_counts_tx_errors() -> None:
    card_end, host_end = local_bus_pair()
    node = SimLinkNode(card_end, CardFirmware(make_params()))
    host_end.send(*ERROR_FRAME)
    host_end.send(*encode(m.Sync(1), 1))
    node.poll()
    assert node.skipped_frames == 1 and node.stats.syncs == 1 and host_end.pending == 5
    card_end.shutdown()
    node.inject_fault(0, m.FaultCode.DRIVE)  # its FaultEvent has nowhere to go
    assert node.tx_errors == 1
    node.close()
    node.poll()  # a no-op once closed


class _RecvOnly:
    """A link with recv, send_many and shutdown alone (no ``inbox``): poll()'s general way."""

    def __init__(self, end: object) -> None:
        self._end = end

    def recv(self, timeout_s: float | None = 0.0) -> tuple[int, bytes] | None:
        return self._end.recv(timeout_s)  # type: ignore[attr-defined, no-any-return]

    def send_many(self, frames: object) -> None:
        self._end.send_many(frames)  # type: ignore[attr-defined]

    def shutdown(self) -> None:
        self._end.shutdown()  # type: ignore[attr-defined]


def test_taking_the_frames_from_the_inbox_answers_as_recv_does() -> None:
    # a lockstep card without a fault plan takes its frames straight from a LocalBus's
    # inbox; through recv() alone (any other link) the answers are the same
    answers = []
    for wrap in (False, True):
        card_end, host_end = local_bus_pair()
        link = _RecvOnly(card_end) if wrap else card_end
        node = SimLinkNode(link, CardFirmware(make_params(), initial_state=0.1, seed=3))
        assert (node._plain_inbox is None) is wrap
        for i, (arb_id, data) in enumerate(_script()):
            host_end.send(arb_id, data)
            if i % 7 == 3:
                host_end.send(*ERROR_FRAME)
            node.poll()
        answers.append([host_end.recv(0.0) for _ in range(host_end.pending)])
        assert node.skipped_frames == len(_script()) // 7 + (len(_script()) % 7 > 3)
        node.close()
    assert len(answers[0]) > 30 * 5 and answers[0] == answers[1]


def test_a_card_that_queues_commands_is_polled_once_a_cycle_with_the_same_answers(
    c_sim_library: Path,
) -> None:
    # The compiled card queues a lockstep Command until its next frame: its node says so
    # (deferred_ids), and a host that polls it only for the other frames gets the same
    # answers and counters as one that polls it after every frame. The Python card
    # answers a Command at once: nothing deferred.
    command_id = m.MessageId.COMMAND << 4 | 1
    python_node = SimLinkNode(local_bus_pair()[0], CardFirmware(make_params()))
    assert python_node.deferred_ids == frozenset()
    answers = []
    stats = []
    for defer in (False, True):
        card_end, host_end = local_bus_pair()
        fw = CSim(make_params(), initial_state=0.1, seed=3, library=c_sim_library)
        node = SimLinkNode(card_end, fw)
        assert node.deferred_ids == {command_id}
        for arb_id, data in _script():
            host_end.send(arb_id, data)
            if not (defer and arb_id in node.deferred_ids):
                node.poll()
        if defer:  # the last Command still waits in the link's queue: the counters take it
            assert card_end.pending == 1
        stats.append(node.stats)
        assert card_end.pending == 0
        answers.append([host_end.recv(0.0) for _ in range(host_end.pending)])
        node.close()
    assert stats[0] == stats[1] and stats[1].commands == 30
    assert len(answers[0]) > 30 * 5 and answers[0] == answers[1]
