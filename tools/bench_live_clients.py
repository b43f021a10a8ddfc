"""The live view with many clients: does its sending delay the loop? (issue #19)

A 200 Hz real-time run of the single rig (vcan, logging on, LQR, the trips relaxed so
that a late loop is measured rather than stopped) with ``--foxglove``'s live view, and N
Foxglove WebSocket clients (``websockets``, all in one process of their own, as
tests/hil/runlog/test_foxglove.py's client) each subscribed to every topic. Reports the
loop's missed deadlines, lateness and compute time, how many clients the view served
and refused, and what they received.

    python tools/bench_live_clients.py [--clients 0 50] [--seconds 10] [--repeats 2] [--rt]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: real time with the trips relaxed: the loop's lateness is what is measured (the blind
#: interval within its physics bound, docs/rig-file.md: 0.1 m soft limit, 5 m/s^2, 322 ms)
RELAXED: tuple[tuple[str, Any], ...] = (
    ("rail.soft_limit_m", 0.1),
    ("safety.u_max_mps2", 5.0),
    ("safety.watchdog_ms", 320),
    ("safety.feedback_timeout_periods", 60),
    ("safety.late_share_max", 1.0),
    ("safety.late_cycles_in_a_row", 1_000_000),
    ("safety.interval_slack_periods", 1000.0),
)


def client_main(url: str, n: int) -> int:
    """``--client URL --n N``: N connections subscribing to everything; prints
    ``connected K refused R`` once each has connected or been refused, then, when stdin
    closes, ``{"messages": M, "bytes": B}``."""
    import websockets
    from websockets.typing import Subprotocol

    from hil.runlog.live import SUBPROTOCOL

    counts = {"messages": 0, "bytes": 0}
    state = {"connected": 0, "refused": 0}
    ready = asyncio.Event()

    async def one(stop: asyncio.Future[str]) -> None:
        try:
            ws = await websockets.connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)])
        except (OSError, websockets.InvalidHandshake, websockets.InvalidStatus):
            state["refused"] += 1
            return
        finally:
            if state["connected"] + state["refused"] + 1 >= n:
                ready.set()
        state["connected"] += 1
        async with ws:
            next_id = 0
            while not stop.done():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    return
                if isinstance(frame, bytes):
                    counts["messages"] += 1
                    counts["bytes"] += len(frame)
                    continue
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = [
                        {"id": next_id + i, "channelId": ch["id"]}
                        for i, ch in enumerate(msg["channels"])
                    ]
                    next_id += len(subs)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.run_in_executor(None, sys.stdin.read)
        tasks = [asyncio.create_task(one(stop)) for _ in range(n)]
        await asyncio.wait_for(ready.wait(), 60)
        print(f"connected {state['connected']} refused {state['refused']}", flush=True)
        await asyncio.gather(*tasks)

    asyncio.run(main())
    print(json.dumps(counts), flush=True)
    return 0


def one_run(n_clients: int, seconds: float, log_path: Path, rt: bool = False) -> dict[str, Any]:
    """One real-time run with ``n_clients`` clients (``rt``: as ``hil run --rt``); its
    figures."""
    from hil.run.realtime import RtSettings
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.live import LiveView

    with LiveView(port=0) as view:
        proc = None
        served = refused = 0
        if n_clients:
            proc = subprocess.Popen(
                [sys.executable, __file__, "--client", view.url, "--n", str(n_clients)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
            assert proc.stdout is not None
            words = proc.stdout.readline().split()
            served, refused = int(words[1]), int(words[3])
            time.sleep(1.0)  # the subscriptions
        try:
            res = run_once(
                RunOptions(
                    backend="vcan",
                    controller="lqr",
                    duration_s=seconds,
                    log_path=log_path,
                    assignments=RELAXED,
                    rt=RtSettings() if rt else None,
                ),
                sinks=[view],
            )
        finally:
            counts = {"messages": 0, "bytes": 0}
            if proc is not None:
                out, _ = proc.communicate("", timeout=60)
                counts = json.loads(out.strip().splitlines()[-1])
    s = res.summary
    slots = s.cycles + s.missed_deadlines
    return {
        "rt": rt,
        "clients": n_clients,
        "served": served,
        "refused": refused,
        "cycles": s.cycles,
        "missed_deadlines_pct": round(100.0 * s.missed_deadlines / max(1, slots), 1),
        "late_p99_us": round(s.late_p99_us),
        "late_max_us": round(s.late_max_us),
        "compute_median_us": round(s.compute_median_us, 1),
        "compute_p99_us": round(s.compute_p99_us, 1),
        "messages_received": counts["messages"],
        "error": "" if res.error is None else str(res.error),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--client", metavar="URL")
    ap.add_argument("--n", type=int, default=1)
    ap.add_argument("--clients", type=int, nargs="+", default=[0, 50])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--rt", action="store_true", help="the runs as hil run --rt")
    args = ap.parse_args(argv)
    if args.client:
        return client_main(args.client, args.n)
    with tempfile.TemporaryDirectory(prefix="hil-bench-clients-") as tmp:
        for rep in range(args.repeats):
            order = args.clients if rep % 2 == 0 else list(reversed(args.clients))
            for n in order:
                figures = one_run(n, args.seconds, Path(tmp) / "run.mcap", rt=args.rt)
                print(json.dumps(figures), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
