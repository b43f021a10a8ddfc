"""How near a real-time run came to the loop-health limits (docs/safety.md, "Loop health").

Reads a run log and replays its cycles through :class:`hil.control.loop_health.LoopHealth`
with limits that never trip, to give the figures the defaults were chosen from: the share
of late or skipped slots (overall and the worst ``late_window_s`` window), the longest run
of late cycles, the lateness percentiles, and the card's interval between two samples
beyond the host's cycles (what ``interval_slack_periods`` is compared with).

    python tools/loop_health_report.py RUN.mcap [RUN.mcap ...]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

from hil.control.loop_health import LoopHealth
from hil.control.stats import percentile
from hil.rig.config import load_rig
from hil.runlog.mcap_read import read_run


def report(path: Path, rig_name: str = "single") -> dict[str, object]:
    """The figures of one log (see the module docstring)."""
    rig = load_rig(rig_name)
    period = rig.period_s
    s = rig.safety
    log = read_run(path)
    timing = {m["k"]: m["late_us"] for m in log.topic("/timing")}
    fb = log.topic("/feedback")
    t_of = {m["k"]: m["t"] for m in fb}
    health = LoopHealth(
        period,
        late_limit_us=s.late_limit_us,
        late_cycles_in_a_row=10**6,
        late_share_max=1.0,
        late_window_s=s.late_window_s,
    )
    worst_window = worst_in_a_row = 0
    ks = sorted(k for k in timing if k in t_of)
    slots = [round((t_of[k] - timing[k] * 1e-6) / period) for k in ks]
    for i, k in enumerate(ks):
        skipped = slots[i + 1] - slots[i] - 1 if i + 1 < len(ks) else 0
        try:
            health.cycle(timing[k], max(0, skipped))
        except Exception:  # the share limit of 1.0 is reached by a window all late
            pass
        worst_window = max(worst_window, health.late_in_window)
        worst_in_a_row = max(worst_in_a_row, health.in_a_row)
    beyond = [
        (cur["card_time_s"] - prev["card_time_s"]) / period - (cur["k"] - prev["k"])
        for prev, cur in itertools.pairwise(fb)
    ]
    late = sorted(timing.values())
    events = [e["kind"] for e in log.topic("/events")]
    return {
        "log": str(path),
        "cycles": len(timing),
        "slots": health.slots,
        "late_or_skipped_slots": health.late_slots,
        "worst_window_share": round(worst_window / health.window_slots, 3),
        "worst_late_in_a_row": worst_in_a_row,
        "late_p50_us": round(percentile(late, 50.0)),
        "late_p99_us": round(percentile(late, 99.0)),
        "late_max_us": round(late[-1]),
        "card_interval_beyond_cycles_max_periods": round(max(beyond, default=0.0), 2),
        "card_interval_beyond_0.5_periods": sum(b > 0.5 for b in beyond),
        "card_interval_beyond_0.9_periods": sum(b > 0.9 for b in beyond),
        "stop": next((e for e in events if e in ("realtime_lost",)), None) or events[-1:],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--rig", default="single")
    args = ap.parse_args(argv)
    for path in args.logs:
        print(json.dumps(report(path, args.rig)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
