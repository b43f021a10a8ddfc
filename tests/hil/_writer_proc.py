"""Child process for the SIGKILL test of :mod:`hil.runlog.recording` (not a test module).

Usage: ``python tests/hil/_writer_proc.py PATH [FLUSH_INTERVAL_S]``

Records a simulated 200 Hz run to PATH: per cycle k one ``/feedback`` and one ``/command``
message, then reports ``k`` on stdout (one line, flushed) *after* the recorder returned.
The recorder's flush clock is the simulated time ``k * PERIOD_S``, so a flush happens every
``FLUSH_INTERVAL_S / PERIOD_S`` cycles however loaded the machine is, which is what lets
the test bound the loss by cycles instead of wall-clock time. It sleeps a little per cycle
so it runs in (roughly) real time, and exits by itself after MAX_CYCLES in case the test
never kills it.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from hil.runlog.recording import McapRecorder

PERIOD_S = 0.005
MAX_CYCLES = 6000  # 30 s of simulated time: a safety net, the test kills us long before


def main() -> int:
    path = sys.argv[1]
    flush_interval_s = float(sys.argv[2]) if len(sys.argv) > 2 else 0.25
    sim = {"t_s": 0.0}
    with McapRecorder(path, flush_interval_s=flush_interval_s, clock=lambda: sim["t_s"]) as rec:
        rec.event(0.0, "start", "writer process started")
        for k in range(MAX_CYCLES):
            t_s = k * PERIOD_S
            sim["t_s"] = t_s
            log_time_ns = k * 5_000_000
            rec.write("/feedback", log_time_ns, {"k": k, "t": t_s, "y": [0.001 * k, 0.0]})
            rec.write("/command", log_time_ns, {"k": k, "t": t_s, "u": 0.5, "saturated": False})
            sys.stdout.write(f"{k}\n")
            sys.stdout.flush()
            time.sleep(PERIOD_S)
    return 0


if __name__ == "__main__":
    sys.exit(main())
