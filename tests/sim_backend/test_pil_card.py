"""The STM32F4 image of the C card firmware on QEMU's netduinoplus2, over its USART1.

The conformance cases of tests/sim_backend/test_conformance.py that a serial link can
carry, run against the image (the same expected frames as for the Python and host-C
cards): the handshake, enable/disable, the command watchdog, the e-stop latch, a limit
switch, malformed frames, clear-fault; and faults in the port's own code (a USART1
overrun, a HardFault) that must end with the drive disabled and a FaultEvent. Real
time: timeouts are generous, nothing asserts a duration. Skips where QEMU or
arm-none-eabi-gcc is missing (CI installs both, .ci/run).
"""

from __future__ import annotations

import os
import select
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.serial_framing import Deframer, encode_frame
from sim_backend.pil_card import PilCard, build_image
from sim_backend.pil_plant import Inject
from tests.sim_backend.sim_fixtures import make_params

pytestmark = pytest.mark.skipif(
    shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None,
    reason="needs qemu-system-arm and arm-none-eabi-gcc (apt-get install qemu-system-arm "
    "gcc-arm-none-eabi; .ci/run does)",
)

NODE = 1
ACC, VEL = m.CommandMode.ACCELERATION, m.CommandMode.VELOCITY
REJECTED = m.AckResult.REJECTED


class SerialHost:
    """The host's end of the card's USART1 (the pty), frames in and messages out."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self._deframer = Deframer("test-host")
        self._pending: deque[Any] = deque()
        self.seq = 0
        os.write(self.fd, b"\0")

    def close(self) -> None:
        os.close(self.fd)

    def write(self, raw: bytes) -> None:
        os.write(self.fd, raw)

    def send(self, msg: Any) -> None:
        self.write(encode_frame(*encode(msg, NODE)))

    def recv_until(
        self, want: Callable[[Any], bool], timeout_s: float = 5.0
    ) -> tuple[Any, list[Any]]:
        """Messages until one for which ``want`` is true: (that one, all before it). The
        messages after it stay for the next call; at least one read is tried."""
        seen: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while True:
            while self._pending:
                msg = self._pending.popleft()
                if want(msg):
                    return msg, seen
                seen.append(msg)
            wait = deadline - time.monotonic()
            r, _, _ = select.select([self.fd], [], [], max(0.0, min(wait, 0.05)))
            if r:
                for arb_id, data in self._deframer.feed(os.read(self.fd, 4096)):
                    self._pending.append(decode(arb_id, data)[1])
            elif wait <= 0.0:
                raise AssertionError(f"no such message within {timeout_s} s; got {seen[-10:]}")

    def request(self, msg: Any, kind: type) -> Any:
        """Send ``msg``, return its answer of type ``kind`` (an Ack: the one for ``msg``'s
        function, not a late one of an earlier request)."""
        function = encode(msg, NODE)[0] >> 4
        self.send(msg)
        return self.recv_until(
            lambda x: isinstance(x, kind) and (kind is not m.Ack or x.function == function)
        )[0]

    def enable(self) -> Any:
        return self.request(m.AxisEnable(0x01, True), m.Ack)

    def command(self, setpoint: float, mode: m.CommandMode = ACC) -> None:
        """A Command of axis 0, setpoint in SI (m/s^2 or m/s)."""
        self.seq = (self.seq + 1) & 0xFFFF
        self.send(m.Command(self.seq, 0, mode, round(setpoint / m.SETPOINT_SCALE)))

    def sync(self) -> tuple[list[Any], Any]:
        """One Sync: its four AxisFeedback and its FeedbackTime."""
        self.seq = (self.seq + 1) & 0xFFFF
        seq = self.seq
        self.send(m.Sync(seq))
        ft, before = self.recv_until(lambda x: isinstance(x, m.FeedbackTime) and x.seq == seq)
        axes = [x for x in before if isinstance(x, m.AxisFeedback) and x.seq == seq]
        return axes, ft


@pytest.fixture(scope="module")
def image() -> None:
    build_image(NODE)  # once, before any test's clock runs


@pytest.fixture
def card(image: None) -> Iterator[PilCard]:
    with PilCard(make_params(), node_id=NODE, initial_angle_rad=0.0) as pil:
        pil.start()
        assert pil.wait_started(20.0), "the image did not boot"
        yield pil
    assert pil.pid is None or not pil.running


@pytest.fixture
def host(card: PilCard) -> Iterator[SerialHost]:
    h = SerialHost(card.pty_path)
    yield h
    h.close()


def eventually(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """The plant hears of the card's acts in its own thread: wait (bounded) for it."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


