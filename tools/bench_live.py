"""The live view's cost for tools/bench.py ``--live`` (issue #10).

200 Hz real-time runs and lockstep runs of the single rig, logging on, alternating three
variants: no live view, the live view serving with no client, and the live view with a
Foxglove WebSocket client (``websockets``, in a process of its own, as Foxglove is)
subscribed to every topic; lateness, missed deadlines, compute and what the client
received.

    python tools/bench.py --live [--live-seconds 10] [--repeats 2]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_runs import PERIOD_S, RELAXED_TRIPS

from hil.control.loop import RunSummary
from hil.run.runner import RunOptions, run_once
from hil.runlog.recording import MessageSink


def median(values: list[float]) -> float:
    """Median (nan for no values)."""
    return statistics.median(values) if values else float("nan")


class LiveClient:
    """A Foxglove WebSocket client in a process of its own (as Foxglove is): subscribes to
    every channel the server advertises and counts the message frames it receives. Runs
    ``python tools/bench.py --live-client URL``; :meth:`close` ends it and reads its counts.
    """

    def __init__(self, url: str) -> None:
        self.messages = 0
        self.bytes = 0
        self._proc = subprocess.Popen(
            [sys.executable, __file__, "--client", url],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if line.strip() != "connected":
            self._proc.kill()
            raise RuntimeError(f"live client could not connect to {url}: {line!r}")

    def close(self) -> None:
        """Stop the client (closing its stdin) and read what it received."""
        out, _ = self._proc.communicate(timeout=30)
        counts = json.loads(out.strip().splitlines()[-1])
        self.messages, self.bytes = counts["messages"], counts["bytes"]


def live_client_main(url: str) -> int:
    """``--client URL``: subscribe to everything; print ``connected``, then, when
    stdin closes, ``{"messages": N, "bytes": B}``."""
    import websockets
    from websockets.typing import Subprotocol

    from hil.runlog.live import SUBPROTOCOL

    counts = {"messages": 0, "bytes": 0}

    async def client() -> None:
        loop = asyncio.get_running_loop()
        stdin_closed = loop.run_in_executor(None, sys.stdin.read)
        async with websockets.connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)]) as ws:
            await ws.recv()  # serverInfo
            print("connected", flush=True)
            next_id = 0
            while not stdin_closed.done():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.1)
                except TimeoutError:
                    continue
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

    try:
        asyncio.run(client())
    except Exception as err:
        print(f"error: {err!r}", flush=True)
        return 1
    print(json.dumps(counts), flush=True)
    return 0


def run_with_sinks(
    rig: str, seconds: float, log_path: Path, *, lockstep: bool, sinks: list[MessageSink]
) -> tuple[RunSummary, str]:
    """``run_once`` with ``sinks`` on its recorder (real time: with the trips relaxed);
    the summary and the error that ended it ("")."""
    opts = RunOptions(
        backend="vcan",
        rig=rig,
        lockstep=lockstep,
        duration_s=seconds,
        log_path=log_path,
        assignments=() if lockstep else RELAXED_TRIPS,
    )
    res = run_once(opts, sinks=sinks)
    error = "" if res.error is None else f"{type(res.error).__name__}: {res.error}"
    return res.summary, error


LIVE_VARIANTS = ("no live view", "live view, no client", "live view + client (all topics)")


def live_variant(
    variant: str, seconds: float, log_path: Path, *, lockstep: bool
) -> tuple[RunSummary, str, int, int]:
    """One run of ``variant``: summary, error, messages and bytes the client received."""
    from hil.runlog.live import LiveView

    if variant == LIVE_VARIANTS[0]:
        summary, error = run_with_sinks("single", seconds, log_path, lockstep=lockstep, sinks=[])
        return summary, error, 0, 0
    with LiveView(port=0) as view:
        client = LiveClient(view.url) if variant == LIVE_VARIANTS[2] else None
        try:
            summary, error = run_with_sinks(
                "single", seconds, log_path, lockstep=lockstep, sinks=[view]
            )
            time.sleep(0.3)  # let the last frames arrive before counting
        finally:
            if client is not None:
                client.close()
    if client is None:
        return summary, error, 0, 0
    return summary, error, client.messages, client.bytes


def live_main(seconds: float, repeats: int) -> int:
    """``--live``: the live view's cost, three variants alternating, real time and lockstep."""
    try:
        import foxglove  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as err:
        print(f"--live needs foxglove-sdk and websockets (pip install -e '.[test]'): {err}")
        return 2
    from importlib.metadata import version

    print(f"foxglove-sdk {version('foxglove-sdk')}, websockets {version('websockets')}")
    print(
        f"live view: single rig, logging on, {repeats} repeats x {seconds:g} s per variant "
        "(variants alternate); real time with the trips relaxed ("
        + ", ".join(f"{k} = {v}" for k, v in RELAXED_TRIPS)
        + ") so that a stall of the machine does not end a run"
    )
    print()
    with tempfile.TemporaryDirectory(prefix="hil-bench-live-") as tmp:
        log_path = Path(tmp) / "live.mcap"
        run_with_sinks("single", 0.5, log_path, lockstep=True, sinks=[])  # warm-up
        for lockstep in (False, True):
            results: dict[str, list[tuple[RunSummary, str, int, int]]] = {
                v: [] for v in LIVE_VARIANTS
            }
            for rep in range(repeats):
                order = LIVE_VARIANTS if rep % 2 == 0 else tuple(reversed(LIVE_VARIANTS))
                for variant in order:
                    results[variant].append(
                        live_variant(variant, seconds, log_path, lockstep=lockstep)
                    )
            mode = "lockstep" if lockstep else "real time, 200 Hz"
            print(f"## Live view, {mode} (median over the repeats; per run in brackets)")
            print()
            print(
                "| variant | cycles | lateness p99 / max (µs) | missed deadlines "
                "| compute median / p99 (µs) | client received (messages, kB/s) |"
            )
            print("|---|---|---|---|---|---|")
            for variant, runs in results.items():
                sums = [r[0] for r in runs]
                errors = [r[1] for r in runs if r[1]]
                received = (
                    f"{median([float(r[2]) for r in runs]):.0f}, "
                    f"{median([r[3] / max(r[0].duration_s, PERIOD_S) / 1e3 for r in runs]):.0f}"
                    if variant == LIVE_VARIANTS[2]
                    else "—"
                )
                late = (
                    f"{median([x.late_p99_us for x in sums]):.1f} / "
                    f"{median([x.late_max_us for x in sums]):.0f} "
                    f"({', '.join(f'{x.late_p99_us:.0f}' for x in sums)})"
                    if not lockstep
                    else "— (lockstep)"
                )
                print(
                    f"| {variant} | {median([float(x.cycles) for x in sums]):.0f} | {late} "
                    f"| {median([float(x.missed_deadlines) for x in sums]):.0f} "
                    f"| {median([x.compute_median_us for x in sums]):.1f} / "
                    f"{median([x.compute_p99_us for x in sums]):.1f} "
                    f"({', '.join(f'{x.compute_median_us:.1f}' for x in sums)}) "
                    f"| {received} |" + (f" ended early: {'; '.join(errors)}" if errors else "")
                )
            print()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``--client URL``: the client process of :class:`LiveClient`."""
    ap = argparse.ArgumentParser(description="the live-view client of tools/bench.py --live")
    ap.add_argument("--client", metavar="URL", required=True)
    return live_client_main(ap.parse_args(argv).client)


if __name__ == "__main__":
    sys.exit(main())
