"""Trace the 30 s balance through the emulated MCU, stage by stage (issue #21).

Runs ``hil sim --firmware qemu``'s :class:`hil.sim.qemu_sim.QemuSim` in this process,
with its USART1 tap and the plant's request handler timed (``time.monotonic``), and
``hil run --backend serial:PTY --yes --start now --duration 30`` (the issue's command,
the default rig and safety settings) as a process of its own. Prints how the run ended
and, per Sync, its latency where the sim sees it (the Sync leaving the bridge towards
QEMU -> its FeedbackTime coming back from QEMU): the distribution, the Syncs over 3 ms,
each with the garbage collections of this process (``gc.callbacks``) that overlapped it,
the plant exchanges that took over 1 ms, and the stages around the host's trip if it
tripped. The host's own view of the same cycles is in its log (``hil info``, its
``/can/tx`` and ``/can/rx``).

    chrt -f 10 python tools/pil_trace.py [--out DIR] [--freeze | --no-freeze]

``--no-freeze`` runs the sim without freezing its heap out of the collector
(:func:`hil.sim.qemu_sim._no_full_collections` bypassed), as before issue #21's fix. This
process holds the trace (a tuple per frame), so its heap is larger than ``hil sim``'s:
full collections come sooner and take longer here.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hil.sim import qemu_sim
from hil.sim.sim_process import SimOptions
from sim_backend import pil_plant

SYNC_ID, FEEDBACK_TIME_ID, LATCH_ID = 0x021, 0x141, 0x701


def _install(
    frames: list[tuple[float, str, int, int]], slow: list[tuple[float, float, int]]
) -> None:
    tap = qemu_sim.QemuSim._tap
    handle = pil_plant.PilPlant._handle

    def timed_tap(self: Any, direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        seq = data[0] | data[1] << 8 if len(data) >= 2 else -1
        frames.append((time.monotonic(), direction, arb_id, seq))
        tap(self, direction, t_s, arb_id, data)

    def timed_handle(self: Any, arb_id: int, data: bytes) -> bytes:
        t0 = time.monotonic()
        answer = handle(self, arb_id, data)
        if time.monotonic() - t0 > 0.001:
            slow.append((t0, time.monotonic() - t0, arb_id))
        return answer

    qemu_sim.QemuSim._tap = timed_tap  # type: ignore[method-assign]
    pil_plant.PilPlant._handle = timed_handle  # type: ignore[method-assign]


@contextlib.contextmanager
def _thawed() -> Iterator[None]:
    yield


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="keep the logs here (default: a scratch dir)")
    ap.add_argument("--freeze", action=argparse.BooleanOptionalAction, default=True)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="pil-trace-"))
    out.mkdir(parents=True, exist_ok=True)
    frames: list[tuple[float, str, int, int]] = []
    slow: list[tuple[float, float, int]] = []
    collections: list[tuple[float, float, int]] = []
    started = [0.0]

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            started[0] = time.monotonic()
        else:
            collections.append((started[0], time.monotonic(), info["generation"]))

    _install(frames, slow)
    if not args.freeze:
        qemu_sim._no_full_collections = _thawed  # type: ignore[assignment]
    gc.callbacks.append(on_gc)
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
    gc.callbacks.remove(on_gc)
    err = host.stderr.strip().splitlines()
    print(f"hil run: exit {host.returncode}" + (f": {err[-1]}" if host.returncode else ""))
    sync: dict[int, float] = {}
    answer: dict[int, float] = {}
    for t, direction, arb_id, seq in frames:
        if direction == "rx" and arb_id == SYNC_ID and seq != 0xFFFF:
            sync.setdefault(seq, t)
        elif direction == "tx" and arb_id == FEEDBACK_TIME_ID:
            answer.setdefault(seq, t)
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
                f"gen {g} {1e3 * (b - a):.1f} ms"
                for a, b, g in collections
                if a <= t + ms / 1e3 and b >= t - 0.005
            ]
            print(f"  seq {seq} at {t - t0:.3f} s: {ms:.1f} ms; collections: {near or 'none'}")
    full = [(a - t0, 1e3 * (b - a)) for a, b, g in collections if g == 2]
    print(
        f"garbage collections of this process: {len(collections)}, the longest "
        f"{max((1e3 * (b - a) for a, b, _ in collections), default=0.0):.1f} ms; full ones "
        f"(at s from the first Sync, ms): "
        + (", ".join(f"{a:.3f}: {d:.1f}" for a, d in full) or "none")
    )
    for t, d, arb_id in slow:
        print(f"  plant request 0x{arb_id:03X} at {t - t0:.3f} s took {d * 1e3:.1f} ms")
    print(f"logs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