# --- handshake, enable/disable (PROTOCOL.md §6.1, §6.3) ---------------------------


def test_hello_reply_is_the_host_builds_one(host: SerialHost) -> None:
    assert host.request(m.Hello(1, 0), m.HelloReply) == m.HelloReply(
        1, 1, 1, 1, 0, 4, 1
    )  # protocol 1.1, firmware 1.1.0 (the host builds)


def test_sync_answers_four_axes_then_time(host: SerialHost, card: PilCard) -> None:
    axes, ft = host.sync()
    assert [a.axis for a in axes] == [0, 1, 2, 3]
    assert ft.state is m.CardState.READY and ft.boot_counter == 1
    # the plant latched its ground truth at that Sync, on the card's clock
    assert card.plant.truth_for(ft.seq) is not None


def test_the_card_reports_the_counts_the_plant_latched(host: SerialHost, card: PilCard) -> None:
    # the cart moving (velocity mode) and the pendulum falling: full and delta answers
    host.enable()
    for k in range(40):
        host.command(0.3 if k < 20 else -0.3, VEL)
        axes, ft = host.sync()
        counts = card.plant.counts_for(ft.seq)
        assert counts is not None and tuple(a.count for a in axes) == counts, k
    assert card.plant.counts_for(ft.seq) != card.plant.counts_for(1)


def test_enable_disable(host: SerialHost, card: PilCard) -> None:
    assert host.enable() == m.Ack(m.MessageId.AXIS_ENABLE, m.AckResult.OK, 0x01)
    host.command(0.0)
    axes, ft = host.sync()
    assert ft.state is m.CardState.RUNNING and axes[0].status & m.StatusFlags.ENABLED
    assert eventually(lambda: card.plant.drive_enabled)
    ack = host.request(m.AxisEnable(0x01, False), m.Ack)
    assert ack.result is m.AckResult.OK
    _, ft = host.sync()
    assert ft.state is m.CardState.READY
    assert eventually(lambda: not card.plant.drive_enabled)
    assert eventually(lambda: [e.kind for e in card.plant.events][-2:] == ["enable", "disable"])


def test_enable_of_axes_without_a_drive_is_rejected(host: SerialHost, card: PilCard) -> None:
    # as test_conformance's: all or nothing, the detail names the axes without a drive
    assert host.request(m.AxisEnable(0b0110, True), m.Ack) == m.Ack(0x22, REJECTED, 0b0110)
    assert host.request(m.AxisEnable(0b0011, True), m.Ack) == m.Ack(0x22, REJECTED, 0b0010)
    assert not card.plant.drive_enabled


# --- the command watchdog (§6.2) ----------------------------------------------------


def test_watchdog_disables_the_drive_and_the_plant_sees_it(host: SerialHost, card: PilCard) -> None:
    host.enable()
    host.command(0.0)
    # no more Commands: 100 ms of the card's clock later the watchdog trips
    ev, _ = host.recv_until(lambda x: isinstance(x, m.FaultEvent), timeout_s=5.0)
    assert (ev.axis, ev.fault) == (0, m.FaultCode.WATCHDOG)
    assert eventually(lambda: not card.plant.drive_enabled)
    assert eventually(lambda: "watchdog" in [e.kind for e in card.plant.events])


# --- e-stop and clear-fault (§6.5, §6.6) ----------------------------------------


