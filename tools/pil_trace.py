"""Trace the 30 s balance through the emulated MCU, stage by stage (issue #21).

Runs ``hil sim --firmware qemu``'s :class:`hil.sim.qemu_sim.QemuSim` in this process
with its chain process in trace mode (:class:`sim_backend.pil_card.PilCard`'s
``trace``: the chain notes, with ``time.monotonic()``, when each Sync left for QEMU and
when its FeedbackTime came back, its plant requests over 1 ms and its own garbage
collections), and ``hil run --backend serial:PTY --yes --start now --duration 30`` (the
issue's command, the default rig and safety settings) as a process of its own. Prints
how the run ended and, per Sync, its latency where the chain sees it: the distribution,
the Syncs over 3 ms, each with the chain's collections that overlapped it, the slow plant
requests, and the chain's status (bytes and log records dropped, collections). The
host's own view of the same cycles is in its log (``hil info``, its ``/can/tx`` and
``/can/rx``).

    chrt -f 10 python tools/pil_trace.py [--out DIR]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from hil.sim import qemu_sim
from hil.sim.sim_process import SimOptions
from sim_backend import pil_card


class _TracedCard(pil_card.PilCard):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, trace=True, **kwargs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="keep the logs here (default: a scratch dir)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="pil-trace-"))
    out.mkdir(parents=True, exist_ok=True)
    pil_card.PilCard = _TracedCard  # type: ignore[misc]  # QemuSim's card, traced
    sim = qemu_sim.QemuSim(SimOptions(firmware="qemu", log_path=out / "sim.mcap"))
    stop = threading.Event()
    runner = threading.Thread(target=sim.run, args=(stop,))
    runner.start()
    try:
        host = subprocess.run(
            [
                *(
                    sys.executable,
                    "-m",
                    "hil.cli",
                    "run",
                    "--backend",
                    f"serial:{sim.endpoint}",
                    "--yes",
                    "--start",
                    "now",
                ),
                *("--duration", "30", "--log", str(out / "host.mcap"), "--no-live"),
            ],
            capture_output=True,
            text=True,
            timeout=180,
        )
    finally:
        stop.set()
        runner.join()
    trace = sim.card.trace or {}
    status = sim.card.plant.chain_status
    err = host.stderr.strip().splitlines()
    print(f"hil run: exit {host.returncode}" + (f": {err[-1]}" if host.returncode else ""))
    sync: dict[int, float] = {s: t for s, t in trace.get("sync_s", {}).items() if s != 0xFFFF}
    answer: dict[int, float] = trace.get("answer_s", {})
    collections = [(t, t + ms / 1e3, ms) for t, ms in trace.get("gc", [])]
    if not sync:
        print("no Sync reached the card")
        return 1
    lat = sorted(((answer[s] - t) * 1e3 if s in answer else 999.0, s, t) for s, t in sync.items())
    v = [x for x, _, _ in lat]

    def q(p: float) -> float:
        return v[min(len(v) - 1, int(p * len(v)))]

    print(
        f"{len(v)} Syncs, Sync -> FeedbackTime at the bridge: median {q(0.5):.2f} ms, p90 "
        f"{q(0.9):.2f}, p99 {q(0.99):.2f}, max {v[-1]:.2f} (999: never answered)"
    )
    t0 = min(sync.values())
    for ms, seq, t in lat:
        if ms > 3.0:
            near = [
                f"{d:.2f} ms" for a, b, d in collections if a <= t + ms / 1e3 and b >= t - 0.005
            ]
            print(
                f"  seq {seq} at {t - t0:.3f} s: {ms:.1f} ms; chain collections: {near or 'none'}"
            )
    print(
        f"the chain's collections (generation 1, the collector otherwise off): "
        f"{status.get('gc_runs', 0)}, the longest {status.get('gc_max_ms', 0.0):.2f} ms, "
        f"{status.get('gc_collected', 0)} objects freed; bytes to the host dropped "
        f"{status.get('tx_dropped', 0)}, log records dropped {status.get('log_dropped', 0)}"
    )
    for t, d in trace.get("slow_plant", []):
        print(f"  plant request at {t - t0:.3f} s took {d * 1e3:.1f} ms")
    print(f"logs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
