"""What live tuning costs (docs/live-tuning.md): the answer to a request, and the loop's
share of a change.

    python tools/bench_tuning.py [--repeats 10]

* ``request``: :meth:`hil.control.tuning.Tuner.request` from the call to the answer, on
  the requesting thread (foxglove-sdk's in a run): an LQR ``lqr.r`` change (checked
  against the rig schema, then re-designed in the designer's process,
  :mod:`hil.control.lqr_designer`, as during a run), and a PIDNNC ``pidnnc.eta`` change
  (the checks alone). The first LQR request is the child's first design.
* ``boundary``: :meth:`~hil.control.tuning.Tuner.apply_pending` with one change due, on
  the loop's thread between two cycles (the application and its ``tune`` event, the
  event writer a no-op here: the run log's write is the recorder's, ~1 µs).

The design cache is off (``HIL_CACHE_DIR=off``), so every LQR design is computed. Prints
only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ["HIL_CACHE_DIR"] = "off"

from hil.control.design import build_controller
from hil.control.safety import SafetyMonitor
from hil.control.tuning import Tuner
from hil.rig.config import load_rig


def _ms(values: list[float]) -> str:
    return f"median {statistics.median(values) * 1e3:.1f} ms, max {max(values) * 1e3:.1f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    print(f"nproc {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    rig = load_rig("single")
    for name, controller, values in (
        ("lqr.r", "lqr", [1.0 + 0.25 * (i + 1) for i in range(args.repeats)]),
        ("pidnnc.eta", "pidnnc", [0.001 * (i + 2) for i in range(args.repeats)]),
    ):
        ctl = build_controller(controller, rig)
        tuner = Tuner.for_run(rig, ctl)
        safety = SafetyMonitor(rig)
        asked: list[float] = []
        applied: list[float] = []
        try:
            for k, value in enumerate(values):
                t0 = time.perf_counter()
                verdict = tuner.request(name, value)
                asked.append(time.perf_counter() - t0)
                assert verdict.accepted, verdict.reason
                t0 = time.perf_counter()
                tuner.apply_pending(k, 0.0, 0, ctl, safety, lambda *_a: None, None)
                applied.append(time.perf_counter() - t0)
        finally:
            tuner.close()
        print(f"{name:12s} request: first {asked[0] * 1e3:.1f} ms, then {_ms(asked[1:])}")
        boundary = statistics.median(applied) * 1e6
        print(f"{name:12s} boundary: median {boundary:.0f} us, max {max(applied) * 1e6:.0f} us")


if __name__ == "__main__":
    main()
