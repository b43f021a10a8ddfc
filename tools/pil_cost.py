"""What the STM32F4 image's interrupt handlers cost, in emulated instructions (issue #21).

Runs the PIL image (sim_backend.pil_card) in QEMU with ``-icount shift=0`` (every
instruction advances the virtual clock by 1 ns; the SysTick counts that clock at
168 MHz, 0.168 counts an instruction), drives it as a host does at a slow pace (Sync,
Command, HostHeartbeat each cycle, the drive enabled), then asks the card for the longest
run of each handler since the last report, without the time its plant side waited for
the plant process (board_cost_t, ports/stm32f4/board.h). Prints instructions and what
they would take on a 168 MHz Cortex-M4 at one instruction a cycle (a lower bound: flash
wait states and multi-cycle instructions come on top).

    python tools/pil_cost.py [--cycles 400]
    python tools/pil_cost.py --latency   # no -icount: the round trips in wall-clock time
    python tools/pil_cost.py --latency --loop-cycles 6000   # and 30 s of a 200 Hz loop

``--latency`` measures, in real time (QEMU without -icount, as ``hil sim --firmware
qemu`` runs), what a received byte costs the emulated MCU (50 Hellos sent at once), the
Hello -> HelloReply round trip (no plant exchange) and the Sync -> FeedbackTime round
trip (with the card's latch exchange with the plant), medians and 90th percentiles; then
a host's 200 Hz cycle from another process (Sync, its feedback, Command, a HostHeartbeat
every 20 cycles, the drive enabled, the plant held): the Sync -> FeedbackTime latency's
distribution, how many exceeded the host's 4 ms window, and QEMU's CPU time and context
switches per cycle; and the machine's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import time
from typing import Any

from firmware_protocol import encode
from firmware_protocol import messages as m
from firmware_protocol.serial_framing import Deframer, encode_frame
from hil.rig.backends import sim_params
from hil.rig.config import load_rig
from sim_backend.pil_card import PilCard
from sim_backend.pil_plant import Inject

COUNTS_PER_INSN = 0.168  # SysTick at 168 MHz of a clock that -icount shift=0 advances 1 ns/insn


LOOP_PERIOD_S = 0.005
FEEDBACK_WINDOW_MS = 4.0  # the host's wait for a Sync's feedback: 0.8 T


def _host_loop(path: str, n: int) -> int:
    """A host's 200 Hz cycle on the pty (run in a process of its own, as ``hil run``):
    prints the Sync -> FeedbackTime latencies, ms (None: none within 100 ms), as JSON."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    deframer = Deframer("pil-loop")

    def send(msg: Any) -> None:
        os.write(fd, encode_frame(*encode(msg, 1)))

    def wait(arb_id: int, timeout_s: float) -> bool:
        end = time.perf_counter() + timeout_s
        while (left := end - time.perf_counter()) > 0:
            r, _, _ = select.select([fd], [], [], left)
            if r and any(a == arb_id for a, _ in deframer.feed(os.read(fd, 4096))):
                return True
        return False

    send(m.Hello(1, 0))
    send(m.AxisEnable(0x01, True))
    if not wait(0x251, 5.0):
        print("pil_cost: the card did not enable its drive", file=sys.stderr)
        return 1
    latency: list[float | None] = []
    t0 = time.perf_counter()
    for k in range(n):
        delay = t0 + k * LOOP_PERIOD_S - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        sent = time.perf_counter()
        send(m.Sync(k & 0xFFFF))
        ok = wait(0x141, 0.1)
        latency.append((time.perf_counter() - sent) * 1e3 if ok else None)
        send(m.Command(k & 0xFFFF, 0, m.CommandMode.ACCELERATION, 0))
        if k % 20 == 0:
            send(m.HostHeartbeat(k & 0xFF))
    send(m.AxisEnable(0x01, False))
    os.close(fd)
    print(json.dumps(latency))
    return 0


def _cpu_s_and_switches(pid: int) -> tuple[float, int]:
    """CPU time (user + system, s) and context switches of every thread of ``pid``."""
    ticks = switches = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks += int(fields[11]) + int(fields[12])
        with open(f"/proc/{pid}/task/{tid}/status") as f:
            switches += sum(int(line.split()[1]) for line in f if "ctxt_switches" in line)
    return ticks / os.sysconf("SC_CLK_TCK"), switches


def _loop(card: PilCard, n: int) -> None:
    assert card.pid is not None
    cpu0, sw0 = _cpu_s_and_switches(card.pid)
    run = subprocess.run(
        [sys.executable, __file__, "--host-loop", card.pty_path, str(n)],
        capture_output=True,
        text=True,
        check=False,
    )
    cpu1, sw1 = _cpu_s_and_switches(card.pid)
    if run.returncode != 0:
        raise SystemExit(f"pil_cost: the host loop failed: {run.stderr.strip()}")
    got = json.loads(run.stdout)
    v = sorted(x if x is not None else 100.0 for x in got)
    late = sum(1 for x in v if x > FEEDBACK_WINDOW_MS)

    def q(p: float) -> float:
        return v[min(len(v) - 1, int(p * len(v)))]

    print(
        f"200 Hz loop, {n} cycles: Sync -> FeedbackTime median {q(0.5):.2f} ms, p90 "
        f"{q(0.9):.2f}, p99 {q(0.99):.2f}, max {v[-1]:.2f}; {late} over "
        f"{FEEDBACK_WINDOW_MS:.0f} ms"
    )
    print(
        f"QEMU per cycle: {(cpu1 - cpu0) / n * 1e6:.0f} us of CPU, "
        f"{(sw1 - sw0) / n:.1f} context switches"
    )


