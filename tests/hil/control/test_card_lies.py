"""The loop against a card that lies (issue 19): a drive enabled that the host never
enabled, an enable Acked for no axis, a clock that steps back or jumps. And a drive that
should be off gets no Command, so that nothing the host sends keeps it going.

The card is :class:`tests.drivers.hostile_card.HostileCard`, a test double that speaks
the protocol on a python-can virtual bus, polled in the loop's thread (lockstep).
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import can
import pytest

from drivers.can_card import CanCard
from firmware_protocol import messages as m
from hil.control.design import build_controller
from hil.control.loop import ControlLoop
from hil.control.start import StartSequence
from hil.errors import (
    CardFault,
    DisableFailed,
    ExitCode,
    NotCaught,
    ProtocolError,
    exit_code_for,
)
from hil.rig.backends import axis_configs
from hil.rig.config import load_rig
from tests.drivers.hostile_card import HostileCard

RIG = load_rig("single")
HANGING_COUNTS = round(math.pi * RIG.encoders[1].counts_per_unit)


class MemoryRecorder:
    """The loop's Recorder, kept in memory."""

    def __init__(self) -> None:
        self.topics: dict[str, list[dict[str, Any]]] = {}

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        self.topics.setdefault(topic, []).append(payload)

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.topics.get("/events", [])]


@dataclass
class Bench:
    card: CanCard
    fake: HostileCard
    rec: MemoryRecorder

    def loop(self, start: str = "now") -> ControlLoop:
        return ControlLoop(
            self.card,
            build_controller("lqr", RIG),
            RIG,
            recorder=self.rec,
            lockstep=True,
            start=StartSequence(start, RIG.period_s, RIG.n_outputs),
        )


@pytest.fixture
def bench() -> Iterator[Bench]:
    channel = f"card-lies-{uuid.uuid4().hex}"
    fake = HostileCard(can.Bus(interface="virtual", channel=channel))
    fake.time_step_us = round(RIG.period_s * 1e6)
    card = CanCard(
        can.Bus(interface="virtual", channel=channel),
        axis_configs(RIG),
        node_id=RIG.node_id,
        peer=fake,
        ack_timeout_s=0.05,
    )
    try:
        yield Bench(card, fake, MemoryRecorder())
    finally:
        card.close()
        fake.close()


def test_a_drive_that_should_be_off_gets_no_command(bench: Bench) -> None:
    """While ``--start catch`` waits (drive off), the host Syncs for feedback and sends its
    heartbeat, but no Command: nothing it sends keeps a card's drive going."""
    bench.fake.counts[1] = HANGING_COUNTS  # the pendulum hangs: the catch keeps waiting
    loop = bench.loop("catch")
    with pytest.raises(NotCaught):  # never raised: said at the end (exit 9)
        loop.run(0.5)
    summary = loop.summary
    assert summary.cycles == 100 and summary.drive_at_end == "not_enabled"
    assert len(bench.fake.received_of(m.Sync)) == 100
    assert len(bench.fake.received_of(m.HostHeartbeat)) == 5
    assert bench.fake.received_of(m.Command) == []  # 100 of them before issue 19
    assert len(bench.rec.topics["/feedback"]) == 100


def test_a_card_that_says_its_drive_is_on_while_the_host_waits_trips(bench: Bench) -> None:
    """The issue's reproduction: the host waits to catch (drive off), the card reports its
    drive enabled. The first cycle trips (card fault, exit 6), and the end disables the
    drive all the same."""
    bench.fake.counts[1] = HANGING_COUNTS
    bench.fake.lie_enabled = True
    loop = bench.loop("catch")
    with pytest.raises(CardFault, match="drive_unexpected") as info:
        loop.run(4.0)
    assert exit_code_for(info.value) is ExitCode.CARD_FAULT
    assert loop.summary.cycles == 0 and loop.summary.stop_kind == "CardFault"
    assert "axis 0 enabled, but the host has not enabled it" in loop.summary.stop_message
    assert bench.fake.received_of(m.Command) == []
    # never enabled by the host, disabled by it at the end (and the Ack awaited)
    assert m.AxisEnable(0x1, 1) not in bench.fake.received_of(m.AxisEnable)
    assert bench.fake.received_of(m.AxisEnable)[-1] == m.AxisEnable(0xF, 0)
    assert loop.summary.drive_at_end == "disabled"
    assert bench.rec.kinds()[-2:] == ["CardFault", "disabled"]


