"""The end of a :class:`hil.run.procedure.CardSession` (``hil zero``, ``home``, ``jog``)
when the disable's Ack is late or lost: the loop's policy (docs/fault-policy.md, "The end
of a run"), in lockstep on the simulated card.

What a loaded machine does to a Python card over a pty (docs/safety.md, "When the
disable's Ack is late or lost"): the card hears the Disable but answers it late. Here the
card's replies are delayed on its own clock (``latency``), so the late Ack is
deterministic; a ``mute`` card hears everything and answers nothing.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hil.errors import CardTimeout, DisableFailed
from hil.rig.config import load_rig, with_assignments
from hil.run.procedure import CardSession
from hil.runlog.mcap_read import read_run

RIG = load_rig("single")


def _session_until_it_stops(
    tmp_path: Path, fault: str, *, watchdog_ms: int = 50
) -> tuple[CardSession, BaseException, list[dict[str, object]]]:
    """A jog-like session (drive on, velocity 0) on a card with ``fault``, run until it
    stops; returns it, what it raised, and the card's own events (its log)."""
    rig = with_assignments(RIG, [("safety.watchdog_ms", watchdog_ms)])
    log = tmp_path / "session.mcap"
    session = CardSession(
        "vcan", rig, "jog", lockstep=True, sim_options={"faults": [fault]}, log_path=log
    )
    with pytest.raises((CardTimeout, DisableFailed)) as raised:
        with session:
            session.enable()
            for _ in range(2000):
                session.cycle(0.0)
    return session, raised.value, read_run(log).topic("/sim/events")


def test_a_disable_acked_late_ends_the_session_disabled(tmp_path: Path) -> None:
    # From t = 1 s every reply is 10 ms (two periods) late: the feedback misses its wait
    # until the timeout stops the session, and the disable's Ack misses its own. The card
    # did disable the drive: its Ack, when it comes, proves it, as in the loop. (Before,
    # the session ignored that Ack: exit 8, "drive not confirmed disabled".)
    session, err, sim = _session_until_it_stops(tmp_path, "latency:ms=10,t=1")
    assert isinstance(err, CardTimeout), err  # the stop's own error: exit 4, not 8
    kinds = [e["kind"] for e in session.events]
    assert kinds[-3:] == ["stopped", "disable_failed", "disabled"]
    assert session.events[-1]["message"] == "drive disabled (its Ack came late, after the EStop)"
    drive = [e for e in sim if e["kind"] in ("disable", "watchdog")]
    assert drive and drive[-1]["kind"] == "disable" and "by the host" in drive[-1]["message"]


@pytest.mark.parametrize("watchdog_ms", [50, 100])
def test_a_card_that_answers_nothing_is_estopped_until_its_watchdog_must_have_fired(
    tmp_path: Path, watchdog_ms: int
) -> None:
    # A card that hears and never answers: the EStops go on, one Ack wait apart, until
    # the card's watchdog must have fired (the loop's ceil(watchdog / wait) + 2, at least
    # 3), the card's clock moving on a Sync between two (lockstep), then exit 8 "not
    # confirmed". (Before: one EStop, 100 ms, whatever the watchdog.)
    session, err, sim = _session_until_it_stops(tmp_path, "mute:t=1", watchdog_ms=watchdog_ms)
    assert isinstance(err, DisableFailed) and not err.estop_acked
    assert isinstance(err.__cause__, CardTimeout)
    wait_s = max(RIG.period_s, 0.05)
    tries = max(3, math.ceil(watchdog_ms / 1000 / wait_s - 1e-9) + 2)
    assert f"{tries} EStops went unacknowledged" in str(err)
    assert "no valid feedback for" in str(err)  # what stopped it, in the one line
    assert [e["kind"] for e in session.events][-3:] == ["stopped", "disable_failed", "estop_failed"]
    # the card heard the disable, then the EStops; its watchdog fired meanwhile at the latest
    off = [e for e in sim if e["kind"] in ("disable", "estop", "watchdog")]
    assert off[0]["kind"] == "disable" and "by the host" in off[0]["message"]
    estops = [e for e in sim if e["kind"] == "estop" and "axis 0" in str(e["message"])]
    assert len(estops) == tries
    # Syncs between the tries: the card's clock covered its watchdog during them
    assert float(estops[-1]["t"]) - float(off[0]["t"]) >= watchdog_ms / 1000 - 1e-9
