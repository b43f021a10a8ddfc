"""The simulated card's own cost a cycle: the Python sim, the C card on the Python plant
(``--firmware c``) and the compiled sim (``--sim c``), side by side.

    python tools/bench_sim.py [--rounds 15] [--cycles 1000] [--node]

Each round runs, for every rig and every sim in turn, one lockstep card from the preset
(drive enabled) through ``--cycles`` host cycles (a Sync, a Command, the ground truth's
dict as the recorder takes it) with no bus, no host and no log, and measures the thread's
CPU time: the card alone, what a lockstep cycle spends in ``sim_backend`` apart from the
node and the bus. Prints the median and the minimum of the rounds, µs a cycle. Prints
only.

With ``--node`` each card is also measured as a lockstep run has it: on a
:class:`sim_backend.link_node.SimLinkNode` at one end of a
:func:`drivers.local_bus.local_bus_pair` (the in-process link of ``(arb_id, data)``
tuples), the other end sending the Sync and the Command (polling the node after each, as
the host's ``LocalCard`` does) and taking the card's frames: the card, the node and the
link's sim side.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from drivers.local_bus import local_bus_pair
from firmware_protocol import encode
from firmware_protocol import messages as m
from hil.rig.backends import sim_params
from hil.rig.config import load_rig
from sim_backend.c_firmware import CFirmware
from sim_backend.c_sim import CSim
from sim_backend.firmware import CardFirmware
from sim_backend.link_node import SimLinkNode

SIMS: dict[str, Any] = {"python": CardFirmware, "c firmware": CFirmware, "compiled": CSim}


def _truth_dict(fw: Any, k: int) -> Any:
    fast = getattr(fw, "truth_dict_for", None)
    if fast is not None:
        return fast(k)
    truth = fw.truth_for(k)
    return None if truth is None else truth.to_dict()


def one_round(cls: Any, params: Any, cycles: int) -> float:
    """µs of thread CPU time a cycle of the card ``cls``."""
    fw = cls(params, initial_angle_rad=0.05)
    fw.handle(*encode(m.SetWatchdog(60_000), 1))
    fw.handle(*encode(m.AxisEnable(1, 1), 1))
    syncs = [encode(m.Sync(k & 0xFFFF), 1) for k in range(cycles)]
    commands = [
        (arb_id, bytearray(data))  # as python-can hands a frame over
        for arb_id, data in (
            encode(m.Command(k & 0xFFFF, 0, m.CommandMode.ACCELERATION, 1000 * (k % 7 - 3)), 1)
            for k in range(cycles)
        )
    ]
    t0 = time.thread_time()
    for k in range(cycles):
        fw.handle(*syncs[k])
        fw.handle(*commands[k])
        _truth_dict(fw, k)
    return (time.thread_time() - t0) / cycles * 1e6


def one_round_node(cls: Any, params: Any, cycles: int) -> float:
    """µs of thread CPU time a cycle of the card ``cls`` on a SimLinkNode and a LocalBus."""
    fw = cls(params, initial_angle_rad=0.05)
    host, sim_end = local_bus_pair("bench")
    node = SimLinkNode(sim_end, fw)
    try:
        for frame in (encode(m.SetWatchdog(60_000), 1), encode(m.AxisEnable(1, 1), 1)):
            host.send(*frame)
            node.poll()
        while host.recv(0.0) is not None:
            pass
        syncs = [encode(m.Sync(k & 0xFFFF), 1) for k in range(cycles)]
        commands = [
            encode(m.Command(k & 0xFFFF, 0, m.CommandMode.ACCELERATION, 1000 * (k % 7 - 3)), 1)
            for k in range(cycles)
        ]
        send, poll, recv = host.send, node.poll, host.recv
        t0 = time.thread_time()
        for k in range(cycles):
            send(*syncs[k])
            poll()
            while recv(0.0) is not None:
                pass
            send(*commands[k])
            poll()
            node.truth_dict_for(k)
        return (time.thread_time() - t0) / cycles * 1e6
    finally:
        node.close()
        host.shutdown()
        sim_end.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--node", action="store_true", help="also on a SimLinkNode and a link")
    args = parser.parse_args()
    rigs = {name: sim_params(load_rig(name)) for name in ("single", "double")}
    kinds = {"card alone": one_round}
    if args.node:
        kinds["card, node and bus"] = one_round_node
    results: dict[tuple[str, str, str], list[float]] = {}
    for _ in range(args.rounds):
        for rig, params in rigs.items():
            for name, cls in SIMS.items():
                for kind, measure in kinds.items():
                    key = (kind, rig, name)
                    results.setdefault(key, []).append(measure(cls, params, args.cycles))
    print(f"{args.rounds} rounds of {args.cycles} cycles; thread CPU µs a cycle")
    for kind in kinds:
        print(f"\n{kind}\n")
        print("| rig | sim | median | min | speed, × the Python sim's (medians) |")
        print("|---|---|---|---|---|")
        for rig in rigs:
            base = statistics.median(results[(kind, rig, "python")])
            for name in SIMS:
                v = results[(kind, rig, name)]
                med = statistics.median(v)
                print(f"| {rig} | {name} | {med:.1f} | {min(v):.1f} | {base / med:.2f}× |")


if __name__ == "__main__":
    main()