def test_a_card_that_says_its_drive_is_on_after_the_disable_trips_in_a_session() -> None:
    """``hil zero``'s session (never enables) trips on a card reporting its drive on, and
    disables it at the end."""
    from hil.run.procedure import CardSession

    channel = f"card-lies-{uuid.uuid4().hex}"
    fake = HostileCard(can.Bus(interface="virtual", channel=channel), lie_enabled=True)
    fake.counts[1] = HANGING_COUNTS
    from tests.drivers.hostile_card import PollThread

    with PollThread(fake):
        with pytest.raises(CardFault, match="drive_unexpected"):
            with CardSession(f"virtual:{channel}", RIG, "zero") as session:
                for _ in range(20):
                    fb = session.cycle()
                    if fb is not None:
                        session.safety.check_feedback(fb, session.periods_since_last(fb))
        assert [e["kind"] for e in session.events][-2:] == ["stopped", "disabled"]
        assert fake.received_of(m.AxisEnable)[-1] == m.AxisEnable(0xF, 0)
        assert fake.received_of(m.Command) == []
    fake.close()


def test_an_enable_acked_for_no_axis_is_not_an_enabled_drive(bench: Bench) -> None:
    """An enable Acked OK with mask 0 is a protocol error (exit 5), not a success; a card
    that Acks its disable so as well is EStopped (the EStop's Ack names every axis)."""
    bench.fake.ack_results[int(m.MessageId.AXIS_ENABLE)] = (m.AckResult.OK, 0x0)
    loop = bench.loop("now")
    with pytest.raises(DisableFailed) as info:
        loop.run(1.0)
    assert info.value.estop_acked
    assert isinstance(info.value.__cause__, ProtocolError)
    assert "acknowledged enable(axis_mask=0x1) for axes 0x0, not 0x1" in str(info.value.__cause__)
    assert loop.summary.cycles == 0 and loop.summary.stop_kind == "ProtocolError"
    assert bench.rec.kinds()[-3:] == ["ProtocolError", "disable_failed", "estop"]
    assert bench.fake.received_of(m.Command) == []
    assert bench.fake.received_of(m.EStop)


@pytest.mark.parametrize(
    ("step_us", "what"),
    [(-1, "stepped back"), (-5_000, "stepped back"), (1_000_000, "jumped"), (15_000, "jumped")],
)
def test_a_card_clock_that_steps_back_or_jumps_is_a_protocol_fault(
    bench: Bench, step_us: int, what: str
) -> None:
    """A step back of 1 µs unwraps to +4295 s: it must stop the run (exit 5), never scale
    the glitch limit and the velocity estimate. So must a clock that jumps further than
    the host's clock moved (lockstep: one period a Sync), plus a period."""
    bench.fake.clock_lie_at_seq = 50
    bench.fake.clock_step_us = step_us
    loop = bench.loop("now")
    with pytest.raises(ProtocolError, match=f"card_clock: the card's clock {what}") as info:
        loop.run(1.0)
    assert exit_code_for(info.value) is ExitCode.PROTOCOL
    assert loop.summary.cycles == 50  # cycles 0..49 ran; the 51st sample is refused
    assert loop.summary.drive_at_end == "disabled"
    assert bench.rec.kinds()[-2:] == ["ProtocolError", "disabled"]
    # the sample is in the log (for the post-mortem), the controller did not run on it
    assert bench.rec.topics["/feedback"][-1]["k"] == 50
    assert bench.rec.topics["/controller"][-1]["k"] == 49
    # and before the lie, two periods on a missed set are still two periods
    assert len(bench.fake.received_of(m.Command)) == 50


def test_an_honest_clock_that_shows_a_missed_set_passes(bench: Bench) -> None:
    """The bound leaves the honest cases alone: a missed feedback set is two periods on
    the card's clock in two Syncs."""
    bench.fake.skip_axes = set()
    loop = bench.loop("now")
    sent = 0

    original = bench.fake.send_feedback

    def drop_one(seq: int) -> None:
        nonlocal sent
        sent += 1
        if seq == 30:  # the set is lost, the clock moved on
            bench.fake.card_time_us += bench.fake.time_step_us
            return
        original(seq)

    bench.fake.send_feedback = drop_one  # type: ignore[method-assign]
    summary = loop.run(0.5)
    assert summary.cycles == 100 and summary.missed_feedback == 1