def test_estop_latches_until_cleared(host: SerialHost, card: PilCard) -> None:
    host.enable()
    host.command(0.0)
    host.send(m.EStop(7))
    ev, _ = host.recv_until(lambda x: isinstance(x, m.FaultEvent))
    assert ev.fault is m.FaultCode.ESTOP
    assert host.request(m.AxisEnable(0x01, True), m.Ack).result is m.AckResult.FAULT_ACTIVE
    _, ft = host.sync()
    assert ft.state is m.CardState.FAULT
    assert eventually(lambda: not card.plant.drive_enabled)
    assert host.request(m.ClearFault(0x0F), m.Ack).result is m.AckResult.OK
    _, ft = host.sync()
    assert ft.state is m.CardState.READY
    assert host.enable().result is m.AckResult.OK  # a new enable, after the clear


# --- limit switch (§6.4) -----------------------------------------------------------


def test_limit_switch_latches_and_disables(host: SerialHost, card: PilCard) -> None:
    host.enable()
    deadline = time.monotonic() + 30.0
    fault = None
    while fault is None and time.monotonic() < deadline:
        host.command(0.5, VEL)  # towards the max switch, 0.5 m/s; feeds the watchdog
        try:
            fault, _ = host.recv_until(lambda x: isinstance(x, m.FaultEvent), 0.02)
        except AssertionError:
            pass
    assert fault is not None, f"no fault; the cart at x={card.plant.truth().x_m:+.3f} m"
    assert fault.fault is m.FaultCode.LIMIT_MAX, fault
    assert eventually(lambda: not card.plant.drive_enabled)
    assert card.plant.truth().x_m > 0.0
    assert eventually(lambda: "limit_max" in [e.kind for e in card.plant.events])


# --- malformed frames (§1, §9.5) ---------------------------------------------------


def test_malformed_frames_are_dropped_and_the_card_still_answers(host: SerialHost) -> None:
    good = encode_frame(*encode(m.Hello(1, 0), NODE))
    bad_crc = bytearray(good)
    bad_crc[3] ^= 0x40
    host.write(bytes(bad_crc))
    host.write(b"\x01\x02\x03\x04\x05\x06\x07\x08\x09\x0a\x0b\x0c\x0d\x0e\x0f\x10\x11\x00")
    host.write(encode_frame(0x201, b"\x01"))  # Hello with a bad length
    host.write(encode_frame(0x200, b"\x01\x00"))  # node 0
    reply = host.request(m.Hello(1, 0), m.HelloReply)
    assert reply == m.HelloReply(
        1, 1, 1, 1, 0, 4, 1
    )  # protocol 1.1, firmware 1.1.0 (the host builds)


# --- faults in the port's own code -----------------------------------------------


def test_uart_overrun_latches_bus_fault_and_disables(host: SerialHost, card: PilCard) -> None:
    host.enable()
    host.command(0.0)
    card.plant.inject(Inject.UART_OVERRUN)
    ev, _ = host.recv_until(lambda x: isinstance(x, m.FaultEvent))
    assert ev.fault is m.FaultCode.BUS
    assert eventually(lambda: not card.plant.drive_enabled)


def test_hardfault_disables_the_drive_and_sends_a_fault_event(
    host: SerialHost, card: PilCard
) -> None:
    host.enable()
    host.command(0.0)
    card.plant.inject(Inject.HARDFAULT)
    ev, _ = host.recv_until(lambda x: isinstance(x, m.FaultEvent))
    assert (ev.axis, ev.fault) == (0, m.FaultCode.DRIVE)
    assert eventually(lambda: card.plant.fatal_reason is not None)
    assert card.plant.fatal_reason == "HardFault"
    assert not card.plant.drive_enabled
    # the card halted: it answers nothing any more
    host.send(m.Hello(1, 0))
    with pytest.raises(AssertionError):
        host.recv_until(lambda x: isinstance(x, m.HelloReply), timeout_s=0.5)