def _latency(n: int, loop_cycles: int) -> int:
    rig = load_rig("single")
    with PilCard(sim_params(rig), node_id=rig.node_id, hold=True) as card:
        card.start()
        if not card.wait_started(30.0):
            print("pil_cost: the image did not start", file=sys.stderr)
            return 1
        fd = os.open(card.pty_path, os.O_RDWR | os.O_NOCTTY)  # blocking: whole writes
        deframer = Deframer("pil-latency")

        def answered(arb_id: int, count: int) -> None:
            got = 0
            while got < count:
                r, _, _ = select.select([fd], [], [], 10.0)
                if not r:
                    raise SystemExit(
                        f"pil_cost: no frame 0x{arb_id:03X} from the card within 10 s "
                        f"(plant: {card.plant.exchanges} exchanges, {card.plant.ticks_seen} "
                        f"ticks, events {card.plant.events[-3:]}, QEMU running: {card.running})"
                    )
                got += sum(1 for a, _ in deframer.feed(os.read(fd, 4096)) if a == arb_id)

        try:
            hello = encode_frame(*encode(m.Hello(1, 0), rig.node_id))
            t0 = time.perf_counter()
            os.write(fd, hello * 50)
            answered(0x211, 50)
            byte_us = (time.perf_counter() - t0) / (50 * len(hello)) * 1e6
            rtt: dict[str, list[float]] = {"hello": [], "sync": []}
            for k in range(n):
                for kind, msg, reply in (
                    ("hello", m.Hello(1, 0), 0x211),
                    ("sync", m.Sync(k & 0xFFFF), 0x141),
                ):
                    t0 = time.perf_counter()
                    os.write(fd, encode_frame(*encode(msg, rig.node_id)))
                    answered(reply, 1)
                    rtt[kind].append((time.perf_counter() - t0) * 1e3)
                    time.sleep(0.005)
        finally:
            os.close(fd)
        print(f"load average {os.getloadavg()[0]:.1f} ({os.cpu_count()} CPUs)")
        print(f"a received byte: {byte_us:.0f} us (50 Hellos, {50 * len(hello)} bytes, at once)")
        for kind, what in (("hello", "Hello -> HelloReply"), ("sync", "Sync -> FeedbackTime")):
            v = sorted(rtt[kind])
            print(f"{what:<22} median {v[len(v) // 2]:.2f} ms, p90 {v[int(0.9 * len(v))]:.2f} ms")
        if loop_cycles:
            _loop(card, loop_cycles)
            print(f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=400)
    ap.add_argument("--icount", default="shift=0,align=off,sleep=on")
    ap.add_argument("--latency", action="store_true", help="real-time round trips instead")
    ap.add_argument("--loop-cycles", type=int, default=2000, help="of the 200 Hz loop (--latency)")
    ap.add_argument("--host-loop", nargs=2, metavar=("PTY", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.host_loop:
        return _host_loop(args.host_loop[0], int(args.host_loop[1]))
    if args.latency:
        return _latency(args.cycles // 2, args.loop_cycles)
    rig = load_rig("single")
    with PilCard(sim_params(rig), node_id=rig.node_id, icount=args.icount) as card:
        card.start()
        if not card.wait_started(30.0):
            print("pil_cost: the image did not start", file=sys.stderr)
            return 1
        fd = os.open(card.pty_path, os.O_RDWR | os.O_NOCTTY)  # blocking: whole writes
        deframer = Deframer("pil-cost")
        try:

            def send(msg: Any) -> None:
                os.write(fd, encode_frame(*encode(msg, rig.node_id)))

            def wait_for(arb_id: int, timeout_s: float = 10.0) -> None:
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    r, _, _ = select.select([fd], [], [], 0.05)
                    if r and any(a == arb_id for a, _ in deframer.feed(os.read(fd, 4096))):
                        return
                raise SystemExit(f"pil_cost: no frame 0x{arb_id:03X} from the card")

            send(m.AxisEnable(0x01, True))
            wait_for(0x251)
            card.plant.inject(Inject.REPORT_COST)  # restart the maxima from here
            for k in range(args.cycles):
                send(m.Sync(k & 0xFFFF))
                wait_for(0x141)
                send(m.Command(k & 0xFFFF, 0, m.CommandMode.ACCELERATION, 0))
                send(m.HostHeartbeat(k & 0xFF))
                time.sleep(0.01)
            card.plant.cost = None
            card.plant.inject(Inject.REPORT_COST)
            deadline = time.monotonic() + 5.0
            while card.plant.cost is None and time.monotonic() < deadline:
                time.sleep(0.02)
            send(m.AxisEnable(0x01, False))
        finally:
            os.close(fd)
        cost = card.plant.cost
    if cost is None:
        print("pil_cost: the card did not report", file=sys.stderr)
        return 1
    print(f"QEMU -icount {args.icount}; {args.cycles} cycles, {cost['frames']} frames received")
    print(f"{'handler (longest run)':<46} {'instructions':>12} {'us at 168 MHz':>14}")
    for key, what in (
        ("rx_frame", "USART1 RX IRQ completing a frame (hil_card_rx)"),
        ("rx_byte", "USART1 RX IRQ, one byte (deframer)"),
        ("tick", "SysTick (plant tick, faults, hil_card_poll)"),
    ):
        insns = cost[key] / COUNTS_PER_INSN
        print(f"{what:<46} {insns:>12.0f} {insns / 168:>14.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
